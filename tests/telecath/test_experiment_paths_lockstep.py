"""``telecath experiment paths --lockstep``: the path experiment on the shipped cores, one simulated clock."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from sim.scenario import parse_scenario
from telecath.cli import main
from telecath.experiments.paths import analyze_run, follower_speed_limits
from telecath.experiments.paths_lockstep import LockstepJob, run_lockstep
from transport.impairment import profile_from_flags

# R 0 -> 90 -> 0 at T 10 mm, B 25 deg (as tests/integration/test_paths_experiment.py): about 8 s simulated

# R 0 -> 45 -> 0 at T 5 mm, B 15 deg: about 4 s simulated
TINY = """
name = "tiny"
kind = "path"
repeat = 1
lead_in_s = 0.3
[[setup]]
to = [5, 0, 15]
[[cycle]]
to = [5, 45, 15]
[[cycle]]
to = [5, 0, 15]
"""


@pytest.fixture
def tiny_scenario(tmp_path):
    path = tmp_path / "tiny.toml"
    path.write_text(TINY)
    return path


def _job(seed: int = 1) -> LockstepJob:
    return LockstepJob(parse_scenario(TINY, "tiny.toml"), follower_speed_limits("mechanism"),
                       profile_from_flags(seed=seed), seed=seed, rate_hz=500.0, watchdog_s=0.25)


def _paths(capsys, *argv: str) -> dict:
    """Run ``telecath experiment paths ARGV --json`` in this process; its JSON summary."""
    assert main(["experiment", "paths", *argv, "--json", "--no-plots"]) == 0
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def _without_wall_time(value):
    if isinstance(value, dict):
        return {k: _without_wall_time(v) for k, v in value.items() if k not in ("wall_s", "out", "figures")}
    if isinstance(value, list):
        return [_without_wall_time(v) for v in value]
    return value


def test_a_short_lockstep_run_reports_errors_of_sensible_magnitude(capsys, tmp_path, short_scenario):
    summary = _paths(capsys, "--lockstep", "--scenario", str(short_scenario), "--out", str(tmp_path / "out"))
    assert summary["mode"] == "lockstep"
    errors = summary["paths"]["short"]
    for plane in ("x-y", "x-z", "y-z"):
        for key in ("mee_cm", "mae_cm", "path_mee_cm", "path_mae_cm", "wallclock_mee_cm"):
            assert math.isfinite(errors[plane][key]) and errors[plane][key] >= 0
        assert 0.05 < errors[plane]["mee_cm"] < 3.0
        assert errors[plane]["mee_cm"] <= errors[plane]["mae_cm"] <= math.sqrt(2) * errors[plane]["mee_cm"] + 1e-9
        # no delay: pairing with the command executed or with the operator's pose at that instant barely differs
        assert abs(errors[plane]["wallclock_mee_cm"] - errors[plane]["mee_cm"]) < 0.02
    run = summary["runs"]["short"]
    assert run["follower_holds"] == 0 and run["feeder_faults"] == [] and run["start_joints"] == [0.0, 0.0, 0.0]
    assert run["dropped"] == {"not_engaged": 1}  # the master's first command, before it engages
    assert run["frames"] > 250 * 5
    assert run["recording"] == "" and not (tmp_path / "out" / "runs").exists()  # no MCAP in lockstep
    assert 0 < run["command_age_ms"] < 10
    assert "short" in (tmp_path / "out" / "report.md").read_text()


def test_the_same_seed_gives_identical_runs_and_another_seed_other_capture_noise():
    first, second, other = run_lockstep(_job(1)), run_lockstep(_job(1)), run_lockstep(_job(2))
    np.testing.assert_array_equal(first.commands, second.commands)
    for name in ("t", "position_cm", "truth_cm", "command_seq"):
        np.testing.assert_array_equal(getattr(first.frames, name), getattr(second.frames, name))
    assert first.follower == second.follower and first.start_joints == second.start_joints
    a, b = analyze_run(first), analyze_run(second)
    assert {k: v for k, v in a.items() if k not in ("wall_s", "_plot")} == \
        {k: v for k, v in b.items() if k not in ("wall_s", "_plot")}
    np.testing.assert_array_equal(first.frames.truth_cm, other.frames.truth_cm)  # the loss-free run is the same
    assert not np.array_equal(first.frames.position_cm, other.frames.position_cm)  # only the capture noise differs


def test_a_sweep_over_worker_processes_gives_the_results_of_one_process(capsys, tmp_path, tiny_scenario):
    argv = ["--lockstep", "--scenario", str(tiny_scenario), "--sweep", "loss=0,20%", "--burst", "4"]
    serial = _paths(capsys, *argv, "--jobs", "1", "--out", str(tmp_path / "serial"))
    spread = _paths(capsys, *argv, "--jobs", "2", "--out", str(tmp_path / "spread"))
    assert [c["cell"] for c in spread["sweep"]] == [{"loss": "0%"}, {"loss": "20%"}]
    assert _without_wall_time(spread) == _without_wall_time(serial)
    lossy = spread["sweep"][1]["runs"]["tiny"]
    assert lossy["follower_holds"] == 0  # bursts of ~4 lost commands (8 ms) are far below the 250 ms watchdog


def test_the_workers_do_not_import_zenoh():
    code = "import sys, telecath.experiments.paths_lockstep; assert 'zenoh' not in sys.modules"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True).returncode == 0


@pytest.mark.parametrize("argv, message", [
    (["--lockstep", "--jobs", "0"], "--jobs: must be >= 1, got 0"),
    (["--lockstep", "--jobs", "two"], "--jobs"),
    (["--jobs", "2"], "--jobs: only with --lockstep"),
    (["--lockstep", "--rate", "0"], "--rate"),
])
def test_bad_flags_are_one_line_errors_naming_the_flag(capsys, argv, message):
    assert main(["experiment", "paths", *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
