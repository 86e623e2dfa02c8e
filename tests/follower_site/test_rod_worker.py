"""The live rod model (follower_site/rod_worker.py): inline and worker-process stepping, the tip-map
fallback that status counts, and the mechanism's sensed loads through it."""

import time

import numpy as np
import pytest

from follower_site.rod_worker import (
    BLEND_S,
    SAMPLE_FIELDS,
    SOURCE_ROD_MODEL,
    SOURCE_TIP_MAP,
    Handover,
    InlineRod,
    RodLoadEstimate,
    RodWorkerProcess,
    _Sample,
)
from follower_site.vessel_device import live_catheter, vessel_environment, vessel_mechanism
from telecath.core.joints import Joints
from telecath.core.status import TipStatus


def test_inline_rod_steps_every_dt_of_the_callers_clock():
    env = vessel_environment(10.0, 1000.0)
    rod = InlineRod(env.wall)
    for i in range(21):
        rod.put(i * 1e-3, 0.0, 0.0, 0.0, 0.0)
    assert rod.steps == 5  # t = 0, 5, 10, 15, 20 ms
    sample = rod.latest()
    assert sample["sim_time_s"] == pytest.approx(0.025)
    assert sample.nodes_m().shape == (rod.nodes, 3)


def test_live_catheter_takes_the_rod_once_fresh_and_falls_back_to_the_tip_map_counted():
    catheter = live_catheter(vessel_environment(10.0, 1000.0), rod="inline")
    q = Joints(0.0, 0.0, 0.0)
    t = 0.0
    for i in range(150):  # fresh for RETURN_AFTER_S (100 ms) before the rod takes over
        t = i * 1e-3
        catheter.loads(t, q, Joints.ZERO)
    assert catheter.source == SOURCE_ROD_MODEL and 0.0 < catheter.handover.weight < 1.0  # fading in
    assert catheter.centerline_cm().shape == (catheter.node_count, 3)

    def fail(*args):
        raise RuntimeError("forced")

    catheter.rod.stepper.step = fail  # a rod that stopped converging
    for i in range(1, 11):
        catheter.loads(t + i * 1e-3, q, Joints.ZERO)
    assert catheter.source == SOURCE_TIP_MAP
    status = TipStatus(**catheter.status())
    assert status.fallbacks == 1 and status.fallback_ticks >= 1
    assert status.rod_error == "forced" and status.rod_weight < 1.0
    assert catheter.centerline_cm() is None


def test_handover_is_hysteretic_on_the_samples_age_and_ramps_the_weight():
    h = Handover(stale_after_s=0.04, fresh_below_s=0.02, return_after_s=0.1, blend_s=0.01)
    t, weights = 0.0, []

    def run(seconds, age):
        nonlocal t
        for _ in range(int(round(seconds * 1e3))):
            t += 1e-3
            weights.append(h.update(t, age))

    run(0.2, 0.01)
    assert h.live and h.weight == 1.0
    run(0.2, 0.035)  # between the limits: stays on the rod
    assert h.live and h.fallbacks == 0
    run(0.005, 0.05)  # too old: the tip map, counted once
    assert not h.live and h.fallbacks == 1
    run(0.2, 0.03)  # not fresh enough to return, however long
    assert not h.live and h.weight == 0.0
    run(0.05, 0.01)  # fresh, but not yet for return_after_s
    assert not h.live
    run(0.06, 0.01)
    assert h.live and h.fallbacks == 1
    steps = [abs(b - a) for a, b in zip(weights, weights[1:])]
    assert max(steps) <= 1e-3 / 0.01 + 1e-12  # never a step: 1 ms per 10 ms of blend


class _FakeRod:
    """A rod whose samples the test writes: base force, shaft T and age."""

    nodes = 2
    steps = 0

    def __init__(self):
        self.sample = None
        self.error = None
        self.seq = 0

    def emit(self, input_t, T_mm, force_n):
        self.seq += 1
        data = np.zeros(len(SAMPLE_FIELDS) + 3 * self.nodes)
        data[SAMPLE_FIELDS.index("seq")] = self.seq
        data[SAMPLE_FIELDS.index("input_t")] = input_t
        data[SAMPLE_FIELDS.index("T_mm")] = T_mm
        data[SAMPLE_FIELDS.index("base_force_axial_n")] = force_n
        data[SAMPLE_FIELDS.index("wall_fz_n")] = force_n
        data[SAMPLE_FIELDS.index("realtime_factor")] = 1.0
        self.sample = _Sample(data, self.nodes)

    def put(self, *args):
        pass

    def latest(self):
        return self.sample

    def close(self):
        pass


