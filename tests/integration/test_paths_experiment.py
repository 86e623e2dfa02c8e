"""``telecath experiment paths`` end to end: both sites as processes over Zenoh on 127.0.0.1.

Short scenarios (a few seconds of motion instead of the paper's full cycles) keep these quick;
the full set's numbers are in docs/experiments.md.
"""

from __future__ import annotations

import csv
import math

import pytest

from telecath.core.messages import decoder_for
from telecath.observe.recording import read_recording
from tests.conftest import last_json_line, run_cli

pytestmark = pytest.mark.integration

# R 0 -> 90 -> 0 at T 10 mm, B 25 deg: about 7 s of motion per run


@pytest.mark.slow
def test_a_short_run_reports_errors_and_records_every_stream(tmp_path, short_scenario):
    out = tmp_path / "out"
    result = run_cli("experiment", "paths", "--scenario", str(short_scenario), "--out", str(out), "--json",
                     "--no-plots", timeout=120)
    assert result.returncode == 0, result.stderr
    summary = last_json_line(result.stdout)
    errors = summary["paths"]["short"]
    for plane in ("x-y", "x-z", "y-z"):
        for key in ("mee_cm", "mae_cm", "path_mee_cm", "path_mae_cm"):
            assert math.isfinite(errors[plane][key]) and errors[plane][key] >= 0
        # the nonlinear catheter (dead zone, hysteresis, gravity) does not reach the ideal path, but it is close
        assert 0.05 < errors[plane]["mee_cm"] < 3.0
        assert errors[plane]["mee_cm"] <= errors[plane]["mae_cm"] <= math.sqrt(2) * errors[plane]["mee_cm"] + 1e-9
    run = summary["runs"]["short"]
    assert run["follower_holds"] == 0 and run["feeder_faults"] == [] and run["start_joints"] == [0.0, 0.0, 0.0]
    assert run["frames"] > 250 * 5  # 250 Hz capture over the cycle and more
    assert "short" in (out / "report.md").read_text()
    assert len(list(csv.DictReader(open(out / "errors.csv")))) == 3
    # the recording opens with the standard reader and holds the tip stream with decodable samples
    recording = read_recording(run["recording"])
    tips = [m for m in recording if m.topic.endswith("/follower/tip")]
    assert len(tips) > 250 * 5
    tip = decoder_for("tip").decode(tips[-1].data)
    assert len(tip.position_cm) == 3 and tip.command_seq > 0
    topics = {m.topic.rsplit("/", 1)[-1] for m in read_recording(run["recording"])}
    assert {"command", "feedback", "state", "heartbeat", "tip"} <= topics


@pytest.mark.slow
def test_sweep_over_delay_shows_the_lag_only_in_the_wall_clock_error(tmp_path, short_scenario):
    out = tmp_path / "sweep"
    # Rigid shaft: this checks that delay leaks into no metric but the wall-clock one; the shaft's play adds
    # path-dependent state (start-up lost motion); with it on, one CI run saw the time-aligned error differ by 0.021 cm.
    result = run_cli("experiment", "paths", "--scenario", str(short_scenario), "--sweep", "delay=0,200ms",
                     "--shaft-play-t", "0", "--shaft-play-r", "0",
                     "--out", str(out), "--json", "--no-plots", timeout=180)
    assert result.returncode == 0, result.stderr
    summary = last_json_line(result.stdout)
    cells = summary["sweep"]
    assert [c["cell"] for c in cells] == [{"delay": "0ms"}, {"delay": "200ms"}]
    without, with_delay = (c["mean_over_planes"]["short"] for c in cells)
    # 200 ms behind the operator at 36 deg/s: the tip lags ~7 deg along the arc, which only the
    # wall-clock pairing sees (the full circular sweep: +0.07 cm at 200 ms, docs/experiments.md) ...
    assert with_delay["wallclock_mee_cm"] > without["wallclock_mee_cm"] + 0.02
    # ... open loop, the follower still executes each command as sent: the other two barely move
    assert abs(with_delay["time_aligned_mee_cm"] - without["time_aligned_mee_cm"]) < 0.02
    assert abs(with_delay["path_mee_cm"] - without["path_mee_cm"]) < 0.02
    assert cells[1]["runs"]["short"]["command_age_ms"] > 150
    rows = list(csv.DictReader(open(out / "sweep.csv")))
    assert len(rows) == 2 * 3 and all(r["time_aligned_mee_cm"] and r["path_mee_cm"] for r in rows)


def test_bad_flags_fail_before_any_site_starts(short_scenario):
    result = run_cli("experiment", "paths", "--sweep", "delay=0,5x", "--scenario", str(short_scenario))
    assert result.returncode == 2 and "--sweep delay" in result.stderr
    result = run_cli("experiment", "paths", "--scenario", "no-such-scenario")
    assert result.returncode == 2 and "unknown scenario" in result.stderr
    result = run_cli("experiment", "paths", "--scenario", str(short_scenario), "--repeat", "0")
    assert result.returncode == 2 and "--repeat" in result.stderr
