"""``telecath master`` and ``telecath follower``: run one site (two-machine use, or as
child processes of ``telecath demo``).

On SIGINT/SIGTERM (or after ``--duration``) the site stops its loop, writes its
summary (``--summary FILE``, and as the last stdout line with ``--json``) and closes
its Zenoh session.
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import threading

from sim.scripted import MOTIONS, motion_by_name, scenario_motion
from telecath.cli import haptic_setup
from telecath.core.errors import UserError
from telecath.core.joints import JointLimits, Joints
from telecath.cli.loop_flags import add_loop_arguments, tuning_from_args
from telecath.core.loop import LoopTuning, StopFlag, set_loop_tuning, tuned_loop_thread
from telecath.core.status import encode_json
from telecath.core.units import parse_duration, parse_fraction, parse_positive_float
from transport.flags import (
    add_impairment_arguments,
    add_rate_argument,
    add_session_argument,
    profile_from_args,
    rate_from_args,
    session_from_args,
)
from transport.runtime import SiteRuntime
from transport.session import add_transport_arguments, transport_from_args

SITE_SWITCH_INTERVAL_S = 0.0005
CONTROL_MODES = ("open", "closed")
# --tracker-* flag -> (default, TrackerConfig field): the simulated tracker of --control closed (sim/tracker.py)
TRACKER_FLAGS = {"--tracker-rate": ("40", "rate_hz"), "--tracker-latency": ("20ms", "latency_s"),
                 "--tracker-noise": ("0.5", "noise_mm"), "--tracker-dropout": ("0", "dropout")}
NEVER_S = 1e9  # the end of an outage window without one: the tracker does not come back
DEFAULT_HOLD_AFTER = "2s"  # --tracker-hold-after
HOLD_AFTER_RANGE_S = (0.2, 60.0)  # above the 0.15 s fallback timeout; a minute of open loop at most


def add_arguments(parser: argparse.ArgumentParser, name: str) -> None:
    add_session_argument(parser)
    add_rate_argument(parser)
    parser.add_argument("--duration", metavar="SECONDS", help="stop after this long (default: run until Ctrl-C)")
    parser.add_argument("--json", action="store_true", help="print the summary as one JSON line at the end")
    parser.add_argument("--summary", metavar="FILE", help="write the summary JSON to FILE at the end")
    parser.add_argument("--headless", action="store_true", help="no live view (the default for a single site)")
    parser.add_argument("--dashboard", action="store_true",
                        help="show the live dashboard in this terminal (a separate process, read-only)")
    parser.add_argument("--events", action="store_true", help="print JSON event lines (ready, stopped) on stdout")
    if name == "master":
        parser.add_argument("--operator", default="sweep", choices=sorted(MOTIONS),
                            help="scripted operator motion (default sweep)")
        parser.add_argument("--scenario", metavar="NAME|FILE.toml",
                            help="play an experiment scenario instead of --operator (docs/experiments.md)")
        parser.add_argument("--scenario-repeat", type=int, metavar="N", help="--scenario: repeat the cycle N times")
        parser.add_argument("--scenario-speed", metavar="T,R,B",
                            help="--scenario: the follower's speed limits to time it against (default: JointLimits)")
        parser.add_argument("--scale", default="1,1,1", metavar="T,R,B",
                            help="follower = scale × master per DOF (default 1,1,1)")
        parser.add_argument("--master-device", default="sim", metavar="{sim,keyboard,serial:PATH[,baud=N]}",
                            help="sim: the scripted operator (or --hand); keyboard: drive the handle from this "
                                 "terminal's keys; serial:PATH: the handle's board, real or emulated (docs/serial.md) "
                                 "(default sim)")
        parser.add_argument("--record-steps", action="store_true", help=argparse.SUPPRESS)
        parser.add_argument("--session-id", help=argparse.SUPPRESS)
    else:
        parser.add_argument("--watchdog", default="100ms", metavar="DURATION",
                            help="HOLD after this long without a valid command (default 100ms)")
        parser.add_argument("--max-age", metavar="DURATION",
                            help="drop commands older than this relative to the freshest (default: --watchdog)")
        parser.add_argument("--record-apply", action="store_true", help=argparse.SUPPRESS)
        # start-up: the follower's mechanism and catheter modules (numpy) load only for `telecath follower`
        from follower_site import catheter_sim, mechanism_device

        mechanism_device.add_arguments(parser)
        catheter_sim.add_arguments(parser)
    add_control_arguments(parser, tracker=name == "follower")
    add_loop_arguments(parser)
    add_transport_arguments(parser)
    add_impairment_arguments(parser)
    haptic_setup.add_site_arguments(parser, name)


def add_control_arguments(parser: argparse.ArgumentParser, tracker: bool = True) -> None:
    """``--control open|closed`` and, where the tracker runs (the follower, the demo), its flags."""
    g = parser.add_argument_group("closed-loop tip tracking (docs/closed_loop.md)")
    g.add_argument("--control", default="open", metavar="{open,closed}",
                   help="open (default): the follower follows joint setpoints; closed: the master sends tip targets "
                        "and the follower tracks them from its tip tracker (both sites need the same)")
    if not tracker:
        return
    g.add_argument("--tracker-rate", metavar="HZ", help="--control closed: the simulated tracker's rate, 40-250 Hz "
                                                        "(default 40: NDI Aurora)")
    g.add_argument("--tracker-latency", metavar="DURATION", help="--control closed: from a measurement to its "
                                                                 "delivery (default 20ms)")
    g.add_argument("--tracker-noise", metavar="MM", help="--control closed: Gaussian noise per axis, 0-20 mm "
                                                         "(default 0.5)")
    g.add_argument("--tracker-dropout", metavar="P", help="--control closed: chance a sample is lost, e.g. 5%% or "
                                                          "0.05 (default 0)")
    g.add_argument("--tracker-hold-after", metavar="DURATION",
                   help="--control closed: a fallback to open loop (no tracker sample for 0.15 s) that lasts this "
                        f"long HOLDs the follower (tracker_lost), {HOLD_AFTER_RANGE_S[0]:g}-{HOLD_AFTER_RANGE_S[1]:g} s "
                        f"(default {DEFAULT_HOLD_AFTER}; follower_site/tip_control.py)")
    g.add_argument("--tracker-outage", action="append", default=[], metavar="START[,END]",
                   help="--control closed: the tracker delivers nothing from START to END after the follower starts "
                        "(no END: it never comes back; the follower falls back to open loop, then HOLDs "
                        "tracker_lost); repeatable. SIGUSR1 to the follower stops it for good")


def control_from_args(args: argparse.Namespace) -> str:
    if args.control not in CONTROL_MODES:
        raise UserError(f"--control: expected open or closed, got {args.control!r}")
    return args.control


def tracker_config_from_args(args: argparse.Namespace, start_s: float = 0.0):
    """The simulated tracker of ``--control closed`` (sim.tracker.TrackerConfig, outage windows shifted
    to start at ``start_s`` on the follower's clock); None with ``--control open`` (UserError if a
    tracker flag was given then)."""
    given = [flag for flag in (*TRACKER_FLAGS, "--tracker-outage", "--tracker-hold-after")
             if getattr(args, _dest(flag), None)]
    if control_from_args(args) == "open":
        if given:
            raise UserError(f"{given[0]}: needs --control closed")
        return None
    value = {flag: getattr(args, _dest(flag)) or default for flag, (default, _) in TRACKER_FLAGS.items()}
    outages = tuple(_outage(text, start_s) for text in args.tracker_outage)
    # start-up: the tracker model loads only for --control closed
    from sim.tracker import TrackerConfig, TrackerConfigError

    fields = {"rate_hz": parse_positive_float(value["--tracker-rate"], "--tracker-rate"),
              "latency_s": parse_duration(value["--tracker-latency"], "--tracker-latency"),
              "noise_mm": parse_positive_float(value["--tracker-noise"], "--tracker-noise", strict=False),
              "dropout": parse_fraction(value["--tracker-dropout"], "--tracker-dropout")}
    try:
        return TrackerConfig(**fields, outages=outages, seed=getattr(args, "seed", 0) or 0)
    except TrackerConfigError as exc:
        field = str(exc).removeprefix("tracker ").partition(":")[0]
        flag = next((f for f, (_, name) in TRACKER_FLAGS.items() if name == field), "--tracker-outage")
        shown = f"{fields['latency_s'] * 1e3:g} ms" if field == "latency_s" else repr(value.get(flag))
        raise UserError(f"{flag}: {_TRACKER_RANGES.get(field, exc)}, got {shown}") from None


_TRACKER_RANGES = {"rate_hz": "must be 40 to 250 Hz", "latency_s": "must be below 1 s", "noise_mm": "must be 0 to 20 mm",
                   "dropout": "must be below 100%"}


def check_tracker_flags(args: argparse.Namespace) -> bool:
    """UserError for a bad --control or --tracker-* flag; whether the control is closed."""
    if tracker_config_from_args(args) is None:
        return False
    tracker_hold_after_s(args)
    return True


def tracker_hold_after_s(args: argparse.Namespace) -> float:
    """``--tracker-hold-after`` (s): how long the closed loop may run open on its model before the HOLD."""
    text = getattr(args, "tracker_hold_after", None) or DEFAULT_HOLD_AFTER
    hold_after = parse_duration(text, "--tracker-hold-after")
    low, high = HOLD_AFTER_RANGE_S
    if not low <= hold_after <= high:
        raise UserError(f"--tracker-hold-after: must be {low:g} to {high:g} s, got {text}")
    return hold_after


def _dest(flag: str) -> str:
    return flag.removeprefix("--").replace("-", "_")


def _outage(text: str, start_s: float) -> tuple[float, float]:
    begin, _, end = text.partition(",")
    t0 = parse_duration(begin.strip(), "--tracker-outage")
    t1 = parse_duration(end.strip(), "--tracker-outage") if end.strip() else NEVER_S
    if t1 <= t0:
        raise UserError(f"--tracker-outage: END must be after START, got {text!r}")
    return (start_s + t0, start_s + t1)


def control_argv(args: argparse.Namespace, site: str) -> list[str]:
    """The control flags to pass to a site process (``telecath demo``): --control for both, the
    tracker's for the follower."""
    argv = ["--control", args.control]
    if site == "follower":
        for flag in (*TRACKER_FLAGS, "--tracker-hold-after"):
            if getattr(args, _dest(flag), None):
                argv += [flag, getattr(args, _dest(flag))]
        for window in args.tracker_outage:
            argv += ["--tracker-outage", window]
    return argv


