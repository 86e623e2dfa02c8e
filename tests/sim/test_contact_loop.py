"""The contact experiment's acceptance cases in lockstep (telecath.experiments.lockstep): deterministic and
about two seconds a run, so every coupling and impairment case runs in CI. The two-process
experiment is checked by tests/integration/test_contact_experiment.py."""

import pytest

from telecath.experiments.contact import analyze_traces
from telecath.experiments.lockstep import ContactRun, simulate_contact
from transport.impairment import ImpairmentSpec

DELAY_100 = ImpairmentSpec(delay_s=0.1, jitter_s=0.002)  # 2 ms of jitter stands in for OS scheduling
INTERCITY = ImpairmentSpec(delay_s=0.5, jitter_s=0.02, loss=0.2, burst=4)


def contact(coupling, spec=ImpairmentSpec(), seed=1, **kwargs):
    m, f = simulate_contact(ContactRun(coupling=coupling, m2f=spec, f2m=spec, seed=seed, **kwargs))
    return analyze_traces(m, f, wall_mm=10.0, delay_m2f_s=spec.delay_s)


def test_direct_coupling_is_unstable_with_100_ms_delay_and_creates_energy():
    r = contact("direct", DELAY_100)
    assert r["verdict"] == "unstable"
    assert r["oscillation_growth"] > 1.2
    assert min(r["energy_min_j"].values()) < -1e-2


@pytest.mark.parametrize("coupling", ["tdpa", "wave"])
def test_passive_couplings_are_stable_with_100_ms_delay(coupling):
    r = contact(coupling, DELAY_100)
    assert r["verdict"] == "stable"
    assert min(r["energy_min_j"].values()) >= -1e-6
    assert r["oscillation_mm"]["late"] < 0.08  # tdpa, seed 1: 0.054 (seeds 1-10: 0 to 0.140, see below)
    assert r["force_peak_n"] > 0.1  # it did press into the wall


@pytest.mark.parametrize("coupling", ["tdpa", "wave"])
def test_passive_couplings_are_stable_against_the_stiffest_wall(coupling):
    """2000 N/m: behind the lagging servo, a port that trusted its commanded motion would see
    the servo's work as energy from the wall; wave then went unstable (growth 27)."""
    r = contact(coupling, DELAY_100, wall_stiffness=2000.0)
    assert r["verdict"] == "stable"
    assert min(r["energy_min_j"].values()) >= -1e-6


@pytest.mark.parametrize("seed", [1, 2])
def test_tdpa_is_stable_at_500_ms_with_jitter_and_bursty_loss(seed):
    r = contact("tdpa", INTERCITY, seed=seed)
    assert r["verdict"] == "stable"
    assert min(r["energy_min_j"].values()) >= -1e-6
    assert r["oscillation_mm"]["late"] < 0.08  # seeds 1-8: 0.042-0.066, against the verdict's 0.1
    assert r["free_space_error_mm"] < 1.0


def test_tdpa_without_delay_is_transparent():
    r = contact("tdpa")
    assert r["verdict"] == "stable"
    assert r["force_tracking_ratio"] == pytest.approx(1.0, abs=0.05)
    assert r["force_peak_n"] > 0.9  # the hand's spring pushes 5 mm past the wall: about 1.1 N when transparent
    assert r["free_space_error_mm"] < 0.1
    assert r["position_error_rms_mm"] < 0.5


@pytest.mark.parametrize("seed", [3, 6])
def test_tdpa_with_100_ms_delay_settles_for_the_seeds_that_used_to_oscillate(seed):
    """While the master's observer booked the device's 30 ms velocity estimate, seeds 3 and 6 (of 10)
    kept a 0.12-0.14 mm limit cycle going at the master; booked over 60 ms of the positions sent
    (TdpaParams.book_window_s) all 10 settle (late 0-0.051 mm)."""
    r = contact("tdpa", DELAY_100, seed=seed)
    assert r["verdict"] == "stable", r["oscillation_mm"]
    assert r["oscillation_mm"]["late"] < 0.08


@pytest.mark.parametrize("seed", [1, 2])
def test_tdpa_without_delay_settles_with_2_ms_of_jitter(seed):
    """With the device's 30 ms velocity booked, 3 of 8 seeds oscillated at 0.18-0.25 mm here."""
    r = contact("tdpa", ImpairmentSpec(jitter_s=0.002), seed=seed)
    assert r["verdict"] == "stable", r["oscillation_mm"]
    assert r["force_tracking_ratio"] == pytest.approx(1.0, abs=0.05)


def test_tdpa_without_delay_is_stable_at_500_hz():
    """At 500 Hz the 30 ms velocity left a 0.17 mm limit cycle (the two-process contact test runs at 500 Hz)."""
    r = contact("tdpa", rate_hz=500.0, duration_s=9.0)
    assert r["verdict"] == "stable", r["oscillation_mm"]


def test_lockstep_runs_are_deterministic():
    a = contact("tdpa", INTERCITY, seed=3)
    b = contact("tdpa", INTERCITY, seed=3)
    assert a == b
