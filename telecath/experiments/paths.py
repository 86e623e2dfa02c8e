"""``telecath experiment paths``: the paper's approaching and path-tracking tests, over the real system.

Per scenario (``sim/data/scenarios/*.toml``) this starts a follower site (which hosts the
catheter model and publishes its tip at 250 Hz) and a master site that plays the scenario
(``telecath master --scenario``) through Zenoh, with the impairment flags applied to both.
This process only observes: it records every stream to ``<out>/runs/<scenario>/recording.mcap``
(:class:`telecath.observe.recording.SessionRecorder`), samples the tip stream with the simulated
motion capture (:mod:`sim.mocap`) and logs the master's commands (seq, send time, setpoint).
Afterwards it pairs every capture frame with the desired pose (ideal kinematics) and reports
the errors (:mod:`telecath.experiments.metrics`, :mod:`telecath.experiments.report`).

``--sweep delay=0,50,100ms --sweep loss=0,5%`` repeats that over the grid of impairments.
``--lockstep`` plays the same runs on the shipped cores on one simulated clock instead
(:mod:`telecath.experiments.paths_lockstep`; no MCAP), ``--jobs`` of them at once.
Known state: every scenario starts with a fresh follower at home (0, 0, 0) (checked from its
first tip sample) and a master whose handle starts at the scenario's start pose, so the master's
indexing maps scenario actuation 1:1 onto follower joints; a path scenario's repeats follow
one another from the path's start pose without a restart (docs/experiments.md).
"""

from __future__ import annotations

import argparse
import copy
import itertools
import json
import os
import re
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from follower_site.catheter_sim import add_shaft_play_arguments, shaft_play
from follower_site.mechanism_device import follower_limits
from sim.mocap import MocapConfig, MotionCapture
from sim.scenario import POINT_WINDOW_S, ScenarioMotion, load_scenario
from telecath.core import keys
from telecath.core.errors import UserError
from telecath.core.joints import JointLimits
from telecath.core.messages import decoder_for
from telecath.core.status import FollowerSummary, load_summary
from telecath.core.units import parse_duration
from telecath.experiments import metrics, report
from telecath.experiments.supervisor import SitePair
from transport.flags import (
    IMPAIRMENT_FLAGS,
    add_impairment_arguments,
    add_session_argument,
    impairment_argv,
    profile_from_args,
    rate_from_args,
    session_from_args,
    stderr_progress,
)
from transport.impairment import profile_from_flags
from transport.ports import free_tcp_port

if TYPE_CHECKING:
    from telecath.experiments.paths_lockstep import LockstepJob

DEFAULT_SCENARIOS = ("approaching", "circular", "infinity", "spiral")
DEFAULT_SWEEP_SCENARIO = "circular"
DEFAULT_RATE_HZ = "500"
DEFAULT_WATCHDOG = "250ms"
DEFAULT_FOLLOWER_DEVICE = "mechanism"  # the follower site's own default
START_TOLERANCE = (0.5, 1.0, 1.0)  # the follower must start this close to home (mm, deg, deg)
PATH_SAMPLE_S = 0.002  # spacing of the densely sampled desired path (s of scenario time)
SITE_START_S = 4.0  # rough cost of starting the two sites, for the time estimate
_SWEEP = re.compile(r"^(?P<key>[a-z]+)=(?P<values>.+)$")
_VALUE = re.compile(r"^(?P<num>[-+]?[0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)(?P<unit>[a-zµ%]*)$")


