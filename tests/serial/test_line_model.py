"""The offline model of the serial line (benchmarks/serial_latency.py --line-model): the shipped
mechanism device on McuSim behind a line two board ticks long, in simulated time, so deterministic:
the benchmark's evidence of what the board tick's phase costs, and that stamped setpoints win it
back, runs from a fresh clone."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

BENCHMARK = Path(__file__).resolve().parents[2] / "benchmarks" / "serial_latency.py"
IN_PHASE = (5e-4, 2e-4, 2e-4)  # the board ticks between a setpoint's arrival and the host's next read
TWO_TICKS_LATE = (5e-4, 6e-4, 6e-4)  # 0.6 ms each way


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("serial_latency", BENCHMARK)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_unstamped_setpoints_two_board_ticks_late_track_worse_than_in_process_and_in_phase_do_not(bench):
    seconds = 1.5
    in_process = bench.line_model(seconds, None)
    in_phase = bench.line_model(seconds, IN_PHASE, stamped=False)
    late = bench.line_model(seconds, TWO_TICKS_LATE, stamped=False)
    assert in_phase == pytest.approx(in_process, rel=1e-3)
    assert all(worse > 1.05 * base for worse, base in zip(late, in_process)), (in_process, late)


def test_setpoints_stamped_with_the_state_they_answer_track_as_in_process_two_ticks_late(bench):
    seconds = 1.5
    in_process = bench.line_model(seconds, None)
    late = bench.line_model(seconds, TWO_TICKS_LATE)
    assert late == pytest.approx(in_process, rel=0.03), (in_process, late)  # T 1.02 in 1.5 s (1.01 in 10 s)
