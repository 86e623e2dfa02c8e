"""The grip-insert-release sequencer, driving the simulated board, checked against the plant's truth."""

import itertools

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from follower_site import sequencer as seq
from follower_site.drives import CART_T, HANDLER_B, HANDLER_R, HANDLER_T, INSERTION_LENGTH_MM, PAPER_STROKE_MM
from follower_site.mcu_sim import McuSim
from follower_site.mechanism_device import SIM_START, MechanismConfig, MechanismFollowerDevice
from telecath.core.joints import Joints

# Stated limits (docs/follower.md): the sequencer's fault tolerances, which fault-free runs stay under.
MAX_STRAIN_MM = seq.SequencerConfig().max_strain_mm  # buckling proxy: 0.3 mm
MAX_TWIST_DEG = seq.SequencerConfig().max_twist_deg  # torsion proxy: 2°
# A drive may overshoot a reference that stops at a limit by its tracking error (up to ~0.07 mm at a
# 250 Hz host tick, 0.02 mm at 1 kHz): far inside the 1.5-2 mm between the soft limits and the switches.
# A host stalled longer than the board's 5 ms extrapolation makes the board brake the last targets
# (handler and cart alike, so the shaft stays synchronized): from the speed limits that is up to
# 30²/2000 + 30 × 0.005 = 0.6 mm and 40²/3000 + 40 × 0.005 = 0.73°, still short of the switches.
OVERSHOOT = {"mm": 0.1, "deg": 0.2}
STALL_OVERSHOOT = {"mm": 0.65, "deg": 0.8}


def device(stroke_mm: float = PAPER_STROKE_MM) -> MechanismFollowerDevice:
    config = MechanismConfig(stroke_mm=stroke_mm)
    dev = MechanismFollowerDevice(config, McuSim(config.mcu_config(), initial=SIM_START))
    dev.home()
    return dev


class Run:
    """Drive a homed device with setpoints at host ticks; check the plant's truth at every tick."""

    def __init__(self, dev: MechanismFollowerDevice, check: bool = True):
        self.dev = dev
        self.mcu: McuSim = dev.mcu
        self.t = 0.0
        self.check = check
        self.phases: list[str] = [dev.state.phase.value]
        self.max_strain = 0.0
        self.max_twist = 0.0
        self.handler_moved_in_return = 0.0
        self._return_start: float | None = None
        cfg = dev.config
        self.safe = cfg.drives.array("safe_speed")
        lim = cfg.limits
        self.lower = np.array([lim.lower.T_mm, lim.lower.R_deg, lim.lower.B_deg, 0.0, lim.lower.R_deg])
        self.upper = np.array([lim.upper.T_mm, lim.upper.R_deg, lim.upper.B_deg, cfg.stroke_mm, lim.upper.R_deg])
        self.tol = self._tolerance(OVERSHOOT)
        self.stall_tol = self._tolerance(STALL_OVERSHOOT)
        self.last_stall = -1.0

    @staticmethod
    def _tolerance(t: dict) -> np.ndarray:
        return np.array([t["mm"], t["deg"], t["deg"], t["mm"], t["deg"]])

    def hold_for(self, duration: float, setpoint: Joints, tick: float = 0.001) -> None:
        end = self.t + duration
        while self.t < end - 1e-12:
            self.t += tick
            if tick > self.dev.seq_config.extrapolation_s:
                self.last_stall = self.t
            self.dev.servo_jp(setpoint)
            self.dev.update(self.t)
            self.dev.write(self.t)
            self._observe()

    def _observe(self) -> None:
        state, truth = self.dev.state, self.mcu.truth()
        phase = state.phase.value
        if not self.phases or self.phases[-1] != phase:
            self.phases.append(phase)
        self.max_strain = max(self.max_strain, abs(truth.strain_mm))
        self.max_twist = max(self.max_twist, abs(truth.twist_deg))
        if state.phase == seq.Phase.CART_RETURN:
            if self._return_start is None:
                self._return_start = truth.position[HANDLER_T]
            self.handler_moved_in_return = max(self.handler_moved_in_return,
                                               abs(truth.position[HANDLER_T] - self._return_start))
        else:
            self._return_start = None
        if not self.check:
            return
        assert any(truth.holding), f"both grippers open at t={self.t:.3f} in {phase}"
        assert abs(truth.strain_mm) < MAX_STRAIN_MM, (self.t, phase, truth.strain_mm)
        assert abs(truth.twist_deg) < MAX_TWIST_DEG, (self.t, phase, truth.twist_deg)
        tol = self.stall_tol if self.t - self.last_stall < 0.5 else self.tol  # until it has settled back
        assert np.all(truth.position >= self.lower - tol), (self.t, truth.position)
        assert np.all(truth.position <= self.upper + tol), (self.t, truth.position)
        assert np.all(np.abs(truth.velocity) <= self.safe + 1e-9), (self.t, truth.velocity)
        assert self.dev.faults() == [], (self.t, self.dev.faults())


