"""The closed-loop tip controller against a plant it was not tuned to: inverse compensation, convergence
with +-30 % knob/hysteresis/shaft-play mismatch, tracker dropouts (fallback, then lost), and a
hypothesis property that its commands never leave the joint range or exceed the speed limits."""

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from follower_site.tip_control import (CLOSED, FALLBACK, LOST, TipControlConfig, TipController, TipModel,
                                       _play_inverse)
from master_site.mapping import TipSpace
from sim.catheter import transmission as tr
from sim.catheter.knob import DEFAULT_KNOB, knob_step
from sim.tip_map_data import load_default_tip_map
from sim.tracker import SimulatedTracker, TrackerConfig
from telecath.core.joints import JointLimits, Joints

RATE_HZ = 250.0
LIMITS = JointLimits()


@pytest.fixture(scope="module")
def maps():
    bare, _ = load_default_tip_map(marker_g=0.0)
    marker, _ = load_default_tip_map(marker_g=2.0)
    return bare, marker


def scaled_model(tip_map, scale: float) -> TipModel:
    """The controller's model with dead zone, hysteresis weights and shaft play scaled by ``scale``."""
    knob = replace(DEFAULT_KNOB, dead_zone_deg=DEFAULT_KNOB.dead_zone_deg * scale,
                   play_weights=tuple(w * scale for w in DEFAULT_KNOB.play_weights))
    return TipModel.of(tip_map, knob, tr.TransmissionParams.of(6.0 * scale, 14.0 * scale))


class Plant:
    """The simulated catheter (marker map, shipped knob, 6 mm / 14 deg play) behind joints that follow the
    command at the speed limits: what the follower's lag device and catheter model do."""

    def __init__(self, tip_map, start: Joints = Joints.ZERO, lag_s: float = 0.0):
        self.map, self.q, self.lag_s = tip_map, start, lag_s
        self._lagged = start  # with lag_s > 0 the joints trail the speed-limited command by a first-order lag
        self.knob_state = DEFAULT_KNOB.initial_state()
        self.params = tr.TransmissionParams.of(6.0, 14.0)
        self.tr_state = tr.initial_state(self.params, start.T_mm, start.R_deg)
        self.tip = self._tip()

    def _tip(self) -> np.ndarray:
        t, r, self.tr_state = tr.transmission_step(self.params, self.tr_state, self.q.T_mm, self.q.R_deg)
        theta, self.knob_state = knob_step(DEFAULT_KNOB, self.knob_state, self.q.B_deg)
        return self.map.tip_at(t, r, theta)[0]

    def servo(self, command: Joints, dt: float) -> None:
        v = LIMITS.max_speed.as_tuple()
        moved = Joints.of(a + max(-s * dt, min(s * dt, c - a)) for a, c, s in zip(self._lagged.as_tuple(),
                                                                                 command.as_tuple(), v))
        self._lagged = moved
        if self.lag_s > 0:
            k = 1.0 - np.exp(-dt / self.lag_s)
            moved = Joints.of(a + k * (b - a) for a, b in zip(self.q.as_tuple(), moved.as_tuple()))
        self.q = moved
        self.tip = self._tip()


def run(controller: TipController, plant: Plant, setpoints, tracker: SimulatedTracker | None, seconds: float):
    """Drive a static or moving setpoint (a function of t); returns the tip error (cm) per tick and states."""
    space = TipSpace.of(plant.map.kinematics)
    dt = 1.0 / RATE_HZ
    controller.reset(plant.q)
    errors, states = [], []
    for k in range(int(seconds * RATE_HZ)):
        now = k * dt
        samples = tracker.poll(now) if tracker is not None else ()
        controller.observe(now, plant.q, samples)
        setpoint = setpoints(now)
        target = space.tip_target(setpoint)
        out = controller.step(now, plant.q, target, setpoint)
        plant.servo(out.command, dt)
        if tracker is not None:
            tracker.observe(now + dt, plant.tip)
        errors.append(float(np.linalg.norm(plant.tip - np.asarray(target))))
        states.append(out.state)
    return np.array(errors), states


def start_pose(plant: Plant, controller: TipController, pose: Joints) -> None:
    """Walk plant and controller to ``pose`` open loop (so the hysteresis has a history)."""
    for k in range(int(4 * RATE_HZ)):
        plant.servo(pose, 1 / RATE_HZ)
        controller.observe(k / RATE_HZ - 10.0, plant.q)


def test_the_play_inverse_reaches_the_shaft_position_with_the_least_motion():
    params = tr.TransmissionParams.of(6.0, 14.0, n=3)
    state = tr.initial_state(params, 10.0, 0.0)
    for y in (8.0, 10.0, 12.5):
        x = _play_inverse(params.translation.half_widths, state[0], y, previous=10.0)
        out, _, _ = tr.transmission_step(params, state, x, 0.0)
        assert out == pytest.approx(y, abs=1e-6)
    # inside the backlash band of a single operator nothing needs to move
    one = tr.TransmissionParams.of(6.0, 14.0)
    assert _play_inverse(one.translation.half_widths, np.array([10.0]), 10.0, previous=12.0) == 12.0
    assert _play_inverse(one.translation.half_widths, np.array([10.0]), 11.0, previous=12.0) == pytest.approx(14.0)


