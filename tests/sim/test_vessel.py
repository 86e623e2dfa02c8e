"""The vessel model (sim/vessel.py): a unilateral, damped, frictional end wall solved at the rod tip,
and the shaft's introducer and lumen friction."""

import numpy as np
import pytest

from sim.vessel import Introducer, Lumen, VesselEnvironment, VesselWall, step_rod_in_vessel
from telecath.core.joints import Joints


@pytest.mark.parametrize("stiffness", [50.0, 2500.0, float("nan")])
def test_wall_stiffness_outside_the_range_is_refused(stiffness):
    with pytest.raises(ValueError, match="stiffness"):
        VesselWall(stiffness_n_per_m=stiffness)


def test_wall_pushes_back_and_never_pulls():
    wall = VesselWall(stiffness_n_per_m=1000.0, damping_n_s_per_m=0.5)
    d = np.array([-1e-3, 0.0, 1e-3, 1e-3])
    v = np.array([0.0, 0.0, 0.0, -3.0])  # the last one retracts fast: damping may not make it pull
    f = wall.normal_force_n(d, v)
    assert f[0] == 0.0 and f[1] == 0.0
    assert f[2] == pytest.approx(-1.0)
    assert f[3] == 0.0


def test_wall_friction_opposes_the_tip_sliding_and_is_bounded_by_mu_n():
    wall = VesselWall(friction_coefficient=0.2)
    tip = np.array([[0.0, 0.0, 0.081]])
    f = wall.tip_force_rod(tip, np.array([[0.05, 0.0, 0.0]]), wall_z_m=0.080, wall_velocity_m_s=0.0)[0]
    assert f[2] == pytest.approx(-1.0)
    assert f[0] < 0 and abs(f[0]) <= 0.2 * abs(f[2]) + 1e-12
    assert f[1] == 0.0


def test_introducer_and_lumen_friction_oppose_the_shaft_motion():
    intro, lumen = Introducer(), Lumen(coulomb_n_per_m=1.0)
    t, r = intro.forces(Joints(10.0, 20.0, 0.0))
    assert t < -intro.coulomb_n * 0.99 and r < 0
    t2, _ = intro.forces(Joints(-10.0, 0.0, 0.0))
    assert t2 == pytest.approx(-t)
    t3, _ = lumen.forces(Joints(50.0, 0.0, 0.0), Joints(10.0, 0.0, 0.0))
    assert t3 == pytest.approx(-0.05, rel=0.01)  # 1 N/m over 50 mm inserted
    env = VesselEnvironment(knob=None)
    assert env.shaft_forces(Joints(0.0, 0.0, 0.0), Joints.ZERO).T_n == 0.0


def test_a_rod_pushed_into_the_wall_bends_at_its_buckling_load_instead_of_penetrating():
    """The free active section buckles at about pi^2 EI / (4 L^2) = 0.2 N: the wall force levels
    off there while the base keeps advancing, and the tip stays in front of the wall."""
    from sim.catheter.dynamics import CatheterDynamics
    from sim.catheter.kinematics import CatheterKinematics
    from sim.catheter.params import RodLoads

    kin = CatheterKinematics()
    model = CatheterDynamics(kin.params, dt=0.005, nodes=20)
    loads = RodLoads(gravity_m_s2=kin.frame.gravity_in_rod_frame(0.0))
    state = model.initial_state(loads)
    wall = VesselWall(stiffness_n_per_m=1000.0, friction_coefficient=0.0)
    z, forces = 0.0805, []
    for i in range(400):
        v = 0.005 if i < 300 else 0.0  # the base advances 7.5 mm at 5 mm/s, then holds
        z -= v * 0.005
        state, f = step_rod_in_vessel(model, state, loads, wall, z, -v)
        forces.append(f[2])
        assert np.all(np.isfinite(state.nodes))
    ei, length = kin.params.bending_stiffness_nm2, kin.params.length_m
    buckling = np.pi**2 * ei / (4 * length**2)
    assert -forces[-1] == pytest.approx(buckling, rel=0.3)
    assert state.tip_position[2] < z + 1e-3  # penetration below 1 mm: 1 N at 1000 N/m
    assert abs(state.tip_position[1]) > 0.01  # the section bent sideways (gravity chose the side)
    assert state.nodes[0, 2, 4] == pytest.approx(forces[-1], abs=0.02)  # the base carries the tip load


def test_substeps_keep_a_rod_at_rest_and_move_a_swinging_one_toward_the_finer_solution():
    """substep_rod_in_vessel carries the BDF-alpha history across the change of step: a rod in
    equilibrium stays exactly there (before and after the coarse stepping resumes), and a rod
    swinging under a sudden tendon pull lands nearer the all-fine solution than one coarse step."""
    from sim.catheter.dynamics import CatheterDynamics
    from sim.catheter.kinematics import CatheterKinematics
    from sim.catheter.params import RodLoads
    from sim.vessel import substep_rod_in_vessel

    kin = CatheterKinematics()
    coarse, fine = (CatheterDynamics(kin.params, dt=dt, nodes=20) for dt in (0.005, 0.005 / 4))
    wall, far = VesselWall(friction_coefficient=0.0), 1.0  # a wall the tip never reaches
    rest_loads = RodLoads(gravity_m_s2=kin.frame.gravity_in_rod_frame(0.0))
    pull = RodLoads(gravity_m_s2=rest_loads.gravity_m_s2, tendon_tension_n=kin.params.tension_for_tip_angle(0.5))

    rest = coarse.initial_state(pull)
    still, _, m = substep_rod_in_vessel(coarse, fine, rest, rest.aux, pull, wall, far, far, 0.0)
    assert m == 4 and still.time_s == pytest.approx(0.005)
    after, _ = step_rod_in_vessel(coarse, still, pull, wall, far, 0.0)
    assert np.abs(after.tip_position - rest.tip_position).max() < 1e-12

    state, before = coarse.initial_state(rest_loads), None
    for _ in range(4):
        before, (state, _) = state.aux, step_rod_in_vessel(coarse, state, pull, wall, far, 0.0)
    reference = fine.initial_state(rest_loads)
    for _ in range(20):
        reference, _ = step_rod_in_vessel(fine, reference, pull, wall, far, 0.0)
    sub, _, _ = substep_rod_in_vessel(coarse, fine, state, before, pull, wall, far, far, 0.0)
    one, _ = step_rod_in_vessel(coarse, state, pull, wall, far, 0.0)
    assert sub.time_s == pytest.approx(reference.time_s) == pytest.approx(one.time_s)
    error = lambda s: np.abs(s.tip_position - reference.tip_position).max()  # noqa: E731
    assert error(sub) < error(one)
    with pytest.raises(ValueError, match="substeps"):
        substep_rod_in_vessel(coarse, coarse, state, before, pull, wall, far, far, 0.0)