# ----------------------------------------------------------------------------- arguments
def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_session_argument(parser, default="paths")
    parser.add_argument("--scenario", action="append", default=[], metavar="NAME|FILE.toml",
                        help=f"scenario to run, repeatable (default: {', '.join(DEFAULT_SCENARIOS)}; with --sweep: "
                             f"{DEFAULT_SWEEP_SCENARIO})")
    parser.add_argument("--repeat", type=int, metavar="N", help="repeats per scenario (default: the file's, 5; "
                                                                 "with --sweep: 1)")
    parser.add_argument("--sweep", action="append", default=[], metavar="FLAG=V1,V2,...",
                        help="run the grid of these impairment values, e.g. delay=0,50,100,200ms loss=0,5,10%% "
                             f"(flags: {', '.join(IMPAIRMENT_FLAGS)}; a trailing unit applies to all values)")
    parser.add_argument("--out", metavar="DIR", help="report, figures and recordings (default: ./paths-<time>)")
    parser.add_argument("--json", action="store_true",
                        help="print the results as one JSON object, the last stdout line")
    parser.add_argument("--follower-device", choices=("mechanism", "lag"), default=DEFAULT_FOLLOWER_DEVICE,
                        help="the follower's device (default mechanism: handler + grip-insert-release feeder behind "
                             "the sequencer, as `telecath follower`; lag: joints with a first-order lag at the speed "
                             "limits)")
    parser.add_argument("--watchdog", default=DEFAULT_WATCHDOG, metavar="DURATION",
                        help=f"follower watchdog (default {DEFAULT_WATCHDOG}: CPU stalls of ~100 ms on a shared 2-core "
                             "machine must not HOLD an open-loop run; HOLDs are counted in the report)")
    add_shaft_play_arguments(parser)
    parser.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    parser.add_argument("--lockstep", action="store_true",
                        help="run both sites' shipped cores, the follower mechanism, catheter and motion capture in "
                             "worker processes on one simulated clock (no Zenoh, no OS timing): deterministic per "
                             "--seed and faster than real time; no MCAP recording is written")
    parser.add_argument("--jobs", type=int, metavar="N",
                        help="--lockstep: run this many scenario runs at once, one process each (default: the CPU "
                             "count)")
    g = parser.add_argument_group("closed-loop tip tracking (docs/closed_loop.md)")
    g.add_argument("--control", choices=("open", "closed"), default="open",
                   help="open (default): the paper's joint mapping; closed: the master commands tip targets and the "
                        "follower tracks them from a simulated tracker, reported beside the same runs in open loop "
                        "(with --lockstep or over the real-time sites)")
    g.add_argument("--tracker-rate", type=float, default=40.0, metavar="HZ",
                   help="simulated tracker rate, 40-250 (default 40: NDI Aurora)")
    g.add_argument("--tracker-noise", type=float, default=0.5, metavar="MM", help="tracker noise per axis (default 0.5)")
    g.add_argument("--tracker-latency", type=float, default=20.0, metavar="MS", help="tracker latency (default 20)")
    g.add_argument("--tracker-dropout", type=float, default=0.0, metavar="P",
                   help="chance that a tracker sample is lost (default 0)")
    parser.add_argument("--rate", default=DEFAULT_RATE_HZ, metavar="HZ",
                        help=f"both sites' loop rate (default {DEFAULT_RATE_HZ} Hz: on 2 cores the two 1 kHz loops "
                             "plus this recorder overrun; see docs/experiments.md)")
    add_impairment_arguments(parser)


# ----------------------------------------------------------------------------- sweep parsing
def parse_sweep(specs: list[str]) -> list[tuple[str, list[str]]]:
    """``["delay=0,50,100ms", "loss=0,5%"]`` -> [("delay", ["0ms", "50ms", "100ms"]), ("loss", ["0%", "5%"])].

    A unit written on the last value only applies to the values written without one. Every
    value is checked as the impairment flag would check it.
    """

    axes: list[tuple[str, list[str]]] = []
    for spec in specs:
        match = _SWEEP.match(spec.strip())
        if not match:
            raise UserError(f"--sweep: expected FLAG=V1,V2,... (e.g. delay=0,50,100ms), got {spec!r}")
        key = match.group("key")
        if key not in IMPAIRMENT_FLAGS:
            raise UserError(f"--sweep: {key!r} is not an impairment flag (one of {', '.join(IMPAIRMENT_FLAGS)})")
        if key in (name for name, _ in axes):
            raise UserError(f"--sweep: {key} given twice")
        raw = [v.strip() for v in match.group("values").split(",")]
        if any(not v for v in raw):
            raise UserError(f"--sweep {key}: empty value in {spec!r}")
        parsed = []
        for v in raw:
            m = _VALUE.match(v)
            if not m:
                raise UserError(f"--sweep {key}: {v!r} is not a number with an optional unit")
            parsed.append((m.group("num"), m.group("unit")))
        unit = parsed[-1][1]
        values = [num + (u or unit) for num, u in parsed]
        if len(set(values)) != len(values):
            raise UserError(f"--sweep {key}: repeated value in {spec!r}")
        for value in values:
            try:
                profile_from_flags(**{key: [value]})
            except UserError as exc:
                raise UserError(f"--sweep {key}: {exc}") from None
        axes.append((key, values))
    return axes


