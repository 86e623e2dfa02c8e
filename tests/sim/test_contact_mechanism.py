"""Issue 15's acceptance cases in lockstep: the mechanism follower (handler + feeder on the simulated
board), the live rod stepped on the simulated clock, a 1000 N/m vessel wall, the load cell's reading
as the force the follower port sends. Slow (tens of seconds a run on the 2-core machine), so one run
per case, each shared by all its assertions, and each the shortest script the verdict allows (9 s:
the push ends at 6 s, the late window is the last 2 s)."""

import numpy as np
import pytest

from telecath.experiments.contact import analyze_traces
from telecath.experiments.lockstep import ContactRun, simulate_contact
from transport.impairment import ImpairmentSpec

DELAY_100 = ImpairmentSpec(delay_s=0.1, jitter_s=0.002)
INTERCITY = ImpairmentSpec(delay_s=0.5, jitter_s=0.02, loss=0.2, burst=4)
SHORTEST_S = 9.0
pytestmark = pytest.mark.slow


def mechanism_contact(coupling, spec=ImpairmentSpec(), seed=1, duration_s=SHORTEST_S, rod="inline"):
    m, f = simulate_contact(ContactRun(coupling=coupling, m2f=spec, f2m=spec, seed=seed, duration_s=duration_s,
                                       follower_device="mechanism", wall="vessel", rod=rod))
    return m, f, analyze_traces(m, f, wall_mm=10.0, delay_m2f_s=spec.delay_s)


@pytest.fixture(scope="module")
def tdpa_no_delay():
    return mechanism_contact("tdpa")


def test_direct_is_unstable_with_100_ms_delay_on_the_mechanism():
    """With the tip map: direct's oscillation is the coupling's; under it the live rod's solver
    diverges (overflow warnings) and the run took twice as long for the same verdict."""
    _m, _f, r = mechanism_contact("direct", DELAY_100, rod="off")
    assert r["verdict"] == "unstable"
    assert min(r["energy_min_j"].values()) < -1e-2


def test_tdpa_at_zero_delay_renders_the_sensed_force(tdpa_no_delay):
    m, f, r = tdpa_no_delay
    assert r["verdict"] == "stable"
    assert r["force_peak_n"] > 0.1  # the catheter did meet the wall
    assert r["force_tracking_ratio"] >= 0.9
    # the load cell reads the model's true load within its noise and quantum
    late = slice(-2000, None)
    assert np.mean(f["force_T"][late]) == pytest.approx(np.mean(f["true_T"][late]), abs=0.01)


def test_tdpa_energy_observers_stay_passive_on_the_mechanism(tdpa_no_delay):
    """The controller keeps the energy of the mechanism's braking (its references decelerate at
    1000 mm/s^2) in reserve, so a cut never finds the budget spent (it dipped to -2e-5 J)."""
    _m, _f, r = tdpa_no_delay
    assert min(r["energy_min_j"].values()) >= -1e-6


def test_free_space_insertion_feels_the_introducer_friction(tdpa_no_delay):
    """While the mechanism inserts the catheter in free space (from when it moves, after the feeder's
    gripper handover, to 2.8 s, the hand still moving) the handle force follows the load cell's
    reading of the introducer and lumen friction (scale 1) within 20 %."""
    m, f, _r = tdpa_no_delay
    moving = float(f["t"][np.argmax((f["t"] > 1.5) & (f["x_meas_T"] > 0.2))])
    sel_f = (f["t"] > moving) & (f["t"] < 2.8)
    sel_m = (m["t"] > moving) & (m["t"] < 2.8)
    sensed = float(np.mean(f["force_T"][sel_f]))
    felt = float(np.mean(m["render_T"][sel_m]))
    assert moving < 2.4  # the handover took ~0.5 s of the hand's 1.5 s move
    assert sensed < -0.05  # the introducer's 0.1 N Coulomb friction, less its regularization at low speed
    assert felt == pytest.approx(sensed, rel=0.2)


@pytest.mark.parametrize("coupling", ["tdpa", "wave"])
@pytest.mark.parametrize("spec", [DELAY_100, INTERCITY], ids=["100ms", "500ms_jitter_loss"])
def test_passive_couplings_are_stable_on_the_mechanism(coupling, spec):
    _m, _f, r = mechanism_contact(coupling, spec)
    assert r["verdict"] == "stable"
    assert min(r["energy_min_j"].values()) >= -1e-6
    assert r["force_peak_n"] > 0.1  # it did press into the wall