# --------------------------------------------------------------------------- the state machine's shape
def test_transition_table_and_phase_specs_cover_every_phase():
    assert set(seq.TRANSITIONS) == set(seq.Phase) == set(seq.PHASES)
    for phase, targets in seq.TRANSITIONS.items():
        assert targets <= set(seq.Phase)
        if phase != seq.Phase.HOLD:
            assert seq.Phase.HOLD in targets, f"{phase} cannot fall to HOLD"
    # every phase that waits on hardware has a timeout that raises a fault
    cfg = seq.SequencerConfig()
    waiting = {seq.Phase.CART_CLOSING, seq.Phase.FORWARD_OPENING, seq.Phase.FORWARD_CLOSING, seq.Phase.CART_OPENING,
               seq.Phase.CART_RETURN}
    for phase in waiting:
        spec = seq.PHASES[phase]
        assert spec.timeout_fault is not None and spec.timeout(None, cfg) > 0, phase
    # the dwell phases (overlap, idle release) have a fixed duration
    for phase in (seq.Phase.HANDOVER_TO_CART, seq.Phase.HANDOVER_TO_FORWARD, seq.Phase.DRIVE):
        assert seq.PHASES[phase].timeout(None, cfg) > 0


@settings(max_examples=40, deadline=None)
@given(p=st.floats(-5, 5), v=st.floats(-30, 30), target=st.floats(-5, 5),
       ticks=st.lists(st.floats(0.0005, 0.06), min_size=1, max_size=12))
def test_steered_references_are_continuous_respect_their_limits_and_land_on_the_target(p, v, target, ticks):
    """Host ticks at any interval: each starts from where the board's extrapolation has the reference
    (position and velocity never step), keeps speed and acceleration within their limits, never
    passes a target it can stop on (also between ticks, braking after the window), and lands on it."""
    vmax, amax, ext = 30.0, 1000.0, 0.005
    axis = seq.steer(seq.Axis(p, v), target, vmax, amax, ext)
    can_stop = (target - p) * v <= 0 or v * v / (2 * amax) + abs(v) * ext <= abs(target - p)
    for k in range(2000):  # 10 mm at 60 ms ticks: 400
        dt = ticks[k % len(ticks)]
        if can_stop:
            for frac in (0.25, 0.5, 0.75):  # between ticks too
                between = seq.coast(axis, frac * dt, ext, amax)
                assert (between.p - target) * (p - target) >= -1e-9, (k, between, target)
        moved = seq.coast(axis, dt, ext, amax)
        nxt = seq.steer(moved, target, vmax, amax, ext)
        landed = nxt.p == target and nxt.v == 0.0 and nxt.a == 0.0
        assert (nxt.p, nxt.v) == (moved.p, moved.v) or (landed and abs(moved.p - target) <= seq.LAND_EPS
                                                        and abs(moved.v) <= seq.LAND_SPEED), (k, moved, nxt)
        assert abs(nxt.v) <= vmax + 1e-9 and abs(nxt.a) <= amax + 1e-9, (k, nxt)
        axis = nxt
        if landed:
            break
    assert axis.p == target and axis.v == 0.0, axis


# --------------------------------------------------------------------------- hand over hand
def test_paper_geometry_full_insertion_regrips_once_each_way():
    run = Run(device())
    run.hold_for(10.0, Joints(INSERTION_LENGTH_MM, 0, 0))
    dev = run.dev
    assert dev.measured_js().T_mm == pytest.approx(INSERTION_LENGTH_MM, abs=0.01)
    assert dev.state.strokes == 2 and dev.state.regrips == 1  # 102.8 mm stroke, then 12.2 mm
    assert run.phases[:10] == ["FORWARD_HOLD", "CART_CLOSING", "HANDOVER_TO_CART", "FORWARD_OPENING", "DRIVE",
                               "FORWARD_CLOSING", "HANDOVER_TO_FORWARD", "CART_OPENING", "CART_RETURN",
                               "FORWARD_HOLD"]
    assert run.handler_moved_in_return < 0.005  # the handler waits while the cart returns
    run.hold_for(10.0, Joints(0.0, 0, 0))  # retraction: the same, backwards
    assert dev.measured_js().T_mm == pytest.approx(0.0, abs=0.01)
    assert dev.state.strokes == 4 and dev.state.regrips == 2
    assert dev.state.phase == seq.Phase.FORWARD_HOLD


