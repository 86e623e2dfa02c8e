"""``telecath experiment contact``: both sites as processes over Zenoh on loopback."""

import pytest

from tests.conftest import last_json_line, run_cli

KEYS = ("verdict", "energy_min_j", "force_peak_n", "force_rms_n", "position_error_rms_mm", "oscillation_growth",
        "free_space_error_mm", "force_tracking_ratio", "force_ripple_n")


def test_tdpa_contact_without_delay_is_stable_passive_and_transparent(tmp_path):
    # 500 Hz and a lenient watchdog: this shared 2-core machine also runs other tests.
    proc = run_cli("experiment", "contact", "--coupling", "tdpa", "--duration", "9", "--json", "--rate", "500",
                   "--watchdog", "300ms", "--keep-logs", str(tmp_path), timeout=90)
    assert proc.returncode == 0, proc.stderr
    result = last_json_line(proc.stdout)
    assert all(key in result for key in KEYS)
    assert result["follower_holds"] == 0, result["dropped"]
    assert result["verdict"] == "stable"
    assert min(result["energy_min_j"].values()) >= -1e-6
    assert result["free_space_error_mm"] < 1.0
    assert 0.8 < result["force_tracking_ratio"] < 1.2  # the force felt is the wall's force
    assert result["force_peak_n"] > 0.5  # the tip did press into the wall
    assert (tmp_path / "master.npz").exists() and (tmp_path / "follower.npz").exists()


@pytest.mark.slow
def test_direct_coupling_goes_unstable_with_100_ms_delay():
    proc = run_cli("experiment", "contact", "--coupling", "direct", "--delay", "100ms", "--duration", "9", "--json",
                   "--rate", "500", "--watchdog", "300ms", timeout=90)
    assert proc.returncode == 0, proc.stderr
    result = last_json_line(proc.stdout)
    assert result["verdict"] == "unstable"
    assert result["oscillation_growth"] > 1.0
    assert min(result["energy_min_j"].values()) < -1e-3


@pytest.mark.slow
def test_tdpa_stays_stable_at_500_ms_with_jitter_and_bursty_loss():
    """The intercity case of the acceptance list, over Zenoh between two processes."""
    proc = run_cli("experiment", "contact", "--coupling", "tdpa", "--delay", "500ms", "--jitter", "20ms",
                   "--loss", "20%", "--burst", "4", "--json", "--rate", "500", timeout=120)
    assert proc.returncode == 0, proc.stderr
    result = last_json_line(proc.stdout)
    assert result["verdict"] == "stable", result
    assert min(result["energy_min_j"].values()) >= -1e-6
    assert result["free_space_error_mm"] < 1.0
    assert result["follower_holds"] == 0, result["dropped"]


def test_contact_rejects_a_wall_stiffness_outside_the_range():
    proc = run_cli("experiment", "contact", "--wall-stiffness", "5000", timeout=30)
    assert proc.returncode == 2
    assert "--wall-stiffness" in proc.stderr