def sweep_cells(axes: list[tuple[str, list[str]]]) -> list[dict[str, str]]:
    """The grid of a parsed sweep, first axis slowest: [{"delay": "0ms", "loss": "0%"}, ...]."""
    names = [name for name, _ in axes]
    return [dict(zip(names, combo)) for combo in itertools.product(*(values for _, values in axes))]


def cell_args(args: argparse.Namespace, cell: dict[str, str]) -> argparse.Namespace:
    """``args`` with the swept impairment flags replaced by the cell's values (both directions)."""
    out = copy.copy(args)
    for name, value in cell.items():
        setattr(out, name, [value])
    return out


# ----------------------------------------------------------------------------- run one scenario
@dataclass
class RunData:
    """What one scenario run left: capture frames, the master's commands, the scenario timeline, site summaries."""

    scenario: object  # sim.scenario.Scenario
    motion: object  # sim.scenario.ScenarioMotion
    frames: object  # sim.mocap.MocapFrames
    commands: np.ndarray  # (n, 5): seq, t_send, T, R, B (engaged commands only)
    t0: float  # the master's script time zero (its first command's t_send)
    start_joints: tuple[float, float, float]
    follower: FollowerSummary | None = None  # None: the follower left no readable summary
    wall_s: float = 0.0
    recording: str = ""
    recorder: dict = field(default_factory=dict)


class _CommandLog:
    """The master's commands as this process receives them (unimpaired): callback-safe append."""

    def __init__(self):
        self._decoder = decoder_for("command")
        self.rows: list[tuple] = []
        self.first: tuple[int, float] | None = None  # (seq, t_send) of the first command seen

    def on_sample(self, sample) -> None:
        try:
            cmd = self._decoder.decode(sample.payload.to_bytes())
        except Exception:
            return
        if self.first is None or cmd.seq < self.first[0]:
            self.first = (cmd.seq, cmd.t_send)
        if cmd.engaged:
            sp = cmd.setpoint
            self.rows.append((cmd.seq, cmd.t_send, sp.T_mm, sp.R_deg, sp.B_deg))


class _TipLog:
    def __init__(self, mocap):
        self._decoder = decoder_for("tip")
        self.mocap = mocap
        self.first_measured = None

    def on_sample(self, sample) -> None:
        now = time.monotonic()
        try:
            tip = self._decoder.decode(sample.payload.to_bytes())
        except Exception:
            return
        if self.first_measured is None:
            self.first_measured = tip.measured.as_tuple()
        self.mocap.on_tip(now, tip.position_cm, tip.command_seq)


def follower_speed_limits(device: str):
    """The follower's speed limits as its safety gate will enforce them (read at run time)."""
    limits = JointLimits()
    if device == "mechanism":
        try:
            limits = follower_limits(argparse.Namespace(follower_device="mechanism", stroke_mm=None,
                                                        cart_mm_per_rev=None), limits)
        except Exception as exc:  # the mechanism's config could not be built: fall back, say so
            print(f"telecath: using the default speed limits ({exc})", file=sys.stderr)
    return limits


