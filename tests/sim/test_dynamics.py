"""BDF-alpha rod dynamics: coefficients, dissipation, steady state, convergence, validation."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sim.catheter.dynamics import CatheterDynamics, bdf_alpha_coefficients
from sim.catheter.params import CatheterParameterError, CatheterParams, RodLoads
from sim.catheter.rod import solve_static

PARAMS = CatheterParams()


def test_bdf_alpha_coefficients_reduce_to_bdf2_and_trapezoid():
    c0, c1, c2, d1 = bdf_alpha_coefficients(0.01, 0.0)
    assert (c0, c1, c2, d1) == pytest.approx((150.0, -200.0, 50.0, 0.0))
    c0, c1, c2, d1 = bdf_alpha_coefficients(0.01, -0.5)
    assert (c0, c1, c2, d1) == pytest.approx((200.0, -200.0, 0.0, -1.0))
    for alpha in (-0.5, -0.3, -0.2, 0.0):
        c0, c1, c2, _ = bdf_alpha_coefficients(0.004, alpha)
        assert c0 + c1 + c2 == pytest.approx(0.0, abs=1e-9)  # a constant has zero rate


@pytest.mark.parametrize("scheme", ["heun", "euler"])
def test_free_vibration_after_release_decays_and_never_gains_energy(scheme):
    model = CatheterDynamics(PARAMS, dt=0.002, nodes=12, scheme=scheme)
    loaded = RodLoads(tip_force_n=(0.08, 0.0, 0.0))
    state = model.initial_state(loaded)
    energies = [model.energy(state)]
    tips = [state.tip_position[0]]
    for _ in range(150):
        state = model.step(state, RodLoads())
        energies.append(model.energy(state))
        tips.append(state.tip_position[0])
    energies = np.array(energies)
    if scheme == "heun":  # its quadrature (trapezoidal in s) makes the energy a clean Lyapunov function
        assert np.all(np.diff(energies) <= 1e-9 * energies[0])
    else:  # first-order in s: the measured energy wiggles by O(h), but never above the start
        assert np.all(energies[1:] < energies[0])
    assert energies[-1] < 0.02 * energies[0]
    tips = np.array(tips)
    assert np.any(tips < 0)  # it overshoots: an underdamped vibration, not a creep
    assert abs(tips[-1]) < 0.02 * abs(tips[0])


@settings(max_examples=5, deadline=None, derandomize=True)
@given(
    force=st.tuples(st.floats(-0.1, 0.1), st.floats(-0.1, 0.1)),
    tension=st.floats(0.0, 5.0),
    alpha=st.sampled_from([-0.5, -0.2, 0.0]),
)
def test_the_model_never_creates_energy_without_input(force, tension, alpha):
    model = CatheterDynamics(PARAMS, dt=0.004, nodes=8, alpha=alpha, scheme="heun")
    state = model.initial_state(RodLoads(tip_force_n=(force[0], force[1], 0.0), tendon_tension_n=(tension, 0.0)))
    energies = [model.energy(state)]
    for _ in range(40):
        state = model.step(state, RodLoads())
        energies.append(model.energy(state))
    assert np.all(np.diff(energies) <= 1e-12 + 1e-6 * energies[0])
    assert energies[-1] <= 0.2 * energies[0]


@pytest.mark.parametrize("scheme", ["euler", "heun"])
def test_steady_state_equals_the_static_solution(scheme):
    loads = RodLoads(tendon_tension_n=(0.0, 4.0), tip_force_n=(0.03, 0.02, 0.0), gravity_m_s2=(0.0, -9.81, 0.0))
    model = CatheterDynamics(PARAMS, dt=0.005, nodes=10, scheme=scheme)
    state = model.initial_state(RodLoads())
    for _ in range(200):
        state = model.step(state, loads)
    static = solve_static(PARAMS, loads, intervals=9, scheme=scheme)
    np.testing.assert_allclose(state.positions, static.position, atol=1e-7)
    # and, for the second-order scheme, close to the converged static shape
    if scheme == "heun":
        converged = solve_static(PARAMS, loads, intervals=64).tip_position
        assert np.linalg.norm(state.tip_position - converged) < 5e-3 * PARAMS.length_m


def test_initial_state_is_at_rest():
    loads = RodLoads(tip_force_n=(0.05, 0, 0), gravity_m_s2=(0, 0, -9.81))
    model = CatheterDynamics(PARAMS, dt=0.005, nodes=10)
    state = model.initial_state(loads)
    after = model.step(state, loads)
    np.testing.assert_allclose(after.nodes[:, :, 0], state.nodes[:, :, 0], atol=1e-10)
    np.testing.assert_allclose(after.nodes[:, :, 6:8], 0.0, atol=1e-9)


def _tip_after_ramp(dt, nodes, scheme="euler", duration=0.04):
    model = CatheterDynamics(PARAMS, dt=dt, nodes=nodes, scheme=scheme)
    state = model.initial_state(RodLoads())
    steps = int(round(duration / dt))
    for i in range(1, steps + 1):
        t = i * dt
        state = model.step(state, RodLoads(tip_force_n=(0.1 * min(t / 0.02, 1.0), 0, 0)))
    return state.tip_position


def test_converges_in_time_step():
    tips = [_tip_after_ramp(dt, nodes=8) for dt in (0.004, 0.002, 0.001)]
    first, second = np.linalg.norm(tips[0] - tips[1]), np.linalg.norm(tips[1] - tips[2])
    assert second < 0.6 * first


def test_converges_in_node_count():
    tips = [_tip_after_ramp(0.004, nodes=n, scheme="heun") for n in (5, 9, 17)]
    first, second = np.linalg.norm(tips[0] - tips[1]), np.linalg.norm(tips[1] - tips[2])
    assert second < 0.4 * first


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"dt": 0.0}, "dt"),
        ({"dt": float("nan")}, "dt"),
        ({"alpha": 0.3}, "alpha"),
        ({"nodes": 1}, "nodes"),
        ({"scheme": "implicit"}, "scheme"),
        ({"solver": "collocation"}, "solver"),
        ({"solver": "multiple", "scheme": "heun"}, "solver"),
        ({"fallback_iterations": -1}, "fallback_iterations"),
    ],
)
def test_invalid_settings_raise_clear_errors(kwargs, message):
    with pytest.raises(CatheterParameterError, match=message):
        CatheterDynamics(PARAMS, **kwargs)


def _bend_and_shake(model, steps=60):
    """Tip positions (steps, 3) and the mean solver passes of a tendon ramp with a swaying tip force."""
    state = model.initial_state(RodLoads(gravity_m_s2=(0, -9.81, 0)))
    tips, passes = [], []
    for i in range(1, steps + 1):
        tension = PARAMS.tension_for_tip_angle(np.radians(60.0) * min(i / 40, 1.0))
        loads = RodLoads(tendon_tension_n=tension, tip_force_n=(0, 0.01 * np.sin(0.2 * i), 0), gravity_m_s2=(0, -9.81, 0))
        state = model.step(state, loads)
        tips.append(state.tip_position)
        passes.append(state.iterations)
    return np.array(tips), np.mean(passes)


def test_linearized_last_newton_step_matches_full_newton():
    def run(linearize_below):
        return _bend_and_shake(CatheterDynamics(PARAMS, dt=0.005, nodes=10, linearize_below=linearize_below,
                                                solver="single"))

    exact, exact_passes = run(0.0)
    fast, fast_passes = run(CatheterDynamics(PARAMS).linearize_below)
    assert np.abs(fast - exact).max() < 5e-6 * PARAMS.length_m  # 0.4 um, vs ~40 um discretization error
    assert fast_passes < exact_passes


@pytest.mark.parametrize("nodes", [10, 20])
def test_multiple_shooting_gives_the_fully_converged_single_shooting_solution(nodes):
    exact, _ = _bend_and_shake(CatheterDynamics(PARAMS, dt=0.005, nodes=nodes, linearize_below=0.0, solver="single"))
    model = CatheterDynamics(PARAMS, dt=0.005, nodes=nodes)
    assert model.solver == "multiple"
    tips, evaluations = _bend_and_shake(model)
    # 1.6 nm (it is within 0.3 nm); the linearized single shooting is within about 0.1 um
    assert np.abs(tips - exact).max() < 2e-8 * PARAMS.length_m
    # the Jacobian blocks are reused across steps (this ramp changes the loads fast: about 5 evaluations
    # of the nodes a step, one refresh in three steps)
    assert evaluations < 6.0
    assert model._jacobian_cache.refreshes < 30


def test_multiple_shooting_falls_back_to_single_shooting_when_it_does_not_converge(monkeypatch):
    import sim.catheter.multiple_shooting as multiple_shooting

    exact, _ = _bend_and_shake(CatheterDynamics(PARAMS, dt=0.005, nodes=10, solver="single"), steps=10)
    monkeypatch.setattr(multiple_shooting, "MAX_ITERATIONS", 0)
    tips, _ = _bend_and_shake(CatheterDynamics(PARAMS, dt=0.005, nodes=10), steps=10)
    np.testing.assert_array_equal(tips, exact)
    with pytest.raises(RuntimeError, match="multiple shooting"):  # without a fallback the step fails
        _bend_and_shake(CatheterDynamics(PARAMS, dt=0.005, nodes=10, fallback_iterations=0), steps=1)


def test_multiple_shooting_blocks_do_not_depend_on_their_chunking(monkeypatch):
    """The finite-difference copies go through the transition in chunks (kept below OpenBLAS's
    threading size); the chunk size changes nothing but the call count."""
    import sim.catheter.multiple_shooting as multiple_shooting

    whole, _ = _bend_and_shake(CatheterDynamics(PARAMS, dt=0.005, nodes=20), steps=10)
    monkeypatch.setattr(multiple_shooting, "FD_CHUNK_ROWS", 7)
    chunked, _ = _bend_and_shake(CatheterDynamics(PARAMS, dt=0.005, nodes=20), steps=10)
    np.testing.assert_allclose(chunked, whole, rtol=0, atol=1e-12)
