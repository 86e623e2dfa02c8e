"""Issue 15's acceptance cases in lockstep: the mechanism follower (handler + feeder on the simulated
board), the live rod stepped on the simulated clock, a 1000 N/m vessel wall, the load cell's reading
as the force the follower port sends. About 20-50 s a run on the 2-core machine, hence few and slow."""

import numpy as np
import pytest

from telecath.experiments.contact import analyze_traces
from telecath.experiments.lockstep import ContactRun, simulate_contact
from transport.impairment import ImpairmentSpec

DELAY_100 = ImpairmentSpec(delay_s=0.1, jitter_s=0.002)
pytestmark = pytest.mark.slow


def mechanism_contact(coupling, spec=ImpairmentSpec(), seed=1):
    m, f = simulate_contact(ContactRun(coupling=coupling, m2f=spec, f2m=spec, seed=seed,
                                       follower_device="mechanism", wall="vessel", rod="inline"))
    return m, f, analyze_traces(m, f, wall_mm=10.0, delay_m2f_s=spec.delay_s)


@pytest.fixture(scope="module")
def tdpa_no_delay():
    return mechanism_contact("tdpa")


def test_direct_is_unstable_with_100_ms_delay_on_the_mechanism():
    _m, _f, r = mechanism_contact("direct", DELAY_100)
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


@pytest.mark.xfail(strict=True, reason="issue 15 open: the handle also renders TDPA's master damping (5 N s/m): "
                   "-0.108 N felt against -0.084 N sensed in free space, 28 % over (docs/coupling.md)")
def test_free_space_insertion_feels_the_introducer_friction(tdpa_no_delay):
    """While the hand moves the catheter in free space (1.5-3 s) the handle force follows the load
    cell's reading of the introducer and lumen friction (scale 1) within 20 %."""
    m, f, _r = tdpa_no_delay
    sel_f = (f["t"] > 1.8) & (f["t"] < 2.8)
    sel_m = (m["t"] > 1.8) & (m["t"] < 2.8)
    sensed = float(np.mean(f["force_T"][sel_f]))
    felt = float(np.mean(m["render_T"][sel_m]))
    assert sensed < -0.05  # the introducer's 0.1 N Coulomb friction, less its regularization at low speed
    assert felt == pytest.approx(sensed, rel=0.2)


@pytest.mark.xfail(strict=True, reason="issue 15 open: the mechanism brakes past the TDPA controller's planned "
                   "step (its reference decelerates at 1000 mm/s^2), so the follower's observer dips to "
                   "about -2e-5 J against the introducer friction (docs/coupling.md)")
def test_tdpa_energy_observers_stay_passive_on_the_mechanism(tdpa_no_delay):
    _m, _f, r = tdpa_no_delay
    assert min(r["energy_min_j"].values()) >= -1e-6


def test_tdpa_is_stable_with_100_ms_delay_on_the_mechanism():
    _m, _f, r = mechanism_contact("tdpa", DELAY_100)
    assert r["verdict"] == "stable"
    assert r["force_peak_n"] > 0.1
