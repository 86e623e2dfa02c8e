"""``telecath board-emulator``: a simulated board behind a pseudo-terminal or on an existing serial
device, speaking the serial protocol (docs/serial.md), so a site's serial driver can be run without
hardware:

    telecath board-emulator --board follower --port /tmp/follower.tty &      # a new pty linked there
    telecath follower --follower-device serial:/tmp/follower.tty ...
    telecath board-emulator --board follower --port /dev/ttyUSB0 --baud 1000000   # a device: the host at
                                                                     # the other end of a null-modem cable

It prints one JSON line ``{"event": "ready", "path": ..., "port": ...}`` on stdout (then
``stalled``, ``resumed``, ``unplugged``, ``replugged`` as they happen) and runs until Ctrl-C or
``--duration``. Faults count from the host's first frame: ``--stall 200ms@5s`` freezes the board,
``--unplug 8s@10s`` pulls the port for 8 s (the board loses power: it comes back un-homed).
On a loaded machine ``--rt-priority N`` runs the board loop SCHED_FIFO (the sites' loop flag:
a real board's timer never waits for a scheduler; ``telecath demo --rt-priority N`` passes it on).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading

from telecath.cli.loop_flags import add_rt_priority_argument, rt_priority_from_args
from telecath.core.errors import UserError
from telecath.core.loop import LoopTuning, tuned_loop_thread
from telecath.core.units import parse_duration, parse_float
from transport.serial.port import DEFAULT_BAUD

BOARDS = ("follower", "master")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--board", required=True, choices=BOARDS, help="which board to emulate")
    parser.add_argument("--pty", action="store_true",
                        help="serve on a new pseudo-terminal (the default without --port; with --port PATH, PATH "
                             "must not exist yet)")
    parser.add_argument("--port", metavar="PATH|DEV",
                        help="a path that does not exist: a symlink to the new pseudo-terminal, kept across --unplug; "
                             "an existing serial device or pty (e.g. /dev/ttyUSB0, one end of a socat pair): serve on "
                             "it (default: a new pty, its /dev/pts path printed)")
    parser.add_argument("--baud", default=str(DEFAULT_BAUD), metavar="N",
                        help=f"--port DEV: the line's baud rate (default {DEFAULT_BAUD}; a pty has none)")
    parser.add_argument("--rate", default="1000", metavar="HZ", help="board tick and state rate (default 1000)")
    parser.add_argument("--duration", metavar="SECONDS", help="stop after this long (default: until Ctrl-C)")
    add_rt_priority_argument(parser, "the board loop")  # a real board's timer never waits for a scheduler
    g = parser.add_argument_group("faults (both directions; times from the host's first frame)")
    g.add_argument("--corrupt", default="0", metavar="BER", help="flip each bit with this probability (e.g. 1e-4)")
    g.add_argument("--drop-bytes", default="0", metavar="P", help="lose each byte with this probability (e.g. 1e-4)")
    g.add_argument("--stall", metavar="DURATION@TIME", help="freeze the board for DURATION at TIME (e.g. 200ms@5s)")
    g.add_argument("--unplug", metavar="DURATION[@TIME]",
                   help="pull the port for DURATION at TIME (default at 5 s; e.g. 8s); needs --port (on a device: "
                        "the board powers off, silent, and the device stays open)")
    g.add_argument("--seed", default="0", metavar="N", help="seed of the bit errors and byte loss (default 0)")
    f = parser.add_argument_group("follower board")
    f.add_argument("--stroke-mm", metavar="MM", help="feeder cart stroke: must match the follower site's")
    f.add_argument("--cart-mm-per-rev", metavar="MM", help="cart travel per pinion revolution: must match the site's")
    m = parser.add_argument_group("master board")
    m.add_argument("--operator", default="sweep", metavar="NAME", help="scripted operator moving the handle (default sweep)")
    m.add_argument("--hand", choices=("contact",),
                   help="the physical master (inertia, friction, motors) held by an impedance hand instead")
    m.add_argument("--contact-at", default="10", metavar="MM", help="--hand contact: distance to the wall (default 10)")


def _faults(args):
    from transport.serial.pty_board import LineFaults, Spell

    stall = None
    if args.stall:
        if "@" not in args.stall:
            raise UserError(f"--stall: expected DURATION@TIME, e.g. 200ms@5s, got {args.stall!r}")
        stall = Spell.parse(args.stall, "--stall")
    unplug = Spell.parse(args.unplug, "--unplug") if args.unplug else None
    if unplug is not None and not args.port:
        raise UserError("--unplug: needs --port PATH, so the host finds the board again behind the same path")
    try:
        seed = int(args.seed)
    except ValueError:
        raise UserError(f"--seed: expected a whole number, got {args.seed!r}") from None
    return LineFaults(corrupt=parse_float(args.corrupt, "--corrupt", 0.0, 0.999),
                      drop_bytes=parse_float(args.drop_bytes, "--drop-bytes", 0.0, 0.999),
                      stall=stall, unplug=unplug, seed=seed)


def _model(args, rate_hz: float):
    if args.board == "follower":
        # start-up: each board loads only its own site package
        from dataclasses import replace

        from follower_site.board_emulator import FollowerBoard
        from follower_site.mechanism_device import SIM_START, config_from_args

        config = replace(config_from_args(args).mcu_config(), rate_hz=rate_hz)
        return FollowerBoard(config, initial=SIM_START)
    from master_site.board_emulator import MasterBoard
    from master_site.haptic_device import HapticMasterDevice
    from master_site.sim_device import ScriptedMasterDevice
    from sim.operator import ContactScript, ImpedanceOperator
    from sim.scripted import motion_by_name
    from sim.tissue import parse_wall_position

    if args.hand == "contact":
        wall = parse_wall_position(args.contact_at, "--contact-at")
        return MasterBoard(lambda: HapticMasterDevice(ImpedanceOperator(ContactScript(wall_mm=wall))), rate_hz)
    motion = motion_by_name(args.operator)
    return MasterBoard(lambda: ScriptedMasterDevice(motion), rate_hz)


def _event(name: str, **fields) -> None:
    print(json.dumps({"event": name, **fields}), flush=True)
    if name == "ready":
        print(f"telecath board-emulator: {fields['board']} board on {fields['port']}; Ctrl-C to stop", file=sys.stderr)
    if name == "stopped":  # also in the log a supervisor keeps (telecath demo --keep-logs: <board>-board.stderr)
        print(f"telecath board-emulator: stopped {json.dumps(fields)}", file=sys.stderr)


def _baud(text: str) -> int:
    try:
        baud = int(text)
    except ValueError:
        baud = 0
    if baud <= 0:
        raise UserError(f"--baud: expected a positive whole number, got {text!r}")
    return baud


def run(args: argparse.Namespace) -> int:
    from transport.serial.pty_board import BoardRuntime, line_for

    rate = parse_float(args.rate, "--rate", 1.0, 20000.0, unit="Hz")
    tuning = LoopTuning(rt_priority=rt_priority_from_args(args))
    duration = parse_duration(args.duration, "--duration") if args.duration else None
    faults = _faults(args)
    line = line_for(args.port, args.pty, _baud(args.baud))
    model = _model(args, rate)
    stop = threading.Event()
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, lambda *_: stop.set())
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
    runtime = BoardRuntime(model, line, faults, on_event=_event)
    try:
        with tuned_loop_thread(tuning):  # the board loop runs on this thread, the emulator's only one
            runtime.run(stop, duration)
    except FileExistsError as exc:
        raise UserError(f"--port {args.port}: {exc}") from None
    _event("stopped", frames_rx=runtime.frames_rx, frames_tx=runtime.frames_tx, errors_sent=runtime.errors_sent,
           flipped_bits=runtime.rx_faults.flipped_bits + runtime.tx_faults.flipped_bits,
           dropped_bytes=runtime.rx_faults.dropped_bytes + runtime.tx_faults.dropped_bytes,
           **runtime.timing(), **getattr(model, "counters", dict)())
    return 0
