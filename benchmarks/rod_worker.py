#!/usr/bin/env python3
"""The live rod inside the running follower (issue 15, item 7): the rod worker's real-time factor and
both loops' period jitter p99 with the worker on and off, side by side in one run. Not a test: it measures.

Each run starts the two real site processes (the supervisor of ``telecath experiment contact``):
``telecath follower --follower-device mechanism --wall vessel --rod process|off`` and ``telecath
master --hand contact`` (the scripted hand pushes the catheter into the vessel's end wall at 4.5 to
6 s, then holds), coupling tdpa. During the run the follower's status is polled: the rod's
real-time factor (its simulated time over wall time since its first input, as the worker reports
it), which model gave the loads (rod or tip map), the fallbacks and the substeps; the worker
process's CPU share is read with psutil. At the end each site's loop summary gives its period
jitter (p50/p99/max, overruns). ``--rod process`` and ``--rod off`` alternate, the order rotated
each round, on the same machine in one invocation; the load average at start and end and the CPU
pressure (PSI: share of the run in which some task waited for a CPU) are printed with them.

The rod is also stepped alone in this process (free space, then the snap-through under wall
friction), with its default solver (multiple shooting) and with single shooting side by side, for
its real-time factor and step times without the sites (``--no-alone`` skips it, ``--alone-only``
runs only that, each solver twice, alternating).

Prints a table, then as the LAST stdout line one JSON object. Progress goes to stderr.

    python benchmarks/rod_worker.py                      # 2 rounds x (process, off), 12 s each: ~2 min
    python benchmarks/rod_worker.py --rounds 1 --duration 10 --rate 500
    python benchmarks/rod_worker.py --alone-only           # the rod alone, both solvers: ~20 s
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import psutil  # noqa: E402

from benchmarks.loop_jitter import cpu_pressure, wait_percent  # noqa: E402
from telecath.core.status import FollowerSummary, MasterSummary, load_summary  # noqa: E402
from telecath.experiments.supervisor import SitePair  # noqa: E402
from telecath.observe.observer import Observer  # noqa: E402
from transport.ports import free_tcp_port  # noqa: E402

MODES = ("process", "off")
WALL_MM = 10.0


def _worker_cpu(follower_pid: int) -> psutil.Process | None:
    """The follower's rod worker (a spawned child process), if it has one."""
    try:
        children = psutil.Process(follower_pid).children(recursive=True)
    except psutil.Error:
        return None
    workers = [c for c in children if "spawn_main" in " ".join(c.cmdline())]
    return workers[0] if workers else None


def run_once(mode: str, duration: float, rate: float, coupling: str) -> dict:
    log_dir = Path(tempfile.mkdtemp(prefix="telecath-rodbench-"))
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    session = f"rb{os.getpid()}"
    shared = ["--session", session, "--rate", f"{rate:g}", "--coupling", coupling, "--headless"]
    samples: list[dict] = []
    worker_cpu: list[float] = []
    # the follower loads the rod model and starts its worker before it is ready: slow on a busy box
    with SitePair(log_dir, shared, endpoint, ready_timeout_s=120.0) as sites:
        sites.start_follower("--follower-device", "mechanism", "--wall", "vessel", "--rod", mode,
                             "--wall-position", repr(WALL_MM), "--summary", str(log_dir / "follower.json"))
        before = cpu_pressure()
        sites.start_master("--duration", f"{duration:g}", "--hand", "contact", "--contact-at", repr(WALL_MM),
                           "--summary", str(log_dir / "master.json"))
        worker = _worker_cpu(sites.follower.proc.pid) if mode == "process" else None
        if worker is not None:
            worker.cpu_percent(None)
        observer = Observer(session, endpoint, query_timeout_s=1.0)
        try:
            start = time.monotonic()
            while time.monotonic() - start < duration and sites.master.proc.poll() is None:
                follower = observer.poll().get("follower")
                if follower is not None and follower.tip is not None:
                    t = follower.tip
                    samples.append({"t": round(time.monotonic() - start, 2), "source": t.source,
                                    "rod_realtime_factor": t.rod_realtime_factor, "fallbacks": t.fallbacks,
                                    "rod_weight": t.rod_weight, "substeps": t.rod_substeps,
                                    "failures": t.rod_failures, "wall_force_n": t.contact_force_n})
                if worker is not None:
                    try:
                        worker_cpu.append(worker.cpu_percent(None))
                    except psutil.Error:
                        worker = None
                observer.wait_next(0.5)
        finally:
            observer.close()
        sites.wait_master(duration, f"rod_worker {mode}")
        after = cpu_pressure()
    follower = load_summary(log_dir / "follower.json", FollowerSummary)
    master = load_summary(log_dir / "master.json", MasterSummary)
    catheter = follower.catheter or {}
    live = [s for s in samples if s["rod_realtime_factor"] is not None]
    ticks = (catheter.get("rod_ticks") or 0) + (catheter.get("fallback_ticks") or 0)
    return {
        "mode": mode,
        "loop_p99_us": {"master": master.loop.period_jitter_p99_us, "follower": follower.loop.period_jitter_p99_us},
        "loop_p50_us": {"master": master.loop.period_jitter_p50_us, "follower": follower.loop.period_jitter_p50_us},
        "loop_max_us": {"master": master.loop.period_jitter_max_us, "follower": follower.loop.period_jitter_max_us},
        "overruns": {"master": master.loop.overruns, "follower": follower.loop.overruns},
        "rod_realtime_factor_end_of_push": live[-1]["rod_realtime_factor"] if live else None,
        "rod_realtime_factor_final": catheter.get("rod_realtime_factor"),
        "rod_steps": catheter.get("rod_steps"),
        "rod_share_of_ticks": round(catheter.get("rod_ticks", 0) / ticks, 3) if ticks else None,
        "fallbacks": catheter.get("fallbacks"),
        "substeps": catheter.get("rod_substeps"),
        "failures": catheter.get("rod_failures"),
        "contact_force_peak_n": catheter.get("contact_force_peak_n"),
        "worker_cpu_percent_median": statistics.median(worker_cpu[1:]) if len(worker_cpu) > 1 else None,
        "cpu_wait_percent": wait_percent(before, after),
        "follower_holds": follower.holds,
        "samples": samples,
    }


