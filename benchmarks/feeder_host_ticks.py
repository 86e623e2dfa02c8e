#!/usr/bin/env python3
"""The feeder's shaft strain against the host's tick pattern (issue 13, item 6). Not a test: it measures.

Drives the in-process mechanism (sequencer on the simulated board, simulated time) through the
``sweep`` operator (40 mm on a 15 mm stroke: coupled strokes and re-grips) with host ticks at fixed
intervals, random intervals and stalls, and prints, per pattern, the worst true shaft strain (the
plant's, mm), the worst twist (deg), the feeder's faults and the re-grips, the table of
docs/follower.md. Deterministic (seeded), so no side-by-side baseline is needed: run it on a
checkout of another commit to compare.

    python benchmarks/feeder_host_ticks.py                  # every pattern, 12 s each: ~2 min
    python benchmarks/feeder_host_ticks.py --patterns 7ms,4-7ms --duration 4

Prints a table, then as the LAST stdout line one JSON object.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from follower_site.mcu_sim import McuSim  # noqa: E402
from follower_site.mechanism_device import SIM_START, MechanismConfig, MechanismFollowerDevice  # noqa: E402
from sim.scripted import motion_by_name  # noqa: E402
from telecath.core.joints import Joints  # noqa: E402


def _fixed(ms: float):
    return lambda rng, t, k: ms * 1e-3


PATTERNS = {
    "1ms": _fixed(1), "5ms": _fixed(5), "7ms": _fixed(7), "10ms": _fixed(10), "25ms": _fixed(25),
    "50ms": _fixed(50),
    "4-7ms": lambda rng, t, k: rng.uniform(4, 7) * 1e-3,
    "1-60ms": lambda rng, t, k: rng.uniform(1, 60) * 1e-3,
    "stall200@1ms": lambda rng, t, k: 0.2 if k % 700 == 350 else 1e-3,  # a 200 ms stall every 0.9 s
    "stall200@5ms": lambda rng, t, k: 0.2 if k % 150 == 75 else 5e-3,
    "30ms<->1ms": lambda rng, t, k: 30e-3 if (t % 2.0) < 1.0 else 1e-3,  # a second at 30 ms, then back
}


def run(pattern: str, duration_s: float, seed: int = 7) -> dict:
    """The sweep with this pattern's host ticks until ``duration_s`` or the first feeder fault."""
    tick = PATTERNS[pattern]
    sweep = motion_by_name("sweep")
    config = MechanismConfig(stroke_mm=15.0)
    dev = MechanismFollowerDevice(config, McuSim(config.mcu_config(), initial=SIM_START))
    dev.home()
    start = dev.measured_js()
    rng = np.random.default_rng(seed)
    t, k, strain, twist = 0.0, 0, 0.0, 0.0
    while t < duration_s and not dev.faults():
        t += tick(rng, t, k)
        k += 1
        p, _ = sweep(t)
        dev.update(t)
        dev.servo_jp(Joints(start.T_mm + p.T_mm, start.R_deg + p.R_deg, start.B_deg + p.B_deg))
        dev.write(t)
        truth = dev.mcu.truth()
        strain, twist = max(strain, abs(truth.strain_mm)), max(twist, abs(truth.twist_deg))
    return {"pattern": pattern, "strain_mm": round(strain, 4), "twist_deg": round(twist, 4),
            "faults": dev.faults(), "regrips": dev.feeder_summary()["regrips"], "until_s": round(t, 3)}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--patterns", default=",".join(PATTERNS),
                        help=f"comma-separated, of: {', '.join(PATTERNS)} (default all)")
    parser.add_argument("--duration", type=float, default=12.0, help="simulated seconds per pattern (default 12)")
    args = parser.parse_args(argv)
    names = [p for p in args.patterns.split(",") if p]
    unknown = [p for p in names if p not in PATTERNS]
    if unknown:
        parser.error(f"--patterns: unknown {', '.join(unknown)} (known: {', '.join(PATTERNS)})")
    if not args.duration > 0:
        parser.error(f"--duration: must be > 0 s, got {args.duration}")
    rows = []
    print(f"{'host ticks':14s} {'strain mm':>10s} {'twist deg':>10s} {'regrips':>8s}  faults (until s)")
    for name in names:
        row = run(name, args.duration)
        rows.append(row)
        print(f"{name:14s} {row['strain_mm']:10.3f} {row['twist_deg']:10.3f} {row['regrips']:8d}  "
              f"{','.join(row['faults']) or '-'} ({row['until_s']:g})", flush=True)
    print(json.dumps({"benchmark": "feeder_host_ticks", "duration_s": args.duration, "runs": rows}))


if __name__ == "__main__":
    main()