def _parse_scale(text: str, flag: str = "--scale"):
    parts = text.split(",")
    try:
        values = [float(p) for p in parts]
    except ValueError:
        values = []
    if len(values) != 3 or not all(v > 0 for v in values):
        raise UserError(f"{flag}: expected three positive numbers T,R,B, got {text!r}")
    return Joints.of(values)


def _master_device(text: str, simulated):
    """``--master-device``: the simulated handle, the keyboard, or a serial board."""
    if text == "sim":
        return simulated
    if text == "keyboard":
        # start-up: the keyboard and serial devices load only when asked for
        from master_site.keyboard_device import KeyboardMasterDevice

        return KeyboardMasterDevice.from_terminal()
    if text.startswith("serial:"):
        from master_site.serial_device import device_from_spec

        return device_from_spec(text)
    raise UserError(f"--master-device: expected sim, keyboard or serial:PATH[,baud=N], got {text!r}")


def _master_motion(args: argparse.Namespace):
    """The scripted operator: ``--scenario`` (timed against ``--scenario-speed``) or ``--operator``."""
    if not args.scenario:
        return motion_by_name(args.operator)
    limits = JointLimits()
    if args.scenario_speed:
        limits = JointLimits(max_speed=_parse_scale(args.scenario_speed, "--scenario-speed"))
    if args.scenario_repeat is not None and args.scenario_repeat < 1:
        raise UserError(f"--scenario-repeat: must be >= 1, got {args.scenario_repeat}")
    return scenario_motion(args.scenario, limits, repeat=args.scenario_repeat)