def run_scenario(args: argparse.Namespace, scenario, run_dir: Path, limits, on_progress=None,
                 control: str = "open") -> RunData:
    """Start the sites, play ``scenario`` and collect the data (see the module docstring); ``control``
    closed: both sites run ``--control closed``, the follower with the ``--tracker-*`` flags' tracker."""
    # zenoh stays out of the lockstep worker processes, which import this module
    from telecath.observe.recording import SessionRecorder
    from transport.session import TransportConfig, open_session

    session = session_from_args(args)
    rate = rate_from_args(args)
    motion = ScenarioMotion(scenario, limits)
    try:
        mocap_config = MocapConfig.from_dict({"seed": int(args.seed), **scenario.mocap})
    except (ValueError, TypeError) as exc:
        raise UserError(f"{scenario.source}: {exc}") from None
    run_dir.mkdir(parents=True, exist_ok=True)
    scenario_file = run_dir / "scenario.toml"
    scenario_file.write_text(_scenario_toml(scenario), encoding="utf-8")
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    shared = ["--session", session, "--rate", str(rate), *impairment_argv(args)]
    speed = ",".join(f"{v:g}" for v in limits.max_speed.as_tuple())
    duration = motion.duration_s + 0.5
    wall_start = time.monotonic()
    z = recorder = None
    commands, tips = _CommandLog(), _TipLog(MotionCapture(mocap_config))
    subs = []
    with SitePair(run_dir, shared, endpoint) as sites:
        try:
            sites.start_follower("--watchdog", args.watchdog, "--follower-device", args.follower_device,
                                 "--marker-g", f"{mocap_config.marker_g:g}",
                                 *_shaft_play_argv(args),
                                 "--summary", str(run_dir / "follower.json"), *_control_argv(args, control, "follower"))
            z = open_session(TransportConfig(connect=(endpoint,)))
            recorder = SessionRecorder(z, session, run_dir / "recording.mcap").start()
            subs.append(z.declare_subscriber(keys.stream_key(session, "master", "command"), commands.on_sample))
            subs.append(z.declare_subscriber(keys.stream_key(session, "follower", "tip"), tips.on_sample))
            _wait_for(lambda: tips.first_measured is not None, 10.0, "no tip samples from the follower (is its "
                                                                     "catheter model on? --tip-rate must be > 0)")
            start = tips.first_measured
            check_start(scenario, start)
            sites.start_master("--duration", f"{duration:g}", "--scenario", str(scenario_file),
                               "--scenario-speed", speed, "--summary", str(run_dir / "master.json"),
                               *_control_argv(args, control, "master"))
            sites.wait_master(duration, scenario.name, on_progress, grace_s=30.0, poll_s=0.25)
        finally:
            for sub in subs:
                try:
                    sub.undeclare()
                except Exception:
                    pass
            sites.stop()  # before the recorder closes: it records the sites to the end
            if recorder is not None:
                recorder.close()
            if z is not None:
                z.close()
    if commands.first is None or not commands.rows:
        raise UserError(f"{scenario.name}: the master never engaged (no engaged commands seen); logs in {run_dir}")
    seq1, t_first = commands.first
    t0 = t_first - (seq1 - 1) / rate  # the script's time zero: the master's first tick (seq 1)
    return RunData(scenario=scenario, motion=motion, frames=tips.mocap.frames(), t0=t0,
                   commands=np.asarray(sorted(commands.rows), dtype=float), start_joints=tuple(start),
                   follower=load_summary(run_dir / "follower.json", FollowerSummary),
                   wall_s=time.monotonic() - wall_start, recording=str(run_dir / "recording.mcap"),
                   recorder={"messages": recorder.message_count if recorder else 0,
                             "dropped": recorder.dropped if recorder else 0})


def _control_argv(args: argparse.Namespace, control: str, site: str) -> list[str]:
    """A site's --control flags for a real-time run (the follower's simulated tracker as --tracker-* say)."""
    if control == "open":
        return []
    argv = ["--control", "closed"]
    if site == "follower":
        argv += ["--tracker-rate", f"{args.tracker_rate:g}", "--tracker-latency", f"{args.tracker_latency:g}ms",
                 "--tracker-noise", f"{args.tracker_noise:g}", "--tracker-dropout", f"{args.tracker_dropout:g}"]
    return argv


