"""Flags shared by several subcommands: session, impairment, loop rate."""

from __future__ import annotations

import argparse

from telecath.core import keys
from telecath.core.errors import UserError
from telecath.core.units import parse_positive_float
from transport.impairment import ImpairmentProfile, load_profile, profile_from_flags

IMPAIRMENT_FLAGS = ("delay", "jitter", "loss", "burst", "duplicate")


def add_session_argument(parser: argparse.ArgumentParser, default: str | None = "demo") -> None:
    parser.add_argument("--session", default=default, required=default is None,
                        help="session name: the key space telecath/<session>/... (default %(default)s)")


def add_impairment_arguments(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group(
        "impairment (receive path; VALUE applies to both directions, m2f:VALUE or f2m:VALUE to one)")
    g.add_argument("--delay", action="append", default=[], metavar="VALUE", help="one-way delay, e.g. 50ms")
    g.add_argument("--jitter", action="append", default=[], metavar="VALUE",
                   help="delay standard deviation, e.g. 5ms (order kept unless --reorder)")
    g.add_argument("--reorder", action="store_true", help="let jittered samples overtake each other")
    g.add_argument("--loss", action="append", default=[], metavar="VALUE", help="loss probability, e.g. 2%%")
    g.add_argument("--burst", action="append", default=[], metavar="VALUE",
                   help="mean loss burst length in samples (>1: Gilbert–Elliott), e.g. 4")
    g.add_argument("--duplicate", action="append", default=[], metavar="VALUE", help="duplication, e.g. 1%%")
    g.add_argument("--seed", type=int, default=1, help="impairment seed (default 1)")
    g.add_argument("--profile", metavar="FILE.toml", help="impairment profile (per stream); flags override it")


def profile_from_args(args: argparse.Namespace) -> ImpairmentProfile:
    base = load_profile(args.profile) if getattr(args, "profile", None) else None
    return profile_from_flags(delay=args.delay, jitter=args.jitter, loss=args.loss, burst=args.burst,
                              duplicate=args.duplicate, reorder=args.reorder, seed=args.seed, base=base)


def impairment_argv(args: argparse.Namespace) -> list[str]:
    """The impairment flags of ``args`` as argv, to pass on to a child site process."""
    argv: list[str] = []
    for name in IMPAIRMENT_FLAGS:
        for value in getattr(args, name):
            argv += [f"--{name}", value]
    if args.reorder:
        argv.append("--reorder")
    argv += ["--seed", str(args.seed)]
    if args.profile:
        argv += ["--profile", args.profile]
    return argv


def add_rate_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--rate", default="1000", metavar="HZ", help="control loop rate (default 1000 Hz)")


def rate_from_args(args: argparse.Namespace) -> float:
    rate = parse_positive_float(args.rate, "--rate")
    if rate > 5000:
        raise UserError(f"--rate: {rate:g} Hz is above the supported 5000 Hz")
    return rate


def session_from_args(args: argparse.Namespace) -> str:
    return keys.check_session_name(args.session)


def stderr_progress():
    """A rich progress bar on stderr (stdout stays for results, e.g. the JSON line)."""
    # start-up: rich.progress loads only when a progress bar is drawn (most subcommands import this module)
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    return Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.percentage:>3.0f}%"),
                    TimeElapsedColumn(), TextColumn("left"), TimeRemainingColumn(),
                    console=Console(stderr=True), transient=False)