def test_shortened_stroke_regrips_hand_over_hand():
    run = Run(device(stroke_mm=10.0))
    run.hold_for(12.0, Joints(45.0, 90.0, 20.0))
    dev = run.dev
    assert dev.measured_js().T_mm == pytest.approx(45.0, abs=0.01)
    assert dev.state.strokes == 5 and dev.state.regrips == 4
    assert run.handler_moved_in_return < 0.005
    assert run.max_strain < 0.1 and run.max_twist < 0.1
    run.hold_for(12.0, Joints(20.0, -90.0, -20.0))
    assert dev.measured_js().T_mm == pytest.approx(20.0, abs=0.01)
    # the cart kept the 5 mm it had left (45 - 4 × 10), ran back 5, returned once, then 10, returned, 10
    assert dev.state.regrips == 6


def test_the_forward_gripper_takes_over_when_translation_stops():
    run = Run(device())
    run.hold_for(2.0, Joints(5.0, 0, 0))
    assert run.dev.state.phase == seq.Phase.FORWARD_HOLD
    assert run.dev.reading.grippers[0].value == "OPEN" and run.dev.reading.grippers[1].value == "CLOSED"
    # rotation and bending alone need no re-grip: the feeder's rotation follows the handler's
    run.hold_for(3.0, Joints(5.0, 60.0, -30.0))
    assert run.dev.state.strokes == 1
    assert run.dev.measured_js().R_deg == pytest.approx(60.0, abs=0.02)
    assert run.mcu.read().position[4] == pytest.approx(60.0, abs=0.02)


# --------------------------------------------------------------------------- property: random operators
segment = st.tuples(
    st.floats(0.02, 0.6),  # how long this setpoint is held (s)
    st.floats(-5.0, 160.0),  # T (clamped to the rail by the sequencer)
    st.floats(-200.0, 200.0),  # R
    st.floats(-70.0, 70.0),  # B
    st.sampled_from([0.001, 0.002, 0.004, 0.03]),  # host tick (s; 0.03: a stalled host): the board runs 1 kHz
)


@settings(max_examples=25, deadline=None)
@given(segments=st.lists(segment, min_size=1, max_size=8), stroke=st.sampled_from([6.0, 15.0, PAPER_STROKE_MM]))
def test_random_operators_never_buckle_twist_or_drop_the_shaft(segments, stroke):
    """At every tick: a gripper holds; strain, twist under the limits; joints in range; speeds safe."""
    run = Run(device(stroke))
    for duration, t, r, b, tick in segments:
        run.hold_for(duration, Joints(t, r, b), tick)
    run.hold_for(0.3, Joints.of(run.dev.setpoint_js().as_tuple()))


@settings(max_examples=15, deadline=None)
@given(segments=st.lists(st.tuples(st.floats(0.01, 0.3), st.floats(0.0, 40.0)), min_size=2, max_size=10))
# a regrip passes through FORWARD_HOLD for a tick after the cart's return; sampled there, T was 16 of 17
@example(segments=[(0.19921875, 1.0), (0.177734375, 1.0), (0.11328125, 17.0)])
def test_reversals_mid_stroke_keep_the_cart_synchronized(segments):
    """Back-and-forth translation (short stroke): the cart follows the handler both ways; at rest in
    FORWARD_HOLD (not passing through it between a cart return and the next grip) T is at the target."""
    run = Run(device(8.0))
    for duration, t in segments:
        run.hold_for(duration, Joints(t, 0.0, 0.0), 0.002)
    run.hold_for(2.0, Joints(segments[-1][1], 0.0, 0.0), 0.002)
    state = run.dev.state
    if state.phase == seq.Phase.FORWARD_HOLD and state.t - state.since >= 0.1:
        assert run.dev.measured_js().T_mm == pytest.approx(segments[-1][1], abs=0.02)


@pytest.mark.parametrize("tick_ms", [(4.0, 7.0)])
def test_a_host_ticking_late_and_irregularly_keeps_the_shaft_synchronized(tick_ms):
    """A loaded host ticks every 4-7 ms instead of 1 (seen on a 2-core box under CPU load, where the
    feeder desynced within half a second, 0.34-0.47 mm): the handler's fast stepper and the cart's slow
    N20 must not drift apart on the shaft while they insert together, hand over hand. Each tick plans
    on from the board's extrapolated targets, so no update steps their velocity (sequencer.steer)."""
    faults, worst, regrips = _sweep_hand_over_hand(lambda rng: rng.uniform(*tick_ms) * 1e-3, duration_s=5.0)
    assert faults == [] and worst < MAX_STRAIN_MM / 4, (faults, worst)
    assert regrips >= 2


