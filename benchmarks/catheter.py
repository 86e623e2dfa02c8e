"""Speed of the catheter model: static solve, dynamic step at N = 40 nodes, real-time factor.

Run: python benchmarks/catheter.py [--quick]. Prints a table, then one JSON line
(static_ms, dynamic_step_ms, realtime_factor, ...). Times are medians of repeated runs.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from sim.catheter import CatheterDynamics, CatheterKinematics, CatheterParams, RodLoads, TipMap, solve_static  # noqa: E402

DT = 0.005
NODES = 40


def _median_ms(fn, repeats: int) -> float:
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        samples.append((time.perf_counter() - start) * 1e3)
    return statistics.median(samples)


def bench_static(params: CatheterParams, repeats: int) -> dict:
    """Cold solves (straight-rod initial guess) of three representative load cases."""
    g = 9.81
    cases = {
        "tip load 0.176 N (paper case 10)": RodLoads(tip_force_n=(0.1761, 0, 0)),
        "tendon 60 deg + gravity": RodLoads(
            tendon_tension_n=params.tension_for_tip_angle(math.radians(60)), gravity_m_s2=(0, -g, 0)
        ),
        "tendon 100 deg + tip load + gravity": RodLoads(
            tendon_tension_n=params.tension_for_tip_angle(math.radians(100)),
            tip_force_n=(0.02, 0.02, 0),
            gravity_m_s2=(g, 0, 0),
        ),
    }
    out = {}
    for name, loads in cases.items():
        solution = solve_static(params, loads)
        out[name] = (_median_ms(lambda: solve_static(params, loads), repeats), solution.iterations)
    return out


def bench_dynamics(params: CatheterParams, scheme: str, sim_seconds: float, solver: str | None = None) -> dict:
    """Knob-like ramp to 60 deg with gravity, then hold: step time and real-time factor at dt = 5 ms.
    ``solver``: the model's (None: the scheme's default, multiple shooting for euler; "single")."""
    model = CatheterDynamics(params, dt=DT, nodes=NODES, scheme=scheme, solver=solver)
    gravity = (0.0, -9.81, 0.0)
    state = model.initial_state(RodLoads(gravity_m_s2=gravity))
    steps = int(round(sim_seconds / DT))
    times, passes = [], []
    start = time.perf_counter()
    for i in range(1, steps + 1):
        angle = math.radians(60.0) * min(i * DT / 0.3, 1.0)
        loads = RodLoads(tendon_tension_n=params.tension_for_tip_angle(angle), gravity_m_s2=gravity)
        t0 = time.perf_counter()
        state = model.step(state, loads)
        times.append((time.perf_counter() - t0) * 1e3)
        passes.append(state.iterations)
    wall = time.perf_counter() - start
    return {
        "step_ms_median": statistics.median(times),
        "step_ms_p95": float(np.percentile(times, 95)),
        "passes_mean": float(np.mean(passes)),
        "realtime_factor": steps * DT / wall,
        "wall_s_per_sim_s": wall / (steps * DT),
    }


def bench_tip_map(repeats: int) -> dict:
    kin = CatheterKinematics()
    start = time.perf_counter()
    tip_map = TipMap.generate(kin, max_tip_deg=60.0, tip_step_deg=5.0, roll_step_deg=30.0)
    build_s = time.perf_counter() - start
    state = kin.knob.initial_state()
    knobs = np.linspace(-30, 30, repeats)
    start = time.perf_counter()
    for b in knobs:
        _, _, state = tip_map.query(10.0, 45.0, float(b), state)
    query_us = (time.perf_counter() - start) / repeats * 1e6
    points = tip_map.table.shape[0] * (tip_map.table.shape[1] - 1)
    return {"query_us": query_us, "build_s_per_point_ms": build_s / points * 1e3}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats (for CI smoke runs)")
    args = parser.parse_args()
    repeats = 5 if args.quick else 40
    sim_seconds = 0.2 if args.quick else 1.0
    params = CatheterParams()

    static = bench_static(params, repeats)
    dynamic = bench_dynamics(params, "euler", sim_seconds)
    dynamic_single = bench_dynamics(params, "euler", sim_seconds, solver="single")
    dynamic_heun = bench_dynamics(params, "heun", sim_seconds / 2)
    tip_map = bench_tip_map(200 if args.quick else 2000)

    print("static solve (RK4, 12 intervals, cold start):")
    for name, (ms, passes) in static.items():
        print(f"  {name:40s} {ms:7.2f} ms  ({passes} shooting passes of 7 batched columns)")
    for label, result in (("euler (default)", dynamic), ("euler, single", dynamic_single), ("heun", dynamic_heun)):
        print(
            f"dynamic step, N = {NODES} nodes, dt = {DT * 1e3:.0f} ms, {label:15s}: median {result['step_ms_median']:.2f} ms, "
            f"p95 {result['step_ms_p95']:.2f} ms, {result['passes_mean']:.2f} passes (evaluations)/step, "
            f"real-time factor {result['realtime_factor']:.2f}"
        )
    print(f"tip map query (knob model + bilinear): {tip_map['query_us']:.1f} us; "
          f"map build {tip_map['build_s_per_point_ms']:.2f} ms per grid point")
    static_ms = max(ms for ms, _ in static.values())
    print(
        json.dumps(
            {
                "static_ms": round(static_ms, 3),
                "dynamic_step_ms": round(dynamic["step_ms_median"], 3),
                "realtime_factor": round(dynamic["realtime_factor"], 3),
                "dynamic_step_ms_single_shooting": round(dynamic_single["step_ms_median"], 3),
                "realtime_factor_single_shooting": round(dynamic_single["realtime_factor"], 3),
                "dynamic_step_ms_heun": round(dynamic_heun["step_ms_median"], 3),
                "realtime_factor_heun": round(dynamic_heun["realtime_factor"], 3),
                "tip_map_query_us": round(tip_map["query_us"], 2),
                "nodes": NODES,
                "dt_s": DT,
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