def test_the_sensed_force_never_steps_when_the_rod_goes_stale_and_comes_back():
    """The rod says -0.5 N, the rigid tip map (3 mm into a 1000 N/m wall) -3 N: a hand-over either way
    ramps the load over the blend time instead of jumping 2.5 N, and the rod's samples between are
    joined, not stepped; a short stall of the rod barely moves the load."""
    env = vessel_environment(7.0, 1000.0)
    catheter = live_catheter(env, rod="off")
    rod = catheter.rod = _FakeRod()
    q = Joints(10.0, 0.0, 0.0)
    forces, t = [], 0.0

    def run(seconds, sample_age=None):
        nonlocal t
        for _ in range(int(round(seconds * 1e3))):
            t += 1e-3
            if sample_age is not None and round(t * 1e3) % 5 == 0:
                rod.emit(t - sample_age, 10.0, -0.5)
            forces.append(catheter.loads(t, q, Joints.ZERO).T_n)

    run(0.03)  # no rod sample yet: the map
    map_force = forces[-1]
    assert map_force == pytest.approx(-3.0, abs=0.1)
    run(0.1 + BLEND_S + 0.05, sample_age=0.008)
    assert catheter.source == SOURCE_ROD_MODEL and forces[-1] == pytest.approx(-0.5, abs=0.01)
    run(0.08)  # a stall of 80 ms: the map takes over, counted, but the load has moved little
    assert catheter.source == SOURCE_TIP_MAP and catheter.fallbacks == 1
    assert abs(forces[-1] - (-0.5)) < 2.5 * 0.05 / BLEND_S + 0.01
    run(BLEND_S + 0.05)  # the worker stays stalled: all the way to the map
    assert forces[-1] == pytest.approx(map_force, abs=1e-6)
    run(0.1 + BLEND_S + 0.05, sample_age=0.008)
    assert catheter.source == SOURCE_ROD_MODEL and catheter.fallbacks == 1
    steps = np.abs(np.diff(forces))
    assert steps.max() < 2.5 * 1e-3 / BLEND_S * 1.05  # at most the blend's ramp of the 2.5 N difference


def test_rod_load_estimate_follows_the_shaft_between_samples():
    """In contact (1 N/mm from the samples) the estimate moves with the shaft since the sample instead
    of holding the sample's force until the next one."""
    est = RodLoadEstimate(max_stiffness_n_per_mm=2.0)
    rod = _FakeRod()
    for i, T in enumerate((1.0, 1.1, 1.2, 1.3)):
        rod.emit(i * 0.005, T, -1.0 * (T - 1.0))
        est.add(rod.sample, i * 0.005 + 0.008)
    assert -1.0 < est.slope < -0.8  # the secant, low-passed
    force_now, _ = est.loads(0.03, 1.35)  # long after the last sample, the shaft 0.05 mm further
    assert force_now == pytest.approx(-0.3 + est.slope * 0.05)
    rod.emit(0.02, 1.4, 10.0)  # an outlier's secant is bounded by the wall's stiffness (force >= 0: no pull)
    est.add(rod.sample, 0.03)
    assert -2.0 <= est.slope <= 0.0
    rod.emit(0.025, 1.4, -0.4)
    est.add(rod.sample, 0.04)
    est.add(rod.sample, 0.05)  # (the same sample again: both joined estimates are this one)
    assert est.loads(0.06, 0.0)[0] == 0.0  # drawn 1.4 mm back, off the wall: no pull


def _push_into_friction(solver):
    from follower_site.rod_worker import RodStepper

    stepper = RodStepper(vessel_environment(0.3, 1000.0, friction=0.1).wall, solver=solver)
    out = np.zeros(stepper.sample_size)
    forces = []
    for i in range(22):
        stepper.step(out, 0.1 * (i + 1), 0.0, 0.0, 20.0)  # 20 mm/s into the wall at 0.3 mm
        forces.append(out[SAMPLE_FIELDS.index("base_force_axial_n")])
    return stepper, out, np.array(forces)


def test_a_step_the_shooting_cannot_take_at_dt_under_wall_friction_converges_in_substeps():
    """With wall friction the tip sticks against the wall (about 1.6 N) and slips in bursts faster
    than one 5 ms step: single shooting does not converge at dt there, but does in substeps, and the
    rod goes on at dt afterwards. (Pushing on, it snaps through to the buckling load: the benchmark
    benchmarks/rod_worker.py runs that, 80 steps.)"""
    stepper, out, forces = _push_into_friction("single")
    assert stepper.substeps >= 1 and stepper.failures == 0
    assert out[SAMPLE_FIELDS.index("substeps")] == stepper.substeps
    assert -2.0 < forces.min() < -1.2  # stuck on the wall's friction, not penetrating
    assert np.all(np.isfinite(out))


