#!/usr/bin/env python3
"""Loop-period jitter of both sites per loop-timing toggle set, idle and under a CPU burner
(issue 13, item 7). Not a test: it measures.

Each run starts the two real site processes (``telecath follower`` listening on a free loopback
port, ``telecath master --duration D`` connected to it; the same supervisor as ``telecath demo``)
with one toggle set's flags on both, and reads the loop summary (period jitter p50/p99/max,
overruns) each site writes at the end. The toggle sets run consecutively on the same machine in
one invocation, first with the machine as it is ("idle"), then again while two ``while True``
burner processes (started and killed here, and ending by themselves after the block in any case)
keep both cores of a 2-core box busy. ``--rounds N`` (default 2) repeats the whole sequence (the table then
shows the median p50/p99 and the worst max over the rounds).

Toggle sets (``--sets``, comma-separated, in this order by default):

    off           --no-gc-freeze --spin-us 0            (the loop before issue 13)
    gc            --gc-freeze    --spin-us 0
    spin          --no-gc-freeze --spin-us S
    gc+spin       --gc-freeze    --spin-us S            (the sites' default)
    gc+spin+cpu   ... --cpu 0 (master) / --cpu 1 (follower)   (needs >= 2 CPUs)
    gc+spin+rt    ... --rt-priority P                   (skipped where SCHED_FIFO is not permitted)
    gc+spin+rtio  ... --rt-priority P --rt-io-priority P-10   (the other threads SCHED_FIFO too)
    all           gc+spin+cpu+rtio

Any other combination of gc, spin, spinN (N µs), cpu, rt, rtio joined by ``+`` may be named.

Prints a table, then as the LAST stdout line one JSON object. Progress goes to stderr.

    python benchmarks/loop_jitter.py                       # 8 sets x idle/burner x 2 rounds, 3.5 s each: ~3 min
    python benchmarks/loop_jitter.py --duration 3 --sets off,gc+spin --loads idle   # quick look
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from telecath.core.errors import UserError  # noqa: E402
from telecath.experiments.supervisor import SitePair  # noqa: E402
from transport.ports import free_tcp_port  # noqa: E402

SETS = ("off", "gc", "spin", "gc+spin", "gc+spin+cpu", "gc+spin+rt", "gc+spin+rtio", "all")
LOADS = ("idle", "burner")
BURNERS = 2
# a `while True` loop that also ends by itself after BOUND_S (should this script be killed)
BURNER_CODE = """
import sys, time
end = time.monotonic() + float(sys.argv[1])
n = 0
while True:
    n += 1
    if n % 100000 == 0 and time.monotonic() > end:
        break
"""


def set_flags(name: str, spin_us: float, rt_priority: int) -> tuple[list[str], list[str], list[str]]:
    """(both, master-only, follower-only) flags of a toggle set: ``off``, ``all`` or toggles joined by
    ``+`` out of gc, spin (``--spin-us``) or spinN (N µs), cpu, rt, rtio (rt and the other threads)."""
    parts = {"gc", "spin", "cpu", "rt", "rtio"} if name == "all" else set(name.split("+")) - {"off"}
    spin = None
    for part in sorted(parts):
        if part == "spin":
            spin = spin_us
        elif part.startswith("spin") and part[4:].isdigit():
            spin = float(part[4:])
        elif part not in ("gc", "cpu", "rt", "rtio"):
            raise SystemExit(f"--sets: unknown toggle {part!r} in {name!r} (gc, spin, spinN, cpu, rt, rtio; off, all)")
    both = ["--gc-freeze" if "gc" in parts else "--no-gc-freeze", "--spin-us", f"{spin:g}" if spin else "0"]
    if "rt" in parts or "rtio" in parts:
        both += ["--rt-priority", str(rt_priority)]
    if "rtio" in parts:
        both += ["--rt-io-priority", str(max(1, rt_priority - 10))]
    master, follower = [], []
    if "cpu" in parts:
        master, follower = ["--cpu", "0"], ["--cpu", "1"]
    return both, master, follower


def cpu_pressure() -> tuple[float, int] | None:
    """(now, µs during which some runnable task waited for a CPU) from /proc/pressure/cpu (Linux PSI;
    None without it). Unlike /proc/stat's tick-sampled times it is exact, so a 1 kHz loop does not alias."""
    try:
        some = Path("/proc/pressure/cpu").read_text().splitlines()[0]
        total = int(some.rsplit("total=", 1)[1])
    except (OSError, ValueError, IndexError):
        return None
    return time.monotonic(), total