def run(args: argparse.Namespace) -> int:
    # The loop thread sleeps most of each period; when it wakes while a Zenoh callback or a
    # status query holds the GIL, it waits up to the switch interval (5 ms by default).
    sys.setswitchinterval(SITE_SWITCH_INTERVAL_S)
    site = args._command
    session = session_from_args(args)
    rate = rate_from_args(args)
    duration = parse_duration(args.duration, "--duration") if args.duration else None
    profile = profile_from_args(args)
    tuning = tuning_from_args(args, rate)
    transport = transport_from_args(args)
    previous_tuning = set_loop_tuning(tuning)  # the site's LoopTimer and run_fixed_rate read it
    try:
        return _run_site(args, site, session, rate, duration, profile, transport, tuning)
    finally:
        set_loop_tuning(previous_tuning)


def _run_site(args: argparse.Namespace, site: str, session: str, rate: float, duration: float | None,
              profile, transport, tuning: LoopTuning) -> int:
    if site == "master":
        # start-up: `telecath master` and `telecath follower` share this module; each loads only its own site
        from master_site.core import MasterCoreConfig
        from master_site.sim_device import ScriptedMasterDevice
        from master_site.site import MasterConfig, MasterSite

        config = MasterConfig(core=MasterCoreConfig(rate_hz=rate, scale=_parse_scale(args.scale),
                                                    **_master_control(control_from_args(args))),
                              record_step_times=args.record_steps)
        device = ScriptedMasterDevice(_master_motion(args))
        config, device = haptic_setup.master_parts(args, config, device)
        device = _master_device(args.master_device, device)
        runtime = SiteRuntime("master", session, transport, profile)
        node = MasterSite(runtime, device, config, session_id=args.session_id)
    else:
        # start-up: the follower's own site (numpy), not loaded by `telecath master`
        from follower_site import mechanism_device, serial_device
        from follower_site.core import FollowerCoreConfig
        from follower_site.safety import SafetyConfig
        from follower_site.site import FollowerConfig, FollowerSite

        watchdog = parse_duration(args.watchdog, "--watchdog")
        if watchdog <= 0:
            raise UserError("--watchdog: must be > 0")
        max_age = parse_duration(args.max_age, "--max-age") if args.max_age else watchdog
        safety = SafetyConfig(watchdog_s=watchdog, max_age_s=max_age, limits=serial_device.serial_limits(args))
        _check_follower_control(args)  # before the feeder homes
        config = FollowerConfig(rate_hz=rate, core=FollowerCoreConfig(safety=safety),
                                record_apply_times=args.record_apply)
        device = haptic_setup.follower_device(args, safety.limits)
        device = mechanism_device.device_from_args(args, safety.limits, device)  # homes the feeder
        device = serial_device.device_from_args(args, safety.limits, device)  # --follower-device serial:PATH, homed
        haptics = haptic_setup.follower_haptics(args, device, rate)
        catheter = haptic_setup.follower_catheter(args, device)
        runtime = SiteRuntime("follower", session, transport, profile)
        node = FollowerSite(runtime, device, config, haptics=haptics, catheter=catheter,
                            **_follower_control(args, runtime, device, catheter, safety.limits))

    viewer = _start_dashboard(session, transport) if args.dashboard and not args.headless else None
    stop = StopFlag()
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, stop.set)
        signal.signal(signal.SIGTERM, stop.set)
        if getattr(node, "tracker_link", None) is not None:  # SIGUSR1: the tracker stops (demo --fault stop-tracker)
            signal.signal(signal.SIGUSR1, lambda *_: node.stop_tracker())
    try:
        # this (main) thread runs the loop: pinned / SCHED_FIFO before 'ready', so a refusal stops the start
        with tuned_loop_thread(tuning):
            if args.events:
                _event("ready", site=site, session=session, impairment=profile.to_dict(),
                       transport=transport.describe(), loop=tuning.describe())
            elif not args.json:
                print(f"telecath {site}: session {session!r}, {rate:g} Hz, impairment {profile.to_dict()}, "
                      f"loop {tuning.describe()}; Ctrl-C to stop", file=sys.stderr)
            node.run(stop, duration)
        runtime.leave()  # the peer sees this site gone now, not on its watchdog while we write what follows
        summary = node.summary()
        haptic_setup.write_trace(args, node)
    finally:
        if viewer is not None:
            viewer.terminate()
            viewer.wait(timeout=5)
        node.close()
        runtime.close()
    payload = encode_json(summary)
    if args.summary:
        with open(args.summary, "wb") as fh:
            fh.write(payload)
    if args.events:
        _event("stopped", site=site)
    if args.json:
        print(payload.decode())
    return 0