def alone(steps_free: int = 200, solver: str | None = None) -> dict:
    """The rod stepped alone in this process: free space (its cost without contact), then the
    snap-through under wall friction (80 steps at 20 mm/s into a wall at 0.3 mm; single shooting needs
    substeps there). ``solver``: the rod model's (None: its default, multiple shooting; "single")."""
    import numpy as np

    from follower_site.rod_worker import ROD_DT_S, SAMPLE_FIELDS, RodStepper
    from follower_site.vessel_device import vessel_environment

    def timed(stepper, inputs):
        out, times, forces = np.zeros(stepper.sample_size), [], []
        for args in inputs:
            t0 = time.perf_counter()
            stepper.step(out, *args)
            times.append(time.perf_counter() - t0)
            forces.append(float(out[SAMPLE_FIELDS.index("base_force_axial_n")]))
        return np.array(times) * 1e3, forces

    free_ms, _ = timed(RodStepper(vessel_environment(50.0, 1000.0).wall, solver=solver),
                       [(2.0 * np.sin(i * 0.02), 0.0, 20.0 * np.sin(i * 0.01), 0.0) for i in range(steps_free)])
    snap = RodStepper(vessel_environment(0.3, 1000.0, friction=0.1).wall, solver=solver)
    pushes = [min(5.3, 0.1 * (i + 1)) for i in range(80)]
    snap_ms, forces = timed(snap, [(T, 0.0, 0.0, 20.0 if T < 5.3 else 0.0) for T in pushes])
    step_ms = ROD_DT_S * 1e3
    return {"solver": snap.model.solver,
            "free_realtime_factor": round(step_ms * free_ms.size / free_ms.sum(), 3),
            "free_step_ms": round(float(np.mean(free_ms)), 2), "free_step_ms_median": round(float(np.median(free_ms)), 2),
            "free_step_ms_p99": round(float(np.percentile(free_ms, 99)), 2),
            "snap_realtime_factor": round(step_ms * snap_ms.size / snap_ms.sum(), 3),
            "snap_step_ms_median": round(float(np.median(snap_ms)), 2),
            "snap_step_ms_p99": round(float(np.percentile(snap_ms, 99)), 2), "snap_substeps": snap.substeps,
            "snap_failures": snap.failures, "snap_peak_force_n": round(min(forces), 3),
            "snap_final_force_n": round(forces[-1], 3)}


def print_alone(results: list[dict]) -> None:
    print("the rod alone in this process (200 free-space steps, then the 80-step snap-through; ms a 5 ms step):")
    header = (f"{'solver':8} | {'free RTF':>8} {'median':>6} {'p99':>6} | {'snap RTF':>8} {'median':>6} {'p99':>7} | "
              f"{'substeps':>8} {'failures':>8} | force stuck -> after")
    print(header)
    print("-" * len(header))
    for r in results:
        print(f"{r['solver']:8} | {r['free_realtime_factor']:8.2f} {r['free_step_ms_median']:6.2f} "
              f"{r['free_step_ms_p99']:6.2f} | {r['snap_realtime_factor']:8.2f} {r['snap_step_ms_median']:6.2f} "
              f"{r['snap_step_ms_p99']:7.2f} | {r['snap_substeps']:8} {r['snap_failures']:8} | "
              f"{r['snap_peak_force_n']:.2f} N -> {r['snap_final_force_n']:.2f} N")


def _median(runs: list[dict], key: str, site: str | None = None):
    values = [r[key][site] if site else r[key] for r in runs]
    values = [v for v in values if v is not None]
    return statistics.median(values) if values else None