def test_the_knob_inverse_undoes_dead_zone_and_hysteresis_from_the_current_state(maps):
    controller = TipController(TipModel.of(maps[0], DEFAULT_KNOB, tr.TransmissionParams.of(0, 0)), LIMITS)
    for b in (0.0, 25.0, 10.0, -20.0, 5.0):  # a history with reversals
        controller.observe(0.0, Joints(0.0, 0.0, b))
    for theta in (60.0, 3.0, -0.5, -70.0):
        knob = controller.knob_for_tip(theta)
        got, _ = knob_step(DEFAULT_KNOB, controller._knob_state.copy(), knob)
        assert got == pytest.approx(theta, abs=1e-3)


@pytest.mark.parametrize("scale, bound_cm", [(0.7, 0.1), (1.0, 0.1), (1.3, 0.25)])
def test_it_reaches_a_tip_target_on_a_plant_it_was_not_tuned_to(maps, scale, bound_cm):
    """+-30 % dead zone, hysteresis and shaft play in the model, the 2 g marker unknown to it. A model
    with 30 % more play than the plant over-compensates the backlash and settles into a small limit
    cycle (1.4-2 mm, docs/closed_loop.md): still less than half the open-loop error."""
    bare, marker = maps
    plant = Plant(marker)
    controller = TipController(scaled_model(bare, scale), LIMITS)
    start_pose(plant, controller, Joints(55.0, 0.0, 25.0))
    tracker = SimulatedTracker(TrackerConfig(rate_hz=40.0, latency_s=0.02, noise_mm=0.5, seed=2))
    errors, states = run(controller, plant, lambda t: Joints(55.0, 40.0, 20.0), tracker, 6.0)
    open_loop = plant_open_loop_error(marker, Joints(55.0, 40.0, 20.0))
    assert open_loop > 0.4  # the open-loop error this fixes (cm)
    assert np.mean(errors[-250:]) < bound_cm  # at rest, tracker noise of 0.5 mm per axis
    assert states[-1] == CLOSED


def plant_open_loop_error(tip_map, pose: Joints) -> float:
    plant = Plant(tip_map)
    for _ in range(int(6 * RATE_HZ)):
        plant.servo(pose, 1 / RATE_HZ)
    return float(np.linalg.norm(plant.tip - np.asarray(TipSpace.of(tip_map.kinematics).tip_target(pose))))


def test_a_moving_target_is_tracked_through_reversals_with_mismatched_play(maps):
    bare, marker = maps
    plant = Plant(marker)
    controller = TipController(scaled_model(bare, 1.3), LIMITS)
    start_pose(plant, controller, Joints(55.0, 0.0, 25.0))
    tracker = SimulatedTracker(TrackerConfig(seed=4))

    def roll_and_back(t):  # R 0 -> 60 -> 0 at 20 deg/s (half the speed limit), twice
        phase = (t % 6.0) / 3.0
        return Joints(55.0, 60.0 * (phase if phase <= 1 else 2 - phase), 25.0)

    errors, _ = run(controller, plant, roll_and_back, tracker, 12.0)
    assert np.mean(errors[int(2 * RATE_HZ):]) < 0.2  # 2 mm including the reversals (open loop: ~8 mm)


def test_a_straight_catheter_keeps_the_operators_roll_and_a_bend_from_it_is_tracked_at_once(maps):
    """Straight, roll hardly moves the tip: correcting the marker's sag by rolling 90 deg would leave a roll
    that the next bend has to undo at the speed limit (a 2 cm excursion). The roll stays near the operator's
    (within roll_deviation_per_tip_deg x the tip angle), and the bend that follows is tracked."""
    bare, marker = maps
    plant = Plant(marker)
    controller = TipController(scaled_model(bare, 1.0), LIMITS)
    start_pose(plant, controller, Joints(55.0, 0.0, 0.0))
    tracker = SimulatedTracker(TrackerConfig(seed=3))

    def straight_then_bend(t):  # 1.5 s straight, then B 0 -> 25 at 25 deg/s
        return Joints(55.0, 0.0, min(max(t - 1.5, 0.0) * 25.0, 25.0))

    errors, _ = run(controller, plant, straight_then_bend, tracker, 3.0)
    assert abs(plant.q.R_deg) < 40.0  # roll 30 deg at most, plus the 14 deg shaft play it takes up
    assert np.mean(errors[int(2.0 * RATE_HZ):]) < 0.25  # the bend right after straight: 2.5 mm (was 1-2 cm)


