"""Contact stability and transparency of each coupling across one-way delays, in lockstep.

Runs :func:`telecath.experiments.lockstep.simulate_contact` (deterministic, one process) for every
coupling x delay x seed, with 2 ms jitter standing in for OS scheduling, once on an idle
loop and once with loops that stall (``--stall-rate`` per tick, ``--stall-ticks`` long, both
sites independently: a busy machine). Prints one row per case: the verdict counts, the late
oscillation (mm RMS), the wall force late in the hold (N; the hand's spring asks for about 1.1 N
when the coupling is transparent), the force ratio (felt / wall) and the force ripple on the
handle (N RMS).

    python benchmarks/coupling_sweep.py [--couplings tdpa,wave] [--delays 0,10,25,50,100,500] [--seeds 3]

The 500 ms case adds 20 ms jitter and 20 % Gilbert-Elliott loss (bursts of 4), as in the
acceptance list. Numbers are in docs/coupling.md.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from telecath.experiments.contact import analyze_traces  # noqa: E402
from telecath.experiments.lockstep import ContactRun, simulate_contact  # noqa: E402
from transport.impairment import ImpairmentSpec  # noqa: E402


def spec_for(delay_ms: float) -> ImpairmentSpec:
    if delay_ms >= 500:
        return ImpairmentSpec(delay_s=delay_ms / 1e3, jitter_s=0.02, loss=0.2, burst=4)
    return ImpairmentSpec(delay_s=delay_ms / 1e3, jitter_s=0.002)


def span(values) -> str:
    values = [v for v in values if v is not None]
    if not values:
        return "-"
    lo, hi = min(values), max(values)
    return f"{lo:.3f}" if abs(hi - lo) < 5e-4 else f"{lo:.3f}-{hi:.3f}"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--couplings", default="tdpa,wave,direct")
    parser.add_argument("--delays", default="0,10,25,50,100,500", help="one-way delays, ms")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--stall-rate", type=float, default=0.003)
    parser.add_argument("--stall-ticks", type=int, default=5)
    args = parser.parse_args()
    couplings = args.couplings.split(",")
    delays = [float(d) for d in args.delays.split(",")]
    print(f"{'coupling':8s} {'delay':>6s} {'stalls':>6s} {'stable':>7s} {'late mm':>13s} {'wall N':>13s} "
          f"{'ratio':>13s} {'ripple N':>13s} {'E min J':>10s}")
    t0 = time.perf_counter()
    for coupling in couplings:
        for delay in delays:
            for stalls in (0.0, args.stall_rate):
                rows = []
                for seed in range(1, args.seeds + 1):
                    spec = spec_for(delay)
                    m, f = simulate_contact(ContactRun(coupling=coupling, m2f=spec, f2m=spec, seed=seed,
                                                       hiccup_prob=stalls, hiccup_ticks=args.stall_ticks))
                    rows.append(analyze_traces(m, f, wall_mm=10.0, delay_m2f_s=spec.delay_s))
                stable = sum(r["verdict"] == "stable" for r in rows)
                print(f"{coupling:8s} {delay:5.0f}ms {'yes' if stalls else 'no':>6s} {stable:>4d}/{len(rows):<2d} "
                      f"{span(r['oscillation_mm']['late'] for r in rows):>13s} "
                      f"{span(-r['wall_force_n'] for r in rows if r['wall_force_n'] is not None):>13s} "
                      f"{span(r['force_tracking_ratio'] for r in rows):>13s} "
                      f"{span(r['force_ripple_n'] for r in rows):>13s} "
                      f"{min(min(r['energy_min_j'].values()) for r in rows):>10.2e}", flush=True)
    print(f"# {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
