"""``telecath router``: a Zenoh router (no separate zenohd needed) for two-machine use."""

from __future__ import annotations

import argparse
import signal
import sys

from telecath.core.loop import StopFlag
from telecath.core.units import parse_duration
from transport.session import add_transport_arguments, open_session, transport_from_args


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_transport_arguments(parser, default_mode="router")
    parser.add_argument("--duration", metavar="SECONDS", help="stop after this long (default: until Ctrl-C)")


def run(args: argparse.Namespace) -> int:
    if not args.listen and not args.zenoh_config:
        args.listen = ["tcp/0.0.0.0:7447"]
    transport = transport_from_args(args)
    duration = parse_duration(args.duration, "--duration") if args.duration else None
    session = open_session(transport)
    stop = StopFlag()
    signal.signal(signal.SIGINT, stop.set)
    signal.signal(signal.SIGTERM, stop.set)
    print(f"telecath router {session.zid()} ({transport.mode}) listening on {', '.join(transport.listen)}; "
          "Ctrl-C to stop", file=sys.stderr, flush=True)
    try:
        stop.wait(duration)
    finally:
        session.close()
    return 0
