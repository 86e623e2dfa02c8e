"""Loop-timing flags (``--gc-freeze --spin-us --cpu --rt-priority --rt-io-priority``; deploy/README.md)
for a site, and for ``telecath demo``, which passes them on to both of its sites."""

from __future__ import annotations

import argparse

from telecath.core.errors import UserError
from telecath.core.loop import LoopTuning, allowed_cpus
from telecath.core.units import parse_float

# The loop's defaults (the flags here; measured with benchmarks/loop_jitter.py, deploy/README.md): the
# collector frozen after start-up and run between ticks, a 50 µs spin before each deadline; no CPU
# pinning and no real-time priority unless asked for (both need a machine and rights to spare).
SITE_TUNING = LoopTuning(gc=True, spin_s=50e-6)

SITE_ORDER = ("master", "follower")  # the order of a demo's --cpu M,F


def add_loop_arguments(parser: argparse.ArgumentParser, cpu_metavar: str = "N",
                       cpu_help: str = "pin the loop thread to CPU N (default: not pinned)") -> None:
    g = parser.add_argument_group("loop timing (deploy/README.md)")
    g.add_argument("--gc-freeze", action=argparse.BooleanOptionalAction, default=SITE_TUNING.gc,
                   help="freeze the garbage collector after start-up and collect the young generation between "
                        "ticks only (default on; --no-gc-freeze: Python's automatic collection)")
    g.add_argument("--spin-us", default=f"{SITE_TUNING.spin_s * 1e6:g}", metavar="US",
                   help="sleep until this long before each deadline, then busy-wait on the clock "
                        f"(default {SITE_TUNING.spin_s * 1e6:g}; 0: sleep all the way)")
    g.add_argument("--cpu", metavar=cpu_metavar, help=cpu_help)
    add_rt_priority_argument(g)
    g.add_argument("--rt-io-priority", metavar="M",
                   help="with --rt-priority N: also run the site's other threads (Zenoh I/O and callbacks, which "
                        "take the GIL) SCHED_FIFO at M < N, so none is preempted while the loop waits for the GIL "
                        "(default: normal scheduling)")


def add_rt_priority_argument(group, what: str = "the loop thread") -> None:
    """``--rt-priority N`` (a site's loop; ``telecath board-emulator``'s board loop)."""
    group.add_argument("--rt-priority", metavar="N",
                       help=f"run {what} SCHED_FIFO at priority N, 1-99 (needs root, CAP_SYS_NICE or "
                            "LimitRTPRIO; default: normal scheduling)")


def rt_priority_from_args(args: argparse.Namespace) -> int | None:
    """``--rt-priority``'s value (None: not given); a bad one is a one-line UserError."""
    return _parse_int(args.rt_priority, "--rt-priority", 1, 99) if args.rt_priority is not None else None


def tuning_from_args(args: argparse.Namespace, rate_hz: float) -> LoopTuning:
    """The loop's :class:`LoopTuning` from the flags; a bad value is a one-line UserError."""
    period_us = 1e6 / rate_hz
    spin_us = parse_float(args.spin_us, "--spin-us", unit="µs")
    if not 0 <= spin_us < period_us:
        raise UserError(f"--spin-us: must be 0 or more and below the loop period ({period_us:g} µs at "
                        f"{rate_hz:g} Hz), got {args.spin_us}")
    cpu = _parse_int(args.cpu, "--cpu", 0, None) if args.cpu is not None else None
    cpus = allowed_cpus()
    if cpu is not None and cpus is not None and cpu not in cpus:
        raise UserError(f"--cpu {cpu}: not a CPU this process may use (allowed: {','.join(map(str, sorted(cpus)))})")
    rt = rt_priority_from_args(args)
    rt_io = _parse_int(args.rt_io_priority, "--rt-io-priority", 1, 99) if args.rt_io_priority is not None else None
    if rt_io is not None and (rt is None or rt_io >= rt):
        raise UserError(f"--rt-io-priority: needs --rt-priority N and must be below it, got {rt_io}"
                        + (f" with --rt-priority {rt}" if rt is not None else " without --rt-priority"))
    return LoopTuning(gc=bool(args.gc_freeze), spin_s=spin_us / 1e6, cpu=cpu, rt_priority=rt, rt_io_priority=rt_io)


def _parse_int(text: str, flag: str, lo: int, hi: int | None) -> int:
    try:
        value = int(text)
    except (TypeError, ValueError):
        raise UserError(f"{flag}: expected a whole number, got {text!r}") from None
    if value < lo or (hi is not None and value > hi):
        span = f"{lo}-{hi}" if hi is not None else f">= {lo}"
        raise UserError(f"{flag}: must be {span}, got {text!r}")
    return value


def add_demo_loop_arguments(parser: argparse.ArgumentParser) -> None:
    """The site flags, passed on to both sites; ``--cpu M,F`` pins the master's loop to M and the
    follower's to F (one CPU for both loops would make each wait for the other)."""
    add_loop_arguments(parser, "M,F", "pin the master's loop to CPU M and the follower's to CPU F (default: not pinned)")


def demo_loop_argv(args: argparse.Namespace, rate_hz: float) -> dict[str, list[str]]:
    """Per site, the loop flags to pass on; each site's tuning is checked here first, so a bad value
    stops the demo before any site starts."""
    cpus: list[str | None] = [None, None]
    if args.cpu is not None:
        cpus = args.cpu.split(",")
        if len(cpus) != 2:
            raise UserError(f"--cpu: expected M,F (the master's CPU, the follower's CPU), got {args.cpu!r}")
        if cpus[0] == cpus[1]:
            raise UserError(f"--cpu: the two loops need two CPUs, got {args.cpu!r}")
    argv = {}
    for site, cpu in zip(SITE_ORDER, cpus):
        site_args = argparse.Namespace(**{**vars(args), "cpu": cpu})
        tuning_from_args(site_args, rate_hz)
        argv[site] = loop_argv(site_args)
    return argv


def loop_argv(args: argparse.Namespace) -> list[str]:
    """The loop flags of ``args`` as argv for a site process."""
    argv = ["--gc-freeze" if args.gc_freeze else "--no-gc-freeze", "--spin-us", str(args.spin_us)]
    for flag, value in (("--cpu", args.cpu), ("--rt-priority", args.rt_priority),
                        ("--rt-io-priority", args.rt_io_priority)):
        if value is not None:
            argv += [flag, str(value)]
    return argv

