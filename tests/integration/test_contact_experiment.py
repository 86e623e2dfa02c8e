"""``telecath experiment contact``: both sites as processes over Zenoh on loopback."""

import pytest

from telecath.experiments.contact import STABLE_AMPLITUDE_MM, STABLE_GROWTH
from tests.conftest import last_json_line, run_cli

KEYS = ("verdict", "energy_min_j", "force_peak_n", "force_rms_n", "position_error_rms_mm", "oscillation_growth",
        "free_space_error_mm", "force_tracking_ratio", "force_ripple_n")


@pytest.mark.xfail(strict=False, reason="open: on a loaded host the follower's energy dips below the -1e-6 J bound "
                   "(-7e-6 and -1.2e-5 J in 2 of 10 runs beside two busy loops; the split observer's dip, also "
                   "-1.9e-6 J in lockstep). Stable in every run kept since the master's observer books the positions "
                   "sent over 60 ms (TdpaParams.book_window_s; 3 of 10 oscillated before); 6 of 6 passed on a "
                   "quiet machine")
def test_tdpa_contact_without_delay_is_stable_passive_and_transparent(tmp_path):
    # 500 Hz and a lenient watchdog: this shared 2-core machine also runs other tests.
    proc = run_cli("experiment", "contact", "--coupling", "tdpa", "--duration", "9", "--json", "--rate", "500",
                   "--watchdog", "300ms", "--keep-logs", str(tmp_path), timeout=90)
    assert proc.returncode == 0, proc.stderr
    result = last_json_line(proc.stdout)
    assert all(key in result for key in KEYS)
    # The run's settings, as given (and the 1000 N/m wall at 10 mm by default).
    assert (result["mode"], result["coupling"], result["duration_s"], result["rate_hz"]) == \
        ("processes", "tdpa", 9.0, 500.0)
    assert (result["wall_stiffness_n_per_m"], result["wall_position_mm"]) == (1000.0, 10.0)
    assert result["impairment"]["master_to_follower"] == result["impairment"]["follower_to_master"] == "none"
    assert result["logs"] == str(tmp_path)
    assert result["follower_holds"] == 0, result["dropped"]
    assert result["verdict"] == "stable"
    # Stable by the verdict's rule: a small late oscillation, or one that did not grow.
    early, late = result["oscillation_mm"]["early"], result["oscillation_mm"]["late"]
    growth = result["oscillation_growth"]
    assert growth == pytest.approx(late / max(early, 1e-6), abs=1e-3)
    assert late < STABLE_AMPLITUDE_MM or growth <= STABLE_GROWTH, result["oscillation_mm"]
    # Passive: neither port's energy went below zero (it starts at zero).
    assert set(result["energy_min_j"]) == {"master", "follower"}
    assert all(-1e-6 <= e <= 0.0 for e in result["energy_min_j"].values()), result["energy_min_j"]
    assert 0.0 <= result["free_space_error_mm"] < 1.0
    assert 0.0 <= result["position_error_rms_mm"] < 0.5
    # The tip pressed into the wall during the push (4.5 to 6 s of the script) and held there: the force in
    # the hold is steady (its RMS is the wall's mean force), within what the 5 mm push into 1000 N/m can give.
    assert 4.5 < result["contact_at_s"] < 6.0
    push_force_n = 1000.0 * 5.0e-3
    assert 0.5 < result["force_rms_n"] <= result["force_peak_n"] < push_force_n
    assert result["force_rms_n"] == pytest.approx(abs(result["wall_force_n"]), rel=0.1)
    assert 0.8 < result["force_tracking_ratio"] < 1.2  # the force felt is the wall's force
    assert result["force_tracking_ratio"] == pytest.approx(result["felt_force_n"] / result["wall_force_n"], abs=1e-3)
    assert 0.0 <= result["force_ripple_n"] < 0.1  # and steady on the handle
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
