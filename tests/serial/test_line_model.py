"""The offline model of the serial line (benchmarks/serial_latency.py --line-model): the shipped
mechanism device on McuSim behind a line two board ticks long, in simulated time, so deterministic:
the benchmark's evidence of what the board tick's phase costs runs from a fresh clone."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

BENCHMARK = Path(__file__).resolve().parents[2] / "benchmarks" / "serial_latency.py"


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("serial_latency", BENCHMARK)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_a_line_two_board_ticks_long_tracks_worse_than_in_process_and_one_in_phase_does_not(bench):
    seconds = 1.5
    in_process = bench.line_model(seconds, None)
    in_phase = bench.line_model(seconds, (5e-4, 2e-4, 2e-4))  # the board ticks between arrival and the next read
    late = bench.line_model(seconds, (5e-4, 6e-4, 6e-4))  # 0.6 ms each way: two ticks late
    assert in_phase == pytest.approx(in_process, rel=1e-3)
    assert all(worse > 1.05 * base for worse, base in zip(late, in_process)), (in_process, late)