def check_start(scenario, start: tuple[float, float, float]) -> None:
    """The follower's first measured joints (mm, deg, deg) must be the scenario's start (within START_TOLERANCE)."""
    if any(abs(a - b) > tol for a, b, tol in zip(start, scenario.start.as_tuple(), START_TOLERANCE)):
        raise UserError(f"{scenario.name}: the follower started at {tuple(round(v, 3) for v in start)}, not at the "
                        f"scenario's start {scenario.start.as_tuple()} (tolerance {START_TOLERANCE})")


def _wait_for(predicate, timeout_s: float, message: str) -> None:
    end = time.monotonic() + timeout_s
    event = threading.Event()
    while not predicate():
        if time.monotonic() > end:
            raise UserError(message)
        event.wait(0.05)


def _scenario_toml(scenario) -> str:
    """The scenario (with the repeat in force) as TOML for the master (a copy is kept with the run)."""
    def seg(section, s):
        lines = [f"[[{section}]]", f"to = [{s.to.T_mm!r}, {s.to.R_deg!r}, {s.to.B_deg!r}]", f"dwell_s = {s.dwell_s!r}"]
        if s.duration_s is not None:
            lines.append(f"duration_s = {s.duration_s!r}")
        if s.label:
            lines.append(f"label = {json.dumps(s.label)}")
        if s.point:
            lines.append("point = true")
        return "\n".join(lines)

    head = [f"name = {json.dumps(scenario.name)}", f"description = {json.dumps(scenario.description)}",
            f"kind = {json.dumps(scenario.kind)}", f"repeat = {scenario.repeat}",
            f"start = [{', '.join(repr(v) for v in scenario.start.as_tuple())}]",
            f"lead_in_s = {scenario.lead_in_s!r}", f"speed_fraction = {scenario.speed_fraction!r}",
            f"ramp_s = {scenario.ramp_s!r}"]
    if scenario.mocap:
        head.append("[mocap]")
        head += [f"{k} = {json.dumps(v)}" for k, v in scenario.mocap.items()]
    body = [seg(section, s) for section in ("setup", "cycle", "teardown") for s in getattr(scenario, section)]
    return "\n".join(head) + "\n\n" + "\n\n".join(body) + "\n"


# ----------------------------------------------------------------------------- analysis
def ideal_positions(kinematics, joints: np.ndarray) -> np.ndarray:
    """Ideal (design) tip positions (n, 3) cm for joints (n, 3) [T, R, B], vectorized.

    The same constant-curvature map as ``CatheterKinematics.ideal_forward`` (tested equal to it):
    tip = origin + T x_w + L (lateral(theta) bend(R) + axial(theta) x_w), theta = gain B.
    """
    joints = np.asarray(joints, dtype=float).reshape(-1, 3)
    frame = kinematics.frame
    axis = np.asarray(frame.insertion_axis, dtype=float)
    axis = axis / np.linalg.norm(axis)
    bend0 = np.asarray(frame.bend_direction, dtype=float)
    bend0 = bend0 / np.linalg.norm(bend0)
    theta = np.radians(kinematics.ideal_gain * joints[:, 2])
    small = np.abs(theta) < 1e-9
    safe = np.where(small, 1.0, theta)
    length_cm = kinematics.params.length_m * 100.0
    lateral = np.where(small, 0.5 * theta, (1.0 - np.cos(theta)) / safe) * length_cm
    axial = np.where(small, 1.0, np.sin(theta) / safe) * length_cm
    r = np.radians(joints[:, 1])[:, None]
    bend = bend0 * np.cos(r) + np.cross(axis, bend0) * np.sin(r)
    origin = np.asarray(frame.origin_cm, dtype=float)
    return origin + (0.1 * joints[:, 0] + axial)[:, None] * axis + lateral[:, None] * bend


def _joints_at(motion, times: np.ndarray) -> np.ndarray:
    return np.array([motion(float(t))[0].as_tuple() for t in times]).reshape(-1, 3)


