"""``telecath experiment <name>``: haptic experiments with both sites as two processes over Zenoh.

``contact``: the simulated operator (an impedance hand on the simulated master) moves the
catheter in free space, stops, then pushes it into a tissue wall at the follower and
holds. Both sites record a per-tick trace; this process merges them (one machine, one
monotonic clock) and prints the metrics, the verdict as the last JSON line with ``--json``.

Sub-experiments live in :data:`EXPERIMENTS` (name -> (add_arguments, run, help)).
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
from pathlib import Path

import msgspec
import numpy as np
from rich.console import Console
from rich.table import Table

from sim.operator import ContactScript
from sim.tissue import parse_wall_position, parse_wall_stiffness
from telecath.core.coupling import COUPLING_KINDS
from telecath.core.errors import UserError
from telecath.core.status import FollowerSummary, load_summary
from telecath.core.units import parse_duration
from telecath.experiments.supervisor import SitePair
from transport.flags import (
    add_impairment_arguments,
    add_rate_argument,
    add_session_argument,
    impairment_argv,
    profile_from_args,
    rate_from_args,
    session_from_args,
    stderr_progress,
)
from transport.ports import free_tcp_port

# The verdict (docs/coupling.md): while the hand holds still, the follower's oscillation in
# the late window must either be small (below STABLE_AMPLITUDE_MM RMS, i.e. 0.1 N RMS at
# 1000 N/m) or smaller than in the early window (oscillation_growth <= STABLE_GROWTH).
# Otherwise (a large oscillation that did not decay) the contact is unstable.
STABLE_AMPLITUDE_MM = 0.1
STABLE_GROWTH = 1.0
WINDOW_S = 2.0  # late window: the last WINDOW_S of the run
EARLY_WINDOW_S = 1.0  # early window: the first EARLY_WINDOW_S after the tip reaches the wall
FREE_SPACE_WINDOW_S = 0.3
WALL_OF_DEVICE = {"lag": "tissue", "mechanism": "vessel"}  # the wall each follower device is modelled against


def wall_from_args(args: argparse.Namespace) -> str:
    """``--wall`` (default: the ``--follower-device``'s); UserError for a wall that device cannot meet."""
    wall = args.wall or WALL_OF_DEVICE[args.follower_device]
    if wall != WALL_OF_DEVICE[args.follower_device]:
        need = next(d for d, w in WALL_OF_DEVICE.items() if w == wall)
        raise UserError(f"--wall {wall}: needs --follower-device {need}, got {args.follower_device} (tissue: a "
                        "joint-space wall on the lag follower; vessel: the catheter in the mechanism)")
    return wall


# ----------------------------------------------------------------------------- contact
def add_contact_arguments(parser: argparse.ArgumentParser) -> None:
    add_session_argument(parser, default="experiment")
    parser.add_argument("--coupling", choices=COUPLING_KINDS, default="tdpa", help="bilateral coupling (default tdpa)")
    parser.add_argument("--follower-device", choices=tuple(WALL_OF_DEVICE), default="lag",
                        help="lag: the first-order lag follower against a joint-space tissue wall; mechanism: the "
                             "handler + feeder whose live catheter meets the vessel, the force from its load cell "
                             "(default lag)")
    parser.add_argument("--wall", choices=tuple(WALL_OF_DEVICE.values()),
                        help="tissue (with --follower-device lag) or vessel (with --follower-device mechanism) "
                             "(default: the device's)")
    parser.add_argument("--rod", choices=("live", "off"), default="live",
                        help="--wall vessel: live (the rod model: a worker process beside the follower's loop, or "
                             "stepped on the simulated clock with --lockstep) or off (the tip map only) (default live)")
    parser.add_argument("--wall-stiffness", default="1000", metavar="N/M", help="wall stiffness, 100 to 2000 N/m "
                        "(default 1000)")
    parser.add_argument("--wall-position", default="10", metavar="MM",
                        help="the wall's distance from the follower's start position (default 10 mm)")
    parser.add_argument("--duration", default="12", metavar="SECONDS",
                        help="how long the master runs (default 12 s; at least 9 s: the script pushes at 4.5 to 6 s)")
    parser.add_argument("--json", action="store_true", help="print the result as one JSON object, the last stdout line")
    parser.add_argument("--keep-logs", metavar="DIR", help="keep the sites' logs, summaries and traces in DIR")
    parser.add_argument("--watchdog", default="100ms", metavar="DURATION", help="follower watchdog (default 100ms)")
    parser.add_argument("--max-age", metavar="DURATION",
                        help="follower: drop commands older than this relative to the freshest (default: the "
                             "watchdog plus 6 x the largest --jitter, so jitter alone drops nothing)")
    parser.add_argument("--lockstep", action="store_true",
                        help="run both sites' shipped cores in this process on one simulated clock "
                             "(telecath.experiments.lockstep): deterministic, a few seconds; no Zenoh, no OS scheduling")
    add_rate_argument(parser)
    add_impairment_arguments(parser)


def run_contact(args: argparse.Namespace, site_loop_argv: dict[str, list[str]] | None = None) -> int:
    """The experiment; ``site_loop_argv``: per site (``master``, ``follower``) the loop-timing flags its
    process gets (none by default; not used with ``--lockstep``)."""
    session = session_from_args(args)
    rate = rate_from_args(args)
    profile = profile_from_args(args)
    wall_kind = wall_from_args(args)
    if args.rod != "live" and wall_kind != "vessel":
        raise UserError(f"--rod {args.rod}: the rod model runs with --wall vessel only")
    rod_argv = ["--rod", "process" if args.rod == "live" else "off"] if wall_kind == "vessel" else []
    stiffness = parse_wall_stiffness(args.wall_stiffness)
    wall = parse_wall_position(args.wall_position, "--wall-position")
    duration = parse_duration(args.duration, "--duration")
    if duration < 9.0:
        raise UserError(f"--duration: at least 9 s (the operator pushes at 4.5 to 6 s, then holds), got {duration:g}")
    watchdog = parse_duration(args.watchdog, "--watchdog")
    if watchdog <= 0:
        raise UserError("--watchdog: must be > 0")
    jitter = max(spec.jitter_s for spec in profile.default.values())
    max_age = parse_duration(args.max_age, "--max-age") if args.max_age else watchdog + 6.0 * jitter
    loop_argv = site_loop_argv or {"master": [], "follower": []}
    if args.lockstep:
        return _run_contact_lockstep(args, rate, profile, stiffness, wall, duration)
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    log_dir = Path(args.keep_logs) if args.keep_logs else Path(tempfile.mkdtemp(prefix="telecath-contact-"))
    log_dir.mkdir(parents=True, exist_ok=True)
    shared = ["--session", session, "--rate", str(rate), "--coupling", args.coupling, *impairment_argv(args)]
    with SitePair(log_dir, shared, endpoint) as sites:
        sites.start_follower("--follower-device", args.follower_device, "--wall", wall_kind,
                             *rod_argv, "--wall-stiffness", repr(stiffness), "--wall-position", repr(wall),
                             "--watchdog", f"{watchdog * 1e3:g}ms", "--max-age", f"{max_age * 1e3:g}ms",
                             "--trace", str(log_dir / "follower.npz"), "--summary", str(log_dir / "follower.json"),
                             *loop_argv["follower"])
        sites.start_master(*loop_argv["master"], "--duration", str(duration), "--hand", "contact", "--contact-at", repr(wall),
                           "--coupling-tuning", args.follower_device,
                           "--trace", str(log_dir / "master.npz"), "--summary", str(log_dir / "master.json"))
        with stderr_progress() as progress:
            task = progress.add_task(f"contact, {args.coupling}", total=duration)
            sites.wait_master(duration, "contact", lambda elapsed: progress.update(task, completed=elapsed))
            progress.update(task, completed=duration)
        loop_tuning = {name: (child.ready_event() or {}).get("loop")
                       for name, child in (("master", sites.master), ("follower", sites.follower))}
    delay = {d: profile.default[d].delay_s for d in ("master_to_follower", "follower_to_master")}
    result = analyze_contact(log_dir, wall_mm=wall, delay_m2f_s=delay["master_to_follower"])
    result["mode"] = "processes"
    result["loop_tuning"] = loop_tuning  # as each site reported it when ready
    follower_summary = load_summary(log_dir / "follower.json", FollowerSummary)
    if follower_summary is None:
        raise UserError(f"follower site left no readable summary in {log_dir}")
    # HOLDs while the master ran (its exit at the end shows up as a final "master_gone")
    result["follower_holds"] = sum(1 for e in follower_summary.hold_events if e.reason != "master_gone")
    result["dropped"] = follower_summary.dropped
    # the tip model: with the vessel, whether the live rod kept up (source, fallbacks) and the wall's force on it
    result["tip"] = msgspec.to_builtins(follower_summary.tip) if follower_summary.tip is not None else None
    return _report_contact(args, result, stiffness, wall, duration, rate, profile, str(log_dir))


def _run_contact_lockstep(args: argparse.Namespace, rate: float, profile, stiffness: float, wall: float,
                          duration: float) -> int:
    """``--lockstep``: the same script and metrics from :func:`telecath.experiments.lockstep.simulate_contact`."""
    # start-up: the lockstep simulator (both site cores) loads only for --lockstep
    from telecath.experiments.lockstep import ContactRun, simulate_contact

    run = ContactRun(coupling=args.coupling, m2f=profile.spec_for("master_to_follower", "command"),
                     f2m=profile.spec_for("follower_to_master", "feedback"), seed=args.seed, wall_mm=wall,
                     wall_stiffness=stiffness, duration_s=duration, rate_hz=rate,
                     follower_device=args.follower_device, wall=wall_from_args(args),
                     rod="inline" if args.rod == "live" else "off")
    master, follower = simulate_contact(run)
    try:
        result = analyze_traces(master, follower, wall_mm=wall, delay_m2f_s=run.m2f.delay_s)
    except ValueError as exc:
        raise UserError(f"lockstep run: {exc}") from None
    if args.keep_logs:
        out = Path(args.keep_logs)
        out.mkdir(parents=True, exist_ok=True)
        np.savez(out / "master.npz", **master)
        np.savez(out / "follower.npz", **follower)
    result["mode"] = "lockstep"
    return _report_contact(args, result, stiffness, wall, duration, rate, profile, args.keep_logs)


def _report_contact(args: argparse.Namespace, result: dict, stiffness: float, wall: float, duration: float,
                    rate: float, profile, logs: str | None) -> int:
    """Add the run's settings to ``result`` and print it (a JSON line with ``--json``, else a table)."""
    result.update({"experiment": "contact", "coupling": args.coupling, "follower_device": args.follower_device,
                   "wall": wall_from_args(args), "rod": args.rod, "wall_stiffness_n_per_m": stiffness,
                   "wall_position_mm": wall, "duration_s": duration, "rate_hz": rate,
                   "impairment": profile.to_dict(), "logs": logs})
    if args.json:
        print(json.dumps(result))
    else:
        _print_contact(result)
    return 0


def _detrended_rms(t, x) -> float | None:
    """RMS of x after removing its best quadratic in t (the slow motion), or None if too short."""
    if len(t) < 10:
        return None
    tt = t - t.mean()
    coeffs = np.polyfit(tt, x, 2)
    return float(np.sqrt(np.mean((x - np.polyval(coeffs, tt)) ** 2)))


def analyze_contact(log_dir: Path, wall_mm: float, delay_m2f_s: float) -> dict:
    """The contact experiment's metrics from the two sites' traces (see docs/coupling.md)."""
    try:
        m = dict(np.load(log_dir / "master.npz"))
        f = dict(np.load(log_dir / "follower.npz"))
    except (FileNotFoundError, ValueError) as exc:
        raise UserError(f"a site wrote no trace ({exc}); see the logs in {log_dir}") from None
    try:
        return analyze_traces(m, f, wall_mm, delay_m2f_s)
    except ValueError as exc:
        raise UserError(f"{exc}; see the logs in {log_dir}") from None


def analyze_traces(m: dict, f: dict, wall_mm: float, delay_m2f_s: float) -> dict:
    """The metrics from a master and a follower trace (dicts of arrays, one clock; see
    ``MASTER_TRACE_FIELDS`` and ``follower_site.haptics.TRACE_FIELDS``). ValueError if unusable."""
    if len(m["t"]) < 100 or len(f["t"]) < 100:
        raise ValueError("traces too short")
    script = ContactScript(wall_mm=wall_mm)
    t0 = float(m["t"][0])
    ft = f["t"]
    engaged = f["engaged"] > 0.5
    if not engaged.any():
        raise ValueError("the follower never engaged")
    t_end = float(min(ft[-1], m["t"][-1] + delay_m2f_s))

    # Free-space stop: the follower's error at the end of the pause (the pause reached it after the delay).
    a = t0 + script.t_approach + delay_m2f_s
    sel = (ft >= a - FREE_SPACE_WINDOW_S) & (ft < a) & engaged
    err = f["x_ref_T"] - f["x_meas_T"]
    free_err = float(np.mean(np.abs(err[sel]))) if sel.any() else None

    inside = f["x_meas_T"] > wall_mm
    t_contact = float(ft[np.argmax(inside)]) if inside.any() else None
    force = f["force_T"]
    hold = (ft >= t0 + script.t_hold + delay_m2f_s) & (ft <= t_end)
    growth = early_amp = late_amp = None
    if t_contact is not None:
        e = (ft >= t_contact) & (ft < t_contact + EARLY_WINDOW_S)
        late = (ft >= t_end - WINDOW_S) & (ft <= t_end)
        early_amp = _detrended_rms(ft[e], f["x_meas_T"][e])
        late_amp = _detrended_rms(ft[late], f["x_meas_T"][late])
        if early_amp is not None and late_amp is not None:
            growth = late_amp / max(early_amp, 1e-6)
    stable = late_amp is not None and (late_amp < STABLE_AMPLITUDE_MM
                                       or (growth is not None and growth <= STABLE_GROWTH))

    # Force the operator feels vs. the wall force, late in the hold (both average over the same span).
    mt = m["t"]
    m_late = (mt >= t_end - WINDOW_S - delay_m2f_s) & (mt <= m["t"][-1])
    f_late = (ft >= t_end - WINDOW_S) & (ft <= t_end)
    felt = float(np.mean(m["render_T"][m_late])) if m_late.any() else None
    wall_force = float(np.mean(force[f_late])) if f_late.any() else None
    ratio = felt / wall_force if (felt is not None and wall_force and abs(wall_force) > 1e-3) else None

    # Ripple of the force on the handle late in the hold: RMS about its 50 ms running mean.
    ripple = None
    rendered = m["render_T"][m_late]
    n_avg = max(1, int(round(0.05 / max(float(np.median(np.diff(mt))), 1e-6))))
    if len(rendered) > 3 * n_avg:
        smooth = np.convolve(rendered, np.ones(n_avg) / n_avg, mode="valid")
        offset = (n_avg - 1) // 2
        ripple = float(np.sqrt(np.mean((rendered[offset:offset + len(smooth)] - smooth) ** 2)))

    def energy_min(trace, prefix):
        return float(min(trace[f"{prefix}_{d}"].min() for d in ("T", "R", "B")))

    def r(v, n=6):
        return None if v is None or not math.isfinite(v) else round(v, n)

    return {
        "verdict": "stable" if stable else "unstable",
        "energy_min_j": {"master": r(energy_min(m, "w_net"), 9), "follower": r(energy_min(f, "w_net"), 9)},
        "energy_min_split_j": {"master": r(energy_min(m, "w_split"), 9), "follower": r(energy_min(f, "w_split"), 9)},
        "force_peak_n": r(float(np.max(np.abs(force)))),
        "force_rms_n": r(float(np.sqrt(np.mean(force[hold] ** 2))) if hold.any() else None),
        "position_error_rms_mm": r(float(np.sqrt(np.mean(err[engaged] ** 2)))),
        "free_space_error_mm": r(free_err),
        "oscillation_growth": r(growth, 4),
        "oscillation_mm": {"early": r(early_amp), "late": r(late_amp)},
        "force_tracking_ratio": r(ratio, 4),
        "force_ripple_n": r(ripple),
        "felt_force_n": r(felt),
        "wall_force_n": r(wall_force),
        "contact_at_s": r(t_contact - t0 if t_contact is not None else None, 3),
    }


def _print_contact(result: dict) -> None:
    table = Table(title=f"telecath experiment contact — {result['coupling']}, {result['impairment']}")
    table.add_column("metric")
    table.add_column("value")
    for key in ("mode", "verdict", "energy_min_j", "force_peak_n", "force_rms_n", "position_error_rms_mm",
                "free_space_error_mm", "oscillation_growth", "oscillation_mm", "force_tracking_ratio",
                "force_ripple_n", "logs"):
        value = result.get(key)
        table.add_row(key, json.dumps(value) if isinstance(value, dict) else str(value))
    Console().print(table)


# ----------------------------------------------------------------------------- registry