def test_a_host_at_1_khz_keeps_the_shaft_synchronized_hand_over_hand():
    """The same operator at the nominal tick: the passing twin of the test above."""
    faults, worst, regrips = _sweep_hand_over_hand(lambda rng: 1e-3)
    assert faults == [] and worst < MAX_STRAIN_MM / 4, (faults, worst)
    assert regrips >= 2


# A host's ticks: runs at one interval (1-60 ms, jittered by up to ±50 %), each ended by a stall of up to 200 ms.
host_run = st.tuples(st.floats(0.001, 0.060), st.floats(0.0, 0.5), st.integers(1, 60), st.floats(0.0, 0.2))
SIMULATED_S = 1.6  # per example (the board's 1 kHz ticks are the cost), then 0.2 s back at 1 kHz


@settings(max_examples=8, deadline=None)
@given(runs=st.lists(host_run, min_size=1, max_size=8), period_s=st.floats(0.8, 3.0), seed=st.integers(0, 2**16))
def test_any_host_tick_sequence_keeps_the_shaft_synchronized(runs, period_s, seed):
    """Host ticks of any interval from 1 to 60 ms, irregular, with stalls up to 200 ms and returns to
    1 kHz: while an operator strokes back and forth faster than the speed limit (short stroke: coupled
    drives and re-grips), the shaft's true strain stays under a third of the 0.3 mm fault and the
    twist under a third of the 2 deg one, and the feeder reports no fault."""
    rng = np.random.default_rng(seed)
    dev = device(stroke_mm=12.0)
    start = dev.measured_js()
    w = 2 * np.pi / period_s
    ticks = []
    for interval, jitter, count, stall in runs:
        ticks += [interval * (1.0 + jitter * rng.uniform(-1, 1)) for _ in range(count)] + ([stall] if stall else [])
    ticks = [t for t in itertools.accumulate(ticks) if t < SIMULATED_S] or [0.001]
    ticks += [ticks[-1] + 0.001 * k for k in range(1, 201)]  # back at 1 kHz: it settles
    worst_strain, worst_twist = 0.0, 0.0
    for t in ticks:
        dev.update(t)
        dev.servo_jp(Joints(start.T_mm + 12.0 * (1 - np.cos(w * t)), start.R_deg + 60.0 * np.sin(w * t), 0.0))
        dev.write(t)
        truth = dev.mcu.truth()
        worst_strain, worst_twist = max(worst_strain, abs(truth.strain_mm)), max(worst_twist, abs(truth.twist_deg))
        assert dev.faults() == [], (t, dev.faults(), worst_strain)
    assert worst_strain < MAX_STRAIN_MM / 3 and worst_twist < MAX_TWIST_DEG / 3, (worst_strain, worst_twist)


def _sweep_hand_over_hand(tick, duration_s: float = 12.0) -> tuple[list[str], float, int]:
    """Drive the sweep (40 mm on a 15 mm stroke: coupled strokes and regrips) with host ticks of
    ``tick(rng)`` s; (the first faults, the worst shaft strain in mm, regrips)."""
    from sim.scripted import motion_by_name

    sweep = motion_by_name("sweep")
    dev = device(stroke_mm=15.0)
    start = dev.measured_js()
    rng = np.random.default_rng(7)
    t, worst = 0.0, 0.0
    while t < duration_s and not dev.faults():
        t += tick(rng)
        p, _ = sweep(t)
        dev.update(t)
        dev.servo_jp(Joints(start.T_mm + p.T_mm, start.R_deg + p.R_deg, start.B_deg + p.B_deg))
        dev.write(t)
        worst = max(worst, abs(dev.state.strain_mm))
    return dev.faults(), worst, dev.feeder_summary()["regrips"]


def test_pure_step_function_does_not_mutate_its_input():
    dev = device()
    state, reading = dev.state, dev.reading
    before = (state.phase, state.T, state.cart, state.grip_cmd)
    new, out = seq.step(state, reading, Joints(10.0, 0, 0), dev.seq_config)
    assert (state.phase, state.T, state.cart, state.grip_cmd) == before
    assert new.phase == seq.Phase.CART_CLOSING and out.cart_closed and out.forward_closed
    assert len(out.position) == 5 and out.position[CART_T] == state.cart.p
    assert out.position[HANDLER_R] == out.position[4]  # feeder rotation follows the handler's
    assert out.position[HANDLER_B] == state.B.p