def test_velocity_feed_forward_takes_up_the_drives_lag_on_a_moving_target(maps):
    """Joints that trail the command by 30 ms (a lag drive): with the default lead (15 ms: the loop's own
    correction takes up part of a lag) the tip trails a roll at 20 deg/s less than without (side by side,
    same plant, tracker and seed; 0.1 mm tracker noise, so that the lag is not lost in it)."""
    bare, marker = maps

    def roll(t):
        return Joints(55.0, 20.0 * t, 25.0)

    means = {}
    for lead in (0.0, TipControlConfig().lead_s):
        plant = Plant(marker, lag_s=0.03)
        controller = TipController(scaled_model(bare, 1.0), LIMITS, TipControlConfig(lead_s=lead))
        start_pose(plant, controller, Joints(55.0, 0.0, 25.0))
        errors, _ = run(controller, plant, roll, SimulatedTracker(TrackerConfig(seed=5, noise_mm=0.1)), 3.0)
        means[lead] = float(np.mean(errors[int(1.0 * RATE_HZ):]))
    assert means[TipControlConfig().lead_s] < 0.85 * means[0.0], means


def test_the_command_stays_inside_the_feeders_reach_unless_the_operator_leaves_it(maps):
    """Past the feeder's stroke the grip-insert-release mechanism regrips (T stalls for seconds): the
    controller's play compensation must not take the handler there on its own."""
    bare, marker = maps
    plant = Plant(marker)
    controller = TipController(scaled_model(bare, 1.0), LIMITS, TipControlConfig(feeder_reach_mm=60.0))
    start_pose(plant, controller, Joints(50.0, 0.0, 25.0))
    tracker = SimulatedTracker(TrackerConfig(seed=6))
    _, _ = run(controller, plant, lambda t: Joints(59.5 if t < 1.0 else 65.0, 0.0, 25.0), tracker, 2.0)
    assert plant.q.T_mm > 62.0  # the operator went past it: so may the command
    plant2 = Plant(marker)
    controller2 = TipController(scaled_model(bare, 1.0), LIMITS, TipControlConfig(feeder_reach_mm=60.0))
    start_pose(plant2, controller2, Joints(50.0, 0.0, 25.0))
    peak = []
    for k in range(int(1.5 * RATE_HZ)):
        now = k / RATE_HZ
        controller2.observe(now, plant2.q, tracker.poll(now))
        setpoint = Joints(59.5, 0.0, 25.0)
        out = controller2.step(now, plant2.q, TipSpace.of(marker.kinematics).tip_target(setpoint), setpoint)
        plant2.servo(out.command, 1 / RATE_HZ)
        tracker.observe(now + 1 / RATE_HZ, plant2.tip)
        peak.append(out.command.T_mm)
    assert max(peak) <= 60.0 + 1e-9  # without the reach: 59.5 + 3 mm of play + the correction


def test_without_the_tracker_it_falls_back_to_open_loop_then_reports_lost(maps):
    bare, marker = maps
    plant = Plant(marker)
    config = TipControlConfig(tracker_timeout_s=0.15, fallback_hold_s=1.0)
    controller = TipController(scaled_model(bare, 1.0), LIMITS, config)
    start_pose(plant, controller, Joints(55.0, 0.0, 25.0))
    tracker = SimulatedTracker(TrackerConfig(seed=1, outages=((2.0, 4.0),)))
    errors, states = run(controller, plant, lambda t: Joints(55.0, 20.0, 25.0), tracker, 5.0)
    at = {t: states[int(t * RATE_HZ)] for t in (1.9, 2.5, 3.4, 4.5)}
    assert at == {1.9: CLOSED, 2.5: FALLBACK, 3.4: LOST, 4.5: CLOSED}
    assert np.mean(errors[int(2.5 * RATE_HZ):int(3 * RATE_HZ)]) < 0.15  # the last error estimate still holds


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(targets=st.lists(st.tuples(st.floats(-20, 170), st.floats(-800, 800), st.floats(-70, 70)), min_size=1,
                        max_size=4),
       noise=st.floats(0.0, 5.0), dropout=st.floats(0.0, 0.9), seed=st.integers(0, 1000))
def test_commands_never_leave_the_joint_range_or_exceed_the_speed_limits(maps, targets, noise, dropout, seed):
    """Any setpoints (in range or not), any tracker noise and dropout: the command stays in range and moves
    at most speed_fraction x the speed limit per tick."""
    bare, marker = maps
    config = TipControlConfig()
    controller = TipController(scaled_model(bare, 1.0), LIMITS, config)
    tracker = SimulatedTracker(TrackerConfig(noise_mm=noise, dropout=dropout, seed=seed))
    plant = Plant(marker)
    space = TipSpace.of(marker.kinematics)
    dt = 1.0 / RATE_HZ
    previous = plant.q
    controller.reset(plant.q)
    vmax = np.array(LIMITS.max_speed.as_tuple()) * config.speed_fraction * dt + 1e-9
    for k in range(len(targets) * 40):
        now = k * dt
        controller.observe(now, plant.q, tracker.poll(now))
        setpoint = Joints.of(targets[k // 40])
        out = controller.step(now, plant.q, space.tip_target(setpoint), setpoint)
        q = np.array(out.command.as_tuple())
        assert LIMITS.position_violation(out.command) is None
        if k > 0:
            assert np.all(np.abs(q - np.array(previous.as_tuple())) <= vmax)
        previous = out.command
        plant.servo(out.command, dt)
        tracker.observe(now + dt, plant.tip)