def analyze_run(run: RunData, kinematics=None) -> dict:
    """Errors of one run. Frames are classified by the script time of the command the follower was executing."""
    from sim.catheter.kinematics import CatheterKinematics  # start-up: scipy, only to analyze a run

    kin = kinematics or CatheterKinematics()
    motion, frames, cmds = run.motion, run.frames, run.commands
    seqs = cmds[:, 0]
    applied = frames.command_seq.astype(float)
    known = (applied >= seqs[0]) & (applied <= seqs[-1])
    t_cmd = np.interp(applied, seqs, cmds[:, 1]) - run.t0  # script time of the command being executed
    setpoints = np.column_stack([np.interp(applied, seqs, cmds[:, k]) for k in (2, 3, 4)])
    segs = [motion.segment_at(float(t)) if ok else None for t, ok in zip(t_cmd, known)]
    # HOLDs during the run; the master leaving at the end ("master_gone") is the normal end of a run
    follower = run.follower
    holds = sum(1 for h in follower.hold_events if h.reason != "master_gone") if follower is not None else None
    base = {"scenario": run.scenario.name, "kind": run.scenario.kind, "repeats": run.scenario.repeat,
            "frames": len(frames), "wall_s": round(run.wall_s, 2), "script_s": round(motion.duration_s, 2),
            "start_joints": [round(v, 4) for v in run.start_joints], "follower_holds": holds,
            "dropped": follower.dropped if follower is not None else None,
            "feeder_faults": [f.get("fault") for f in follower.feeder_totals.faults]
            if follower is not None and follower.feeder_totals is not None else [],
            "recording": run.recording, "recorder": run.recorder,
            "command_age_ms": None}
    if known.any():
        age = (frames.t[known] - run.t0) - t_cmd[known]
        base["command_age_ms"] = round(float(np.median(age)) * 1e3, 2)
    if run.scenario.kind == "approach":
        points = run.scenario.points()
        per_repeat = np.full((run.scenario.repeat, len(points), 3), np.nan)
        point_index = {i: k for k, i in enumerate(idx for idx, s in enumerate(run.scenario.cycle) if s.point)}
        for r in range(run.scenario.repeat):
            for seg in motion.segments:
                if seg.section != "cycle" or seg.repeat != r or not seg.point:
                    continue
                sel = known & (t_cmd >= seg.t_end - POINT_WINDOW_S) & (t_cmd < seg.t_end)
                if sel.any():
                    per_repeat[r, point_index[seg.index]] = frames.position_cm[sel].mean(axis=0)
        stats = metrics.approach_statistics(per_repeat)
        desired = ideal_positions(kin, np.array([p.as_tuple() for p in points]))
        approach = []
        for k, (p, st) in enumerate(zip(points, stats)):
            err = None
            if st["mean_cm"] is not None:
                err = float(np.linalg.norm(np.array(st["mean_cm"]) - desired[k]))
            approach.append({"point": list(p.as_tuple()), "mean_cm": st["mean_cm"], "std_cm": st["std_cm"],
                             "n": st["n"], "ideal_cm": [float(v) for v in desired[k]], "error_to_ideal_cm": err})
        return {**base, "approach": approach, "per_repeat_cm": np.round(per_repeat, 4).tolist()}

    in_cycle = np.array([s is not None and s.section == "cycle" for s in segs], dtype=bool)
    measured = frames.position_cm[in_cycle]
    desired_ta = ideal_positions(kin, setpoints[in_cycle])
    t_wall = frames.t[in_cycle] - run.t0
    desired_wall = ideal_positions(kin, _joints_at(motion, t_wall))
    start, end = motion.cycle_window(0)
    path_t = np.arange(start, end + PATH_SAMPLE_S / 2, PATH_SAMPLE_S)
    path = ideal_positions(kin, _joints_at(motion, path_t))
    repeat_of = np.array([s.repeat for s, ok in zip(segs, in_cycle) if ok], dtype=int)
    return {**base,
            "time_aligned": metrics.time_aligned_errors(measured, desired_ta),
            "path": metrics.path_errors(measured, path),
            "wallclock": metrics.time_aligned_errors(measured, desired_wall),
            "_plot": {"path": path, "measured": measured, "repeat": repeat_of}}


# ----------------------------------------------------------------------------- command
def _load_scenarios(names: list[str], repeat: int | None):
    scenarios = [load_scenario(n) for n in names]
    if repeat is not None:
        if repeat < 1:
            raise UserError(f"--repeat: must be >= 1, got {repeat}")
        scenarios = [s.with_repeat(repeat) for s in scenarios]
    if len({s.name for s in scenarios}) != len(scenarios):
        raise UserError("--scenario: the same scenario is given twice")
    return scenarios


