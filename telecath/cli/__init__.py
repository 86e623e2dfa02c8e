"""The ``telecath`` command line: one entry point, one subcommand per job.

Each subcommand lives in its own module exposing ``add_arguments(parser)`` and
``run(args) -> int``; this file only wires them up and turns :class:`UserError`
into a one-line message and a non-zero exit.
"""

from __future__ import annotations

import argparse
import importlib
import inspect
import sys

from telecath import __version__
from telecath.core.errors import UserError

# name -> (module, one-line help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("telecath.cli.demo", "run both sites simulated on this machine over Zenoh on 127.0.0.1"),
    "master": ("telecath.cli.site", "run the master site alone (two-machine use)"),
    "follower": ("telecath.cli.site", "run the follower site alone (two-machine use)"),
    "router": ("telecath.cli.router", "run a Zenoh router for two-machine deployments"),
    "board-emulator": ("telecath.cli.board_emulator", "a simulated follower or master board on a pseudo-terminal, "
                                                     "speaking the serial protocol (docs/serial.md)"),
    "deploy": ("telecath.cli.deploy", "make and check a secure deployment: CA, certificates, Zenoh configs with mTLS + ACL"),
    "dashboard": ("telecath.cli.dashboard", "watch a session live, read-only, from any machine on the Zenoh network"),
    "view": ("telecath.cli.view", "serve a session live to Foxglove: 3D catheter, tip paths, plots, modes (read-only)"),
    "experiment": ("telecath.cli.experiment", "haptic experiments over Zenoh with both sites simulated (contact)"),
    "characterize": ("telecath.cli.characterize", "identify catheter stiffness from loading data and simulate it"),
    "record": ("telecath.cli.record", "record every stream of a session to an MCAP file, read-only"),
    "replay": ("telecath.cli.replay", "summarize, re-publish or repair an MCAP recording"),
}


class _Parser(argparse.ArgumentParser):
    """argparse that raises UserError instead of printing usage and exiting 2 itself."""

    def error(self, message: str) -> None:  # type: ignore[override]
        raise UserError(f"{self.prog}: {message}")


def build_parser(selected: str | None = None) -> argparse.ArgumentParser:
    """The parser; only the ``selected`` subcommand's module is imported (fast start-up)."""
    parser = _Parser(prog="telecath", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=_version())
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name, (module_name, help_text) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name == selected:
            module = importlib.import_module(module_name)
            if len(inspect.signature(module.add_arguments).parameters) == 2:
                module.add_arguments(p, name)
            else:
                module.add_arguments(p)
            p.set_defaults(_run=module.run, _command=name)
    return parser


def _selected_command(argv: list[str]) -> str | None:
    for token in argv:
        if token in SUBCOMMANDS:
            return token
        if not token.startswith("-"):
            return None
    return None


def _version() -> str:
    return f"telecath {__version__}"


def main(argv: list[str] | None = None) -> int:
    try:
        argv = list(sys.argv[1:] if argv is None else argv)
        parser = build_parser(_selected_command(argv))
        args = parser.parse_args(argv)
        if not getattr(args, "command", None):
            parser.print_help()
            return 2
        return int(args._run(args) or 0)
    except UserError as exc:
        print(f"telecath: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("telecath: interrupted", file=sys.stderr)
        return 130

