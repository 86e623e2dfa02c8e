"""``telecath view``: serve a session live to Foxglove (3D catheter, tip paths, plots, modes), read-only.

Open Foxglove (https://app.foxglove.dev or the desktop app), "Open connection" ->
Foxglove WebSocket -> ``ws://HOST:PORT``, then import ``deploy/foxglove/telecath.json`` as the layout.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from telecath.cli.record import require_endpoint, stop_on_signals
from telecath.core.errors import UserError
from telecath.core.units import parse_duration
from transport.flags import add_session_argument, session_from_args
from transport.session import add_transport_arguments, open_session, transport_from_args

DEFAULT_PORT = 8765  # = telecath.observe.view.DEFAULT_PORT (not imported: foxglove-sdk loads only to serve)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_session_argument(parser)
    parser.add_argument("--port", default=str(DEFAULT_PORT), metavar="PORT",
                        help=f"WebSocket port Foxglove connects to (default {DEFAULT_PORT}; 0: a free one, printed)")
    parser.add_argument("--host", default="127.0.0.1", metavar="ADDRESS",
                        help="interface to serve on (default 127.0.0.1; 0.0.0.0 lets other machines connect)")
    parser.add_argument("--duration", metavar="SECONDS", help="stop after this long (default: until Ctrl-C/SIGTERM)")
    parser.add_argument("--json", action="store_true", help="print the final counts as one JSON line on stdout")
    add_transport_arguments(parser)


def parse_port(text: str, flag: str = "--port") -> int:
    try:
        port = int(text)
    except ValueError:
        raise UserError(f"{flag}: expected a TCP port number, got {text!r}") from None
    if not 0 <= port < 65536:
        raise UserError(f"{flag}: {port} is not a TCP port (0-65535)")
    return port


def run(args: argparse.Namespace) -> int:
    session = session_from_args(args)
    port = parse_port(args.port)
    duration = parse_duration(args.duration, "--duration") if args.duration is not None else None
    transport = require_endpoint(transport_from_args(args), "view")
    from telecath.observe.view import LiveView  # start-up: foxglove-sdk and the scene load only to serve

    z = open_session(transport)
    try:
        view = LiveView(z, session, host=args.host, port=port)
        try:
            view.start()
        except RuntimeError as exc:  # the SDK's bind error (port in use, bad address)
            reason = "in use" if "in use" in str(exc) else str(exc)
            raise UserError(f"--port/--host: cannot serve on {args.host}:{port}: {reason}") from None
        try:
            with stop_on_signals() as stop:
                print(f"serving telecath/{session}/** to Foxglove on ws://{args.host}:{view.port} "
                      f"(layout: deploy/foxglove/telecath.json; Ctrl-C to stop)", file=sys.stderr, flush=True)
                deadline = None if duration is None else time.monotonic() + duration
                while view.error is None and not stop.is_set():
                    remaining = None if deadline is None else deadline - time.monotonic()
                    if remaining is not None and remaining <= 0:
                        break
                    stop.wait(0.5 if remaining is None else min(0.5, remaining))
        finally:
            view.close()
    finally:
        z.close()
    if view.error is not None:
        raise UserError(f"view: stopped: {type(view.error).__name__}: {view.error}")
    stats = view.stats()
    print(f"served {stats['logged']} Foxglove messages from {stats['received']} samples "
          f"({stats['dropped']} dropped)", file=sys.stderr)
    if args.json:
        print(json.dumps({**stats, "session": session, "port": view.port}))
    return 0