def run(args: argparse.Namespace) -> int:
    shaft_play = _check_flags(args)
    axes = parse_sweep(args.sweep)
    names = args.scenario or ([DEFAULT_SWEEP_SCENARIO] if axes else list(DEFAULT_SCENARIOS))
    scenarios = _load_scenarios(names, args.repeat if args.repeat is not None else (1 if axes else None))
    limits = follower_speed_limits(args.follower_device)
    cells = sweep_cells(axes) if axes else [{}]
    out = Path(args.out) if args.out else Path(f"paths-{time.strftime('%Y%m%d-%H%M%S')}")
    out.mkdir(parents=True, exist_ok=True)
    started = time.monotonic()
    comparison = None
    if args.control == "closed":
        results, comparison = _run_closed_loop(args, cells, scenarios, limits, shaft_play, out)
    elif args.lockstep:
        results = _run_lockstep(lockstep_jobs(args, cells, scenarios, limits, shaft_play), cells, scenarios,
                                args.jobs or os.cpu_count() or 1)
    else:
        results = _run_realtime(args, cells, scenarios, limits, out)
    wall = time.monotonic() - started
    summary = report.build_summary(results, axes, wall_s=wall, rate_hz=rate_from_args(args),
                                   follower_device=args.follower_device, limits=limits, out=out)
    summary["mode"] = "lockstep" if args.lockstep else "realtime"
    summary["shaft_play"] = shaft_play
    summary["control"] = args.control
    if comparison is not None:
        summary["closed_loop"] = comparison
    figures = report.write_all(out, results, axes, summary, plots=not args.no_plots)
    summary["figures"] = figures
    if args.json:
        print(json.dumps(summary, default=_json_default))
    else:
        report.print_summary(summary)
    return 0


def _check_flags(args: argparse.Namespace) -> dict[str, float]:
    """Validate the flags before anything starts; returns the shaft play (mm, deg)."""
    session_from_args(args)
    rate_from_args(args)
    profile_from_args(args)
    if parse_duration(args.watchdog, "--watchdog") <= 0:
        raise UserError("--watchdog: must be > 0")
    if args.jobs is not None:
        if not args.lockstep:
            raise UserError("--jobs: only with --lockstep (the real-time mode runs one scenario at a time)")
        if args.jobs < 1:
            raise UserError(f"--jobs: must be >= 1, got {args.jobs}")
    play_t, play_r = shaft_play(args)
    return {"translation_mm": play_t, "rotation_deg": play_r}


def _shaft_play_argv(args: argparse.Namespace) -> list[str]:
    play_t, play_r = shaft_play(args)
    return ["--shaft-play-t", f"{play_t:g}", "--shaft-play-r", f"{play_r:g}"]


def _cell_name(cell: dict[str, str]) -> str:
    return "_".join(f"{key}-{value}".replace("%", "pct") for key, value in cell.items())


def _run_realtime(args: argparse.Namespace, cells: list[dict[str, str]], scenarios, limits, out: Path,
                  control: str = "open", runs: str = "runs") -> list[dict]:
    """Every cell's scenarios one after the other over the two site processes (:func:`run_scenario`),
    their files under ``out/runs``."""
    planned = [ScenarioMotion(s, limits).duration_s + SITE_START_S for s in scenarios] * len(cells)
    results = []
    with stderr_progress() as progress:
        task = progress.add_task("paths", total=sum(planned))
        done = 0.0
        k = 0
        for cell in cells:
            cargs = cell_args(args, cell)
            cell_results = {}
            for scenario in scenarios:
                label = f"{scenario.name}" + (f" [{', '.join(f'{a}={b}' for a, b in cell.items())}]" if cell else "")
                progress.update(task, description=label)
                run_dir = out / runs / (f"{_cell_name(cell)}/{scenario.name}" if cell else scenario.name)
                base = done
                data = run_scenario(cargs, scenario, run_dir, limits,
                                    on_progress=lambda e, b=base: progress.update(task, completed=b + e),
                                    control=control)
                done += planned[k]
                k += 1
                progress.update(task, completed=done)
                cell_results[scenario.name] = analyze_run(data)
            results.append({"cell": cell, "impairment": profile_from_args(cargs).to_dict(), "scenarios": cell_results})
    return results


