"""The mechanism follower in the vessel from the command line: ``telecath experiment contact
--follower-device mechanism --wall vessel`` through both site processes, ``telecath follower`` and
``telecath demo`` with ``--wall vessel``, and the one-line errors for combinations that do not fit."""

import pytest

from telecath.cli import demo
from tests.conftest import last_json_line, run_cli


def _one_line_error(proc) -> str:
    lines = [line for line in proc.stderr.strip().splitlines() if line.strip()]
    assert proc.returncode == 2, proc.stderr
    assert len(lines) == 1, proc.stderr  # no traceback
    return lines[0]


def _vessel_contact(tmp_path, *flags: str) -> dict:
    # 500 Hz and a lenient watchdog: this shared 2-core machine also runs other tests.
    proc = run_cli("experiment", "contact", "--follower-device", "mechanism", "--wall", "vessel", "--coupling", "tdpa",
                   "--duration", "9", "--json", "--rate", "500", "--watchdog", "300ms", "--keep-logs", str(tmp_path),
                   *flags, timeout=120)
    assert proc.returncode == 0, proc.stderr
    result = last_json_line(proc.stdout)
    assert (result["mode"], result["follower_device"], result["wall"]) == ("processes", "mechanism", "vessel")
    assert result["follower_holds"] == 0, result["dropped"]
    # The tip met the wall during the push (4.5 to 6 s of the script) and the load cell read the push: 5 mm into
    # 1000 N/m at most, less what the catheter and the feeder take up.
    assert 4.5 < result["contact_at_s"] < 6.5, result
    assert result["wall_force_n"] < -0.1 and result["force_peak_n"] < 10.0, result
    assert result["felt_force_n"] < 0.0, result  # the master feels the push back
    assert (tmp_path / "follower.json").exists()
    return result


def test_contact_experiment_pushes_the_mechanism_into_the_vessel_through_both_sites(tmp_path):
    """With the tip map for the catheter (``--rod off``), tdpa holds the contact and renders the sensed force."""
    result = _vessel_contact(tmp_path, "--rod", "off")
    assert result["tip"]["source"] == "tip_map" and result["tip"]["rod_ticks"] == 0
    assert result["verdict"] == "stable", result
    assert 0.5 < abs(result["wall_force_n"]) < 5.0, result
    assert 0.8 < result["force_tracking_ratio"] < 1.2, result  # the master feels what the load cell senses
    assert min(result["energy_min_j"].values()) > -1e-4, result["energy_min_j"]


def test_contact_experiment_runs_the_live_rod_inside_the_follower_process(tmp_path):
    """The live rod in its worker process: it ran beside the loop, its fallbacks counted in the tip status, and
    tdpa held the contact with it. The demo's loop flags reach both site processes."""
    result = _vessel_contact(tmp_path, "--no-gc-freeze", "--spin-us", "20")
    assert result["verdict"] == "stable", result
    for site in ("master", "follower"):
        tuning = result["loop_tuning"][site]
        assert (tuning["gc"], tuning["spin_us"]) == (False, 20.0), result["loop_tuning"]
    tip = result["tip"]
    assert tip["rod_ticks"] > 0, tip
    assert tip["source"] in ("rod_model", "tip_map")
    assert tip["fallback_ticks"] + tip["rod_ticks"] > 1000, tip
    assert tip["rod_realtime_factor"] is not None and tip["rod_realtime_factor"] > 0.2, tip


def test_contact_experiment_loop_flag_mistakes_are_one_line_errors_before_any_site_starts():
    proc = run_cli("experiment", "contact", "--rt-io-priority", "3", timeout=30)
    assert "--rt-io-priority: needs --rt-priority N" in _one_line_error(proc)


@pytest.mark.parametrize("device, wall", [("lag", "vessel"), ("mechanism", "tissue")])
def test_contact_experiment_refuses_a_wall_the_follower_device_cannot_meet(device, wall):
    proc = run_cli("experiment", "contact", "--follower-device", device, "--wall", wall, timeout=30)
    line = _one_line_error(proc)
    assert f"--wall {wall}" in line and "--follower-device" in line


def test_contact_experiment_default_stays_the_lag_follower_on_the_tissue_wall_in_lockstep():
    proc = run_cli("experiment", "contact", "--lockstep", "--duration", "9", "--json", timeout=120)
    assert proc.returncode == 0, proc.stderr
    result = last_json_line(proc.stdout)
    assert (result["follower_device"], result["wall"], result["mode"]) == ("lag", "tissue", "lockstep")


@pytest.mark.parametrize("flags, named", [
    (["--wall", "tissue"], "--wall tissue"),  # the default device is the mechanism
    (["--wall", "vessel", "--follower-device", "lag"], "--wall vessel"),
    (["--wall-stiffness", "1000"], "--wall-stiffness"),  # no wall to give it to
    (["--rod", "off"], "--rod"),
    (["--wall", "tissue", "--follower-device", "lag", "--rod", "off"], "--rod"),
    (["--wall", "vessel", "--tip-rate", "0"], "--tip-rate"),
    (["--wall", "vessel", "--wall-stiffness", "5000"], "--wall-stiffness"),
    (["--wall", "vessel", "--shaft-play-t", "6"], "--shaft-play-t 6: --wall vessel runs a rigid shaft"),
    (["--wall", "vessel", "--shaft-play-t", "0", "--shaft-play-r", "3"], "--shaft-play-r 3"),
])
def test_follower_refuses_wall_flags_that_do_not_fit(flags, named):
    proc = run_cli("follower", *flags, "--duration", "1", timeout=60)
    assert named in _one_line_error(proc)


@pytest.mark.parametrize("flags, named", [
    (["--wall", "vessel", "--boards", "emulated"], "--wall vessel"),
    (["--wall-stiffness", "1000"], "--wall-stiffness"),
])
def test_demo_refuses_wall_flags_that_do_not_fit(flags, named):
    proc = run_cli("demo", *flags, "--headless", "--duration", "2", timeout=60)
    assert named in _one_line_error(proc)


def test_demo_with_the_vessel_shows_felt_and_sensed_force_at_the_feeder(capsys):
    # the sweep inserts 40 mm: far into the wall at 10 mm
    proc = run_cli("demo", "--wall", "vessel", "--headless", "--duration", "6", "--json", timeout=120)
    assert proc.returncode == 0, proc.stderr
    summary = last_json_line(proc.stdout)
    contact = summary["contact"]
    assert contact["status_samples"] > 5, contact
    peak = contact["feeder_at_peak"]
    # the load cell read the push into the wall: past 3x the introducer's 0.1 N friction (the live rod, bent
    # against the wall, pushes about 0.5 N at the feeder here; the stiffer tip map, when the rod falls back, ~1 N)
    assert abs(peak["sensed_n"]) > 0.3, contact
    # the master felt it (direct coupling: the sensed force, a feedback delay later, so generous)
    assert peak["felt_n"] is not None and peak["felt_n"] * peak["sensed_n"] > 0, contact
    assert abs(peak["felt_n"]) > 0.3 * abs(peak["sensed_n"]), contact
    assert contact["tip_contact_force_peak_n"] > 0.3, contact  # the live rod buckles at about 0.4 N here
    assert contact["tip_source"] in ("rod_model", "tip_map")
    demo._print_human(summary)  # the table shows the contact rows
    out = capsys.readouterr().out
    assert "contact: feeder force" in out and "contact: tip" in out
