"""``telecath dashboard``: watch a session live, read-only, from any machine on the Zenoh network."""

from __future__ import annotations

import argparse
import signal
import time

from rich.console import Console

from telecath.core.errors import UserError
from telecath.core.loop import StopFlag
from telecath.core.units import parse_duration, parse_positive_float
from telecath.observe.dashboard import DashboardModel, DashboardRunner
from telecath.observe.observer import Observer
from transport.flags import add_session_argument, session_from_args
from transport.session import add_transport_arguments, transport_from_args


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_session_argument(parser)
    parser.add_argument("--refresh", default="4", metavar="HZ", help="redraw rate, at most 10 Hz (default 4)")
    parser.add_argument("--duration", metavar="SECONDS", help="stop after this long (default: until Ctrl-C)")
    parser.add_argument("--screen", action="store_true", help="use the alternate screen (full-screen view)")
    add_transport_arguments(parser)


def run(args: argparse.Namespace) -> int:
    session = session_from_args(args)
    refresh = parse_positive_float(args.refresh, "--refresh")
    duration = parse_duration(args.duration, "--duration") if args.duration else None
    transport = transport_from_args(args)
    if not transport.connect and not transport.listen and not transport.multicast_scouting:
        raise UserError("dashboard needs --connect ENDPOINT (a site's or router's), --listen, or --scouting")
    observer = Observer(session, transport=transport)
    stop = StopFlag()
    signal.signal(signal.SIGINT, stop.set)
    signal.signal(signal.SIGTERM, stop.set)
    runner = DashboardRunner(observer, DashboardModel(session, time.monotonic()), console=Console(),
                             refresh_hz=refresh, screen=args.screen)
    try:
        runner.start()
        stop.wait(duration)
    finally:
        runner.stop()
        observer.close()
    return 0