def _master_control(control: str) -> dict:
    """MasterCoreConfig fields of ``--control``: closed sends the tip target of each setpoint too."""
    if control == "open":
        return {}
    from telecath.experiments.closed_loop import tip_space

    return {"control": "closed", "tip_space": tip_space()}


NEEDS_CATHETER = "--control closed: the simulated tracker needs the catheter model (--tip-rate > 0)"


def _check_follower_control(args: argparse.Namespace) -> None:
    """UserError for bad --control/--tracker-* flags, or closed control without a catheter model."""
    if check_tracker_flags(args) and parse_positive_float(args.tip_rate, "--tip-rate", strict=False) == 0:
        raise UserError(NEEDS_CATHETER)


def _follower_control(args: argparse.Namespace, runtime, device, catheter, limits) -> dict:
    """FollowerSite's tip controller and tracker for ``--control closed`` (none for open).

    The controller is the one the lockstep experiments run (telecath.experiments.closed_loop): its
    model is the bare catheter's tip map (it does not know a --marker-g marker), the shipped knob
    model and this follower's --shaft-play-t/-r; the simulated tracker samples the catheter's tip."""
    tracker = tracker_config_from_args(args, start_s=runtime.clock())
    if tracker is None:
        return {}
    if catheter is None:
        raise UserError(NEEDS_CATHETER)
    from follower_site import catheter_sim
    from sim.tracker import SimulatedTracker
    from telecath.experiments.closed_loop import ClosedLoopSettings, feeder_reach_mm, tip_controller

    settings = ClosedLoopSettings(tracker=tracker, fallback_hold_s=tracker_hold_after_s(args))
    controller = tip_controller(settings, limits, *catheter_sim.shaft_play(args),
                                parse_positive_float(args.marker_g, "--marker-g", strict=False),
                                feeder_reach_mm=feeder_reach_mm(device))
    return {"tip_control": controller, "tracker": SimulatedTracker(tracker)}


def _start_dashboard(session: str, transport):
    """Run ``telecath dashboard`` as a child process, connected to this site's endpoint.

    A process of its own: rendering never competes with the control loop for the GIL.
    """
    endpoints = [ep.replace("0.0.0.0", "127.0.0.1") for ep in transport.listen] or list(transport.connect)
    if not endpoints:
        raise UserError("--dashboard needs --listen or --connect so the dashboard can reach this site")
    argv = [sys.executable, "-m", "telecath.cli", "dashboard", "--session", session, "--screen"]
    if transport.config_file:  # a deployment's TLS files: the dashboard reads as this site's identity
        argv += ["--config", transport.config_file, "--mode", "client" if not transport.listen else "peer"]
    for ep in endpoints:
        argv += ["--connect", ep]
    return subprocess.Popen(argv)


def _event(name: str, **fields) -> None:
    print(json.dumps({"event": name, **fields}), flush=True)