def wait_percent(before, after) -> float | None:
    """The share (%) of the interval in which some task on this machine was runnable but got no CPU."""
    if before is None or after is None or after[0] <= before[0]:
        return None
    return round((after[1] - before[1]) / 1e6 / (after[0] - before[0]) * 100.0, 1)


def run_set(name: str, duration: float, spin_us: float, rt_priority: int) -> dict:
    both, m_flags, f_flags = set_flags(name, spin_us, rt_priority)
    log_dir = Path(tempfile.mkdtemp(prefix="telecath-loopjitter-"))
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    shared = ["--session", f"lj{os.getpid()}", "--headless", *both]
    try:
        with SitePair(log_dir, shared, endpoint) as sites:
            sites.start_follower("--summary", str(log_dir / "follower.json"), *f_flags)
            before = cpu_pressure()
            sites.start_master("--duration", f"{duration:g}", "--summary", str(log_dir / "master.json"), *m_flags)
            sites.wait_master(duration, f"loop_jitter {name}")
            after = cpu_pressure()
    except UserError as exc:
        return {"skipped": str(exc)}
    out = {"cpu_wait_percent": wait_percent(before, after)}
    for site in ("master", "follower"):
        loop = json.loads((log_dir / f"{site}.json").read_text())["loop"]
        out[site] = {k: loop[k] for k in ("period_jitter_p50_us", "period_jitter_p99_us", "period_jitter_max_us",
                                          "overruns", "ticks", "loop_hz")}
    return out


GC_PROBE = """
import gc, json, time
import zenoh
import follower_site.site
from follower_site import catheter_sim, mechanism_device
from telecath.cli import build_parser, haptic_setup
# the follower's modules, its simulated mechanism and its catheter model, built as `telecath follower` does
args = build_parser("follower").parse_args(["follower"])
limits = mechanism_device.follower_limits(args)
device = mechanism_device.device_from_args(args, limits, haptic_setup.follower_device(args, limits))
catheter = catheter_sim.from_args(args)
out = {}
for name in ("full_ms", "full_again_ms"):
    t = time.perf_counter(); gc.collect(); out[name] = round((time.perf_counter() - t) * 1e3, 3)
gc.freeze()
t = time.perf_counter(); gc.collect(); out["full_after_freeze_ms"] = round((time.perf_counter() - t) * 1e3, 3)
out["tracked_objects_frozen"] = gc.get_freeze_count()
print(json.dumps(out))
"""


def gc_cost() -> dict | None:
    """What one full collection costs in a process with the follower site's modules loaded, and after
    gc.freeze(): the stall an automatic generation-2 collection puts into a tick without --gc-freeze
    (it runs rarely: the loops allocate few objects that live on, so a few-second run shows none)."""
    try:
        done = subprocess.run([sys.executable, "-c", GC_PROBE], capture_output=True, text=True, timeout=60,
                              cwd=REPO, check=True)
        return json.loads(done.stdout.strip().splitlines()[-1])
    except (subprocess.SubprocessError, ValueError, IndexError):
        return None


def start_burners(bound_s: float) -> list[subprocess.Popen]:
    return [subprocess.Popen([sys.executable, "-c", BURNER_CODE, f"{bound_s:g}"]) for _ in range(BURNERS)]


def stop_burners(procs: list[subprocess.Popen]) -> None:
    for proc in procs:
        if proc.poll() is None:
            proc.kill()
    for proc in procs:
        proc.wait()


def aggregate(runs: list[dict]) -> dict | None:
    """Median p50/p99, worst max, total overruns over the rounds of one (load, set, site)."""
    if not runs:
        return None
    return {
        "p50_us": statistics.median(r["period_jitter_p50_us"] for r in runs),
        "p99_us": statistics.median(r["period_jitter_p99_us"] for r in runs),
        "max_us": max(r["period_jitter_max_us"] for r in runs),
        "overruns": sum(r["overruns"] for r in runs),
        "rounds": len(runs),
    }