def test_multiple_shooting_takes_the_stuck_tip_at_dt():
    """The default solver (multiple shooting, every node an unknown) converges at dt where single
    shooting needed substeps, to the same stuck force within the substeps' time-discretization error."""
    stepper, out, forces = _push_into_friction(None)
    assert stepper.substeps == 0 and stepper.failures == 0
    _single, _out, single_forces = _push_into_friction("single")
    assert np.abs(forces - single_forces).max() < 0.02  # N, of about 1.7 N
    assert np.all(np.isfinite(out))


def test_the_mechanism_senses_the_wall_through_its_load_cell():
    """Tip map only (fast): the handler driven 2 mm past the wall reads about -2 N on the load cell."""
    device = vessel_mechanism(live_catheter(vessel_environment(3.0, 1000.0), rod="off"))
    t = 0.0
    for target in [i * 0.02 for i in range(251)] + [5.0] * 1500:
        t += 1e-3
        device.update(t)
        device.servo_jp(Joints(target, 0.0, 0.0))
        device.write(t)
    assert device.measured_js().T_mm == pytest.approx(5.0, abs=0.05)
    assert device.true_jf().T_n == pytest.approx(-2.0, abs=0.1)
    assert device.measured_jf().T_n == pytest.approx(device.true_jf().T_n, abs=0.02)
    assert min(device.force_jump_bounds()) >= 0


def test_worker_process_steps_in_real_time_without_the_caller_waiting():
    env = vessel_environment(10.0, 1000.0)
    worker = RodWorkerProcess(env.wall)
    try:
        start = time.monotonic()
        worst_call = 0.0
        sample = None
        while time.monotonic() - start < 30.0:
            t0 = time.perf_counter()
            worker.put(time.monotonic(), 0.0, 0.0, 10.0, 0.0)
            sample = worker.latest()
            worst_call = max(worst_call, time.perf_counter() - t0)
            if sample is not None and sample["sim_time_s"] >= 0.5:
                break
            time.sleep(0.001)
        assert sample is not None and sample["sim_time_s"] >= 0.5, "the worker produced no samples in 30 s"
        assert worker.error is None
        assert sample["realtime_factor"] > 0  # its own figure; the rate under load belongs in benchmarks/
        assert sample["tip_angle_deg"] == 10.0
        assert worst_call < 0.05  # put/latest copy a few hundred numbers: they never wait for the worker
    finally:
        worker.close()


def test_a_shaft_play_with_the_vessel_is_a_one_line_error():
    from follower_site.vessel_device import check_rigid_shaft
    from telecath.core.errors import UserError

    check_rigid_shaft(None, None)
    check_rigid_shaft("0", "0.0")
    with pytest.raises(UserError, match=r"^--shaft-play-t 6: --wall vessel runs a rigid shaft"):
        check_rigid_shaft("6", None)
    with pytest.raises(UserError, match=r"^--shaft-play-r 14:"):
        check_rigid_shaft("0", "14")
    with pytest.raises(UserError, match="--shaft-play-t"):
        check_rigid_shaft("lots", None)


def test_the_stepper_reports_the_tip_pose_of_the_kinematics():
    """The stepper keeps the frame's base rotation for the last roll; its pose is pose_from_rod's."""
    from follower_site.rod_worker import RodStepper
    from sim.catheter.kinematics import pose_from_rod

    stepper = RodStepper(vessel_environment(50.0, 1000.0).wall)
    out = np.zeros(stepper.sample_size)
    for T, R, angle in ((1.0, 30.0, 10.0), (1.5, 30.0, 12.0), (2.0, -70.0, 12.0)):
        stepper.step(out, T, R, angle, 0.0)
        pose = pose_from_rod(stepper.kinematics.frame, T, R, stepper._state.tip_position, stepper._state.tip_rotation)
        i = SAMPLE_FIELDS.index
        np.testing.assert_allclose(out[i("tip_x_cm"):i("tip_z_cm") + 1], pose.position_cm, atol=1e-12)
        np.testing.assert_allclose(out[i("dir_x"):i("dir_z") + 1], pose.direction, atol=1e-12)
        gravity = stepper.kinematics.frame.gravity_in_rod_frame(R)
        np.testing.assert_allclose(stepper._loads(R, angle).gravity_m_s2, gravity, atol=1e-12)