def _f(value, digits: int = 2) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=12.0, help="master --duration per run, s (>= 9; default 12)")
    parser.add_argument("--rounds", type=int, default=2, help="repeat (process, off), order rotated (default 2)")
    parser.add_argument("--rate", type=float, default=1000.0, help="both loops' rate, Hz (default 1000)")
    parser.add_argument("--coupling", default="tdpa", help="direct, wave or tdpa (default tdpa)")
    parser.add_argument("--no-alone", action="store_true", help="skip the rod stepped alone")
    parser.add_argument("--alone-only", action="store_true",
                        help="only the rod stepped alone, with each solver (multiple shooting, single shooting) in turn")
    args = parser.parse_args()
    if args.alone_only:
        machine = {"cpus": os.cpu_count(), "loadavg_at_start": [round(v, 2) for v in os.getloadavg()]}
        results = [alone(solver=solver) for solver in ("multiple", "single", "multiple", "single")]
        machine["loadavg_at_end"] = [round(v, 2) for v in os.getloadavg()]
        print(f"{machine['cpus']} CPUs, load average at start {machine['loadavg_at_start']}, at end {machine['loadavg_at_end']}")
        print_alone(results)
        print(json.dumps({"machine": machine, "alone": results}))
        return 0
    if args.duration < 9:
        raise SystemExit("--duration: at least 9 s (the scripted hand pushes at 4.5 to 6 s)")
    machine = {"cpus": os.cpu_count(), "loadavg_at_start": [round(v, 2) for v in os.getloadavg()]}
    started = time.monotonic()
    runs: dict[str, list[dict]] = {m: [] for m in MODES}
    for k in range(args.rounds):
        for mode in MODES[k % 2:] + MODES[:k % 2]:
            print(f"round {k + 1}/{args.rounds} --rod {mode} ...", file=sys.stderr, flush=True)
            runs[mode].append(run_once(mode, args.duration, args.rate, args.coupling))
    solo = None if args.no_alone else [alone(solver=solver) for solver in ("multiple", "single")]
    machine["loadavg_at_end"] = [round(v, 2) for v in os.getloadavg()]
    elapsed = time.monotonic() - started

    print(f"live rod in the running follower: {args.rounds} round(s) x {args.duration:g} s, {args.rate:g} Hz, "
          f"{args.coupling}, mechanism in the vessel (wall {WALL_MM:g} mm, 1000 N/m); {machine['cpus']} CPUs, "
          f"load average at start {machine['loadavg_at_start']}, at end {machine['loadavg_at_end']}")
    header = f"{'--rod':8} | {'master p99':>10} {'follower p99':>12} {'f max':>8} {'ovr m/f':>9} | " \
             f"{'rod RTF':>7} {'rod share':>9} {'fallbacks':>9} {'substeps':>8} {'worker cpu%':>11} | {'wait%':>5}"
    print(header)
    print("-" * len(header))
    for mode in MODES:
        for r in runs[mode]:
            print(f"{mode:8} | {_f(r['loop_p99_us']['master'], 0):>10} {_f(r['loop_p99_us']['follower'], 0):>12} "
                  f"{_f(r['loop_max_us']['follower'], 0):>8} {r['overruns']['master']:>4}/{r['overruns']['follower']:<4} | "
                  f"{_f(r['rod_realtime_factor_end_of_push']):>7} {_f(r['rod_share_of_ticks']):>9} "
                  f"{r['fallbacks'] if r['fallbacks'] is not None else '-':>9} "
                  f"{r['substeps'] if r['substeps'] is not None else '-':>8} {_f(r['worker_cpu_percent_median'], 0):>11} | "
                  f"{_f(r['cpu_wait_percent'], 0):>5}")
    print("(µs; p99/max: loop period jitter from each site's summary; rod RTF: the worker's simulated over wall time "
          "at the last status poll of the run; rod share: ticks whose loads came from the rod; wait%: PSI)")
    medians = {mode: {"master_p99_us": _median(runs[mode], "loop_p99_us", "master"),
                      "follower_p99_us": _median(runs[mode], "loop_p99_us", "follower"),
                      "rod_realtime_factor": _median(runs[mode], "rod_realtime_factor_end_of_push")}
               for mode in MODES}
    print("medians: " + "; ".join(f"--rod {m}: master p99 {_f(v['master_p99_us'], 0)} µs, follower p99 "
                                  f"{_f(v['follower_p99_us'], 0)} µs, rod RTF {_f(v['rod_realtime_factor'])}"
                                  for m, v in medians.items()))
    if solo is not None:
        print_alone(solo)
    print(f"(took {elapsed:.0f} s)")
    print(json.dumps({"machine": machine, "args": vars(args), "medians": medians, "alone": solo, "runs": runs,
                      "elapsed_s": round(elapsed, 1)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
