"""Wall time of ``telecath experiment paths --lockstep``: one run in this process, then the full set.

One run: the circular path with one repeat (28 s simulated) through
:func:`telecath.experiments.paths_lockstep.run_lockstep`, wall and CPU seconds and the simulated
seconds per wall second. The full set: ``telecath experiment paths --lockstep`` (4 scenarios,
5 repeats each, 419 s simulated) as a user runs it, its wall and CPU seconds (all processes)
and per-run wall times. The load average is printed beside the numbers: the machine may be shared.

    python benchmarks/paths_lockstep.py [--jobs N] [--skip-full-set]

Numbers are in docs/experiments.md ("Lockstep mode").
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from sim.scenario import load_scenario  # noqa: E402
from telecath.experiments.paths import follower_speed_limits  # noqa: E402
from telecath.experiments.paths_lockstep import LockstepJob, run_lockstep  # noqa: E402
from transport.impairment import profile_from_flags  # noqa: E402


def _load() -> str:
    return " ".join(f"{v:.2f}" for v in os.getloadavg())


def _children_cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def one_run() -> None:
    """Circular, one repeat, in this process."""
    job = LockstepJob(load_scenario("circular").with_repeat(1), follower_speed_limits("mechanism"),
                      profile_from_flags(seed=1), seed=1, rate_hz=500.0, watchdog_s=0.25)
    wall, cpu = time.perf_counter(), time.process_time()
    run_lockstep(job)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    print(f"one run (circular, 1 repeat, {job.duration_s:.1f} s simulated): {wall:.2f} s wall, {cpu:.2f} s CPU, "
          f"{job.duration_s / wall:.1f}x real time (load {_load()})")


def full_set(jobs: int | None) -> None:
    """``telecath experiment paths --lockstep`` as a separate process."""
    with tempfile.TemporaryDirectory() as out:
        argv = [sys.executable, "-m", "telecath.cli", "experiment", "paths", "--lockstep", "--json", "--no-plots",
                "--out", out, *(["--jobs", str(jobs)] if jobs else [])]
        start, cpu = time.perf_counter(), _children_cpu()
        proc = subprocess.run(argv, capture_output=True, text=True, cwd=REPO)
        wall, cpu = time.perf_counter() - start, _children_cpu() - cpu
    if proc.returncode != 0:
        raise SystemExit(proc.stderr)
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    runs = ", ".join(f"{name} {r['wall_s']:.1f} s" for name, r in summary["runs"].items())
    print(f"full set (--jobs {jobs or os.cpu_count()}): {wall:.1f} s wall for the command "
          f"({summary['wall_s']:.1f} s inside it), {cpu:.1f} s CPU in all; per run: {runs} (load {_load()})")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--jobs", type=int, help="--jobs for the full set (default: the CPU count)")
    parser.add_argument("--skip-full-set", action="store_true", help="time one run only")
    args = parser.parse_args()
    one_run()
    if not args.skip_full_set:
        full_set(args.jobs)
    return 0


if __name__ == "__main__":
    sys.exit(main())