def lockstep_jobs(args: argparse.Namespace, cells: list[dict[str, str]], scenarios, limits,
                  shaft_play: dict[str, float]) -> list[LockstepJob]:
    """The :class:`~telecath.experiments.paths_lockstep.LockstepJob` of every (cell, scenario), cells slowest."""
    from telecath.experiments.paths_lockstep import LockstepJob  # it imports this module

    rate = rate_from_args(args)
    watchdog = parse_duration(args.watchdog, "--watchdog")
    return [LockstepJob(scenario, limits, profile_from_args(cell_args(args, cell)), args.seed, rate, watchdog,
                        args.follower_device, shaft_play["translation_mm"], shaft_play["rotation_deg"])
            for cell in cells for scenario in scenarios]


def _run_closed_loop(args, cells, scenarios, limits, shaft_play, out: Path):
    """``--control closed``: every (cell, scenario) open and closed loop at the comparison's speed; the
    closed-loop results (the report's) and the comparison (``closed_loop.md``, overlaid figures)."""
    from dataclasses import replace

    from telecath.experiments.closed_loop import ClosedLoopSettings, tracker_config, write_comparison

    settings = ClosedLoopSettings(tracker=tracker_config(args.tracker_rate, args.tracker_latency / 1e3,
                                                         args.tracker_noise, args.tracker_dropout, args.seed))
    paced = [replace(s, speed_fraction=settings.speed_fraction) for s in scenarios]
    if not args.lockstep:  # the two site processes, open then closed (runs/open, runs/closed)
        open_results = _run_realtime(args, cells, paced, limits, out, "open", "runs/open")
        closed_results = _run_realtime(args, cells, paced, limits, out, "closed", "runs/closed")
        comparison = write_comparison(out, open_results, closed_results, settings, plots=not args.no_plots)
        return closed_results, {"rows": comparison["rows"], "figures": comparison["figures"]}
    base = lockstep_jobs(args, cells, paced, limits, shaft_play)
    jobs = [replace(j, control=c, closed_loop=settings) for c in ("open", "closed") for j in base]
    both = _run_lockstep(jobs, cells * 2, paced, args.jobs or os.cpu_count() or 1)
    open_results, closed_results = both[:len(cells)], both[len(cells):]
    comparison = write_comparison(out, open_results, closed_results, settings, plots=not args.no_plots)
    return closed_results, {"rows": comparison["rows"], "figures": comparison["figures"]}


def _run_lockstep(jobs: list[LockstepJob], cells: list[dict[str, str]], scenarios, workers: int) -> list[dict]:
    """Every job in lockstep over ``workers`` processes, the progress in simulated seconds."""
    from telecath.experiments.paths_lockstep import run_jobs  # it imports this module

    durations = [job.duration_s for job in jobs]
    done = [0.0] * len(jobs)
    with stderr_progress() as progress:
        processes = min(workers, len(jobs))
        task = progress.add_task(f"paths (lockstep, {processes} process{'es' if processes > 1 else ''})",
                                 total=sum(durations))

        def advance(index: int, t: float) -> None:
            done[index] = t
            progress.update(task, completed=sum(done))

        analysed = run_jobs(jobs, workers, advance)
        progress.update(task, completed=sum(durations))
    n = len(scenarios)
    return [{"cell": cell, "impairment": jobs[k * n].profile.to_dict(),
             "scenarios": {s.name: analysed[k * n + j] for j, s in enumerate(scenarios)}}
            for k, cell in enumerate(cells)]


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON serializable: {type(value).__name__}")


__all__ = ["add_arguments", "run", "parse_sweep", "sweep_cells", "analyze_run", "run_scenario", "ideal_positions",
           "check_start", "lockstep_jobs"]