def median_wait(runs: list[dict]) -> float | None:
    values = [r["cpu_wait_percent"] for r in runs if r.get("cpu_wait_percent") is not None]
    return statistics.median(values) if values else None


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=3.5, help="master --duration per run, s (default 3.5)")
    parser.add_argument("--rounds", type=int, default=2, help="repeat the whole sequence (default 2)")
    parser.add_argument("--sets", default=",".join(SETS), help=f"toggle sets, comma-separated (default {','.join(SETS)})")
    parser.add_argument("--loads", default=",".join(LOADS), help="idle,burner (default both)")
    parser.add_argument("--spin-us", type=float, default=50.0, help="--spin-us of the sets with spin (default 50)")
    parser.add_argument("--rt-priority", type=int, default=40, help="--rt-priority of the sets with rt (default 40)")
    args = parser.parse_args()
    sets = [s for s in args.sets.split(",") if s]
    loads = [x for x in args.loads.split(",") if x]
    for s in sets:
        set_flags(s, args.spin_us, args.rt_priority)
    if any(x not in LOADS for x in loads):
        raise SystemExit(f"--loads: expected idle and/or burner, got {args.loads!r}")
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    if cpus < 2:
        sets = [s for s in sets if "cpu" not in s and s != "all"]
        print("one CPU: the --cpu sets are left out", file=sys.stderr)

    machine = {"cpus": cpus, "platform": platform.platform(), "python": platform.python_version(),
               "loadavg_at_start": [round(v, 2) for v in os.getloadavg()]}
    results: dict[str, dict[str, dict[str, list[dict]]]] = {
        load: {s: {"master": [], "follower": [], "machine": []} for s in sets} for load in loads}
    skipped: dict[str, str] = {}
    started = time.monotonic()
    for k in range(args.rounds):
        for load in loads:
            # generous bound: each run is the master's duration plus both sites' start-up and stop
            burners = start_burners(len(sets) * (args.duration + 20)) if load == "burner" else []
            try:
                # rotated each round: no set always runs first after a burner starts or a block ends
                for s in sets[k % len(sets):] + sets[:k % len(sets)]:
                    print(f"round {k + 1}/{args.rounds} {load:6} {s:12} ...", file=sys.stderr, flush=True)
                    got = run_set(s, args.duration, args.spin_us, args.rt_priority)
                    if "skipped" in got:
                        skipped[s] = got["skipped"]
                        print(f"   skipped: {got['skipped']}", file=sys.stderr)
                        continue
                    for site in ("master", "follower"):
                        results[load][s][site].append(got[site])
                    results[load][s]["machine"].append({"cpu_wait_percent": got["cpu_wait_percent"]})
            finally:
                stop_burners(burners)
    elapsed = time.monotonic() - started
    gc_full = gc_cost()

    table = {load: {s: {**{site: aggregate(results[load][s][site]) for site in ("master", "follower")},
                        "cpu_wait_percent": median_wait(results[load][s]["machine"])}
                    for s in sets} for load in loads}
    print(f"loop period jitter at 1 kHz, {cpus} CPUs, {args.duration:g} s master runs, {args.rounds} round(s), "
          f"spin {args.spin_us:g} µs, rt priority {args.rt_priority}; load average at start "
          f"{machine['loadavg_at_start']}")
    header = f"{'load':7} {'toggles':14} | {'master p50':>10} {'p99':>6} {'max':>8} {'ovr':>4} | " \
             f"{'follower p50':>12} {'p99':>6} {'max':>8} {'ovr':>4} | {'wait%':>5}"
    print(header)
    print("-" * len(header))
    for load in loads:
        for s in sets:
            m, f = table[load][s]["master"], table[load][s]["follower"]
            if m is None or f is None:
                print(f"{load:7} {s:14} | skipped: {skipped.get(s, 'no result')}")
                continue
            print(f"{load:7} {s:14} | {m['p50_us']:10.1f} {m['p99_us']:6.1f} {m['max_us']:8.1f} {m['overruns']:4d} | "
                  f"{f['p50_us']:12.1f} {f['p99_us']:6.1f} {f['max_us']:8.1f} {f['overruns']:4d} | "
                  f"{_fmt(table[load][s]['cpu_wait_percent']):>5}")
    print(f"(µs; p50/p99 are 5 µs histogram bin edges, medians over rounds; max: the worst; 'ovr': overruns, "
          f"summed; wait%: share of the master's run in which some task on the machine waited for a CPU (PSI), median; took {elapsed:.0f} s)")
    if gc_full is not None:
        print(f"gc: one full collection with the follower's modules loaded {gc_full['full_ms']:.1f} ms "
              f"(again {gc_full['full_again_ms']:.1f} ms), after gc.freeze() {gc_full['full_after_freeze_ms']:.3f} ms")
    print(json.dumps({"machine": machine, "gc_full_collection": gc_full, "duration_s": args.duration, "spin_us": args.spin_us,
                      "rt_priority": args.rt_priority, "table": table, "runs": results, "skipped": skipped,
                      "elapsed_s": round(elapsed, 1)}))
    return 0


def _fmt(value: float | None) -> str:
    return "-" if value is None else f"{value:.0f}"


if __name__ == "__main__":
    sys.exit(main())
