"""The grip-insert-release sequencer (paper: Feeder Mechanism). Pure: state in, state out.

Teleoperation setpoints reach the drives only through here. Two grippers hold the shaft in
turn with a slight overlap, so one always holds it:

* the **cart gripper** holds only while the cart moves with the handler (translation
  synchronized: both follow one reference, the cart offset by where it gripped);
* the **forward gripper** holds at all other times (the handler's translation then waits);
* the feeder's rotation follows the handler's rotation in every phase (one shared reference).

When the requested travel exceeds what is left of the cart's stroke, the sequencer re-grips
hand over hand: forward grips, cart releases and returns to the far end of its stroke while the
handler waits, cart grips again, forward releases, and the drive goes on. Retraction is the
same, backwards.

Every tick, in every phase but HOLD, one check runs first: a limit switch, a handler–feeder
translation desync (the shaft's compression/stretch between the handler and the gripping
point, from the encoders) or rotation desync beyond tolerance, or a waiting phase past its
timeout (a gripper that did not confirm, a cart that did not return) sends the sequencer to
HOLD with the forward gripper closed, and latches the fault. Only :func:`resume` leaves HOLD.

Phases are an Enum, allowed moves a transition table, and each phase has enter / run / exit
functions and a timeout (see ``PHASES``). Times are passed in (the reading's ``t``); nothing
here touches a clock, a device or the network.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from dataclasses import dataclass

import msgspec

from follower_site.device import SWITCHES, GripState, McuReading
from follower_site.drives import CART_T, FEEDER_R, HANDLER_B, HANDLER_R, HANDLER_T, PAPER_STROKE_MM
from telecath.core.joints import JointLimits, Joints

CART, FORWARD = 0, 1
_replace = msgspec.structs.replace


class Phase(str, enum.Enum):
    FORWARD_HOLD = "FORWARD_HOLD"  # rest: forward holds, cart open, handler translation still
    CART_CLOSING = "CART_CLOSING"  # waiting for the cart gripper to confirm closed
    HANDOVER_TO_CART = "HANDOVER_TO_CART"  # both hold for the overlap time
    FORWARD_OPENING = "FORWARD_OPENING"  # waiting for the forward gripper to confirm open
    DRIVE = "DRIVE"  # cart holds and moves with the handler
    FORWARD_CLOSING = "FORWARD_CLOSING"  # translation still, waiting for the forward gripper to close
    HANDOVER_TO_FORWARD = "HANDOVER_TO_FORWARD"  # both hold for the overlap time
    CART_OPENING = "CART_OPENING"  # waiting for the cart gripper to confirm open
    CART_RETURN = "CART_RETURN"  # cart runs back to the far end of its stroke; the handler waits
    HOLD = "HOLD"  # stopped, forward commanded closed; faults latched; only resume() leaves


TRANSITIONS: dict[Phase, frozenset[Phase]] = {
    Phase.FORWARD_HOLD: frozenset({Phase.CART_CLOSING, Phase.CART_RETURN, Phase.HOLD}),
    Phase.CART_CLOSING: frozenset({Phase.HANDOVER_TO_CART, Phase.HOLD}),
    Phase.HANDOVER_TO_CART: frozenset({Phase.FORWARD_OPENING, Phase.HOLD}),
    Phase.FORWARD_OPENING: frozenset({Phase.DRIVE, Phase.HOLD}),
    Phase.DRIVE: frozenset({Phase.FORWARD_CLOSING, Phase.HOLD}),
    Phase.FORWARD_CLOSING: frozenset({Phase.HANDOVER_TO_FORWARD, Phase.HOLD}),
    Phase.HANDOVER_TO_FORWARD: frozenset({Phase.CART_OPENING, Phase.HOLD}),
    Phase.CART_OPENING: frozenset({Phase.FORWARD_HOLD, Phase.CART_RETURN, Phase.HOLD}),
    Phase.CART_RETURN: frozenset({Phase.FORWARD_HOLD, Phase.HOLD}),
    Phase.HOLD: frozenset({Phase.FORWARD_CLOSING}),
}


@dataclass(frozen=True)
class SequencerConfig:
    """Sequencing parameters (mm, deg, s). ``limits.max_speed`` bounds the operator references."""

    stroke_mm: float = PAPER_STROKE_MM
    limits: JointLimits = JointLimits()
    max_accel: Joints = Joints(1000.0, 1500.0, 2000.0)  # reference accelerations (mm/s², deg/s², deg/s²)
    extrapolation_s: float = 0.005  # the board's extrapolation before it brakes a stale target (McuConfig)
    hold_decel_factor: float = 2.0  # HOLD brakes this much harder (the drives can: stepper 2000 mm/s², N20s more)
    cart_return_speed: float = 40.0  # mm/s, within the cart's safe range
    cart_accel: float = 1000.0  # mm/s²
    overlap_s: float = 0.05  # both grippers hold this long at every handover
    gripper_timeout_s: float = 0.5  # a gripper must confirm within this (SG90 closes in 0.15 s)
    return_timeout_margin_s: float = 1.0  # on top of the cart return's planned duration
    idle_release_s: float = 0.5  # translation still this long in DRIVE: the forward gripper takes over
    deadband_mm: float = 0.02  # a translation request smaller than this is no request
    min_drive_mm: float = 1.0  # with less room than this (and than requested), return the cart first
    max_strain_mm: float = 0.3  # shaft compression/stretch, handler to gripping point: fault beyond
    max_twist_deg: float = 2.0  # handler − feeder rotation: fault beyond

    def __post_init__(self):
        for name in ("stroke_mm", "cart_return_speed", "cart_accel", "overlap_s", "gripper_timeout_s",
                     "idle_release_s", "deadband_mm", "min_drive_mm", "max_strain_mm", "max_twist_deg",
                     "hold_decel_factor"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"sequencer: {name} must be a positive number, got {value!r}")
        if not all(a > 0 for a in self.max_accel.as_tuple()):
            raise ValueError(f"sequencer: max_accel must be positive per DOF, got {self.max_accel}")


class Axis(msgspec.Struct, frozen=True):
    """A reference at a tick: position and velocity then, and the acceleration held from then on (the
    board extrapolates with it until the next tick, for at most its window: see ``coast``)."""

    p: float = 0.0
    v: float = 0.0
    a: float = 0.0


class SequencerState(msgspec.Struct, frozen=True):
    """Everything the sequencer remembers between ticks (a msgspec Struct: cheap to copy and to log)."""

    phase: Phase
    since: float  # time the phase was entered
    t: float  # time of the last step
    T: Axis  # handler translation reference (mm)
    R: Axis  # rotation reference, handler and feeder (deg)
    B: Axis  # bending-knob reference (deg)
    cart: Axis  # cart reference (mm, 0 = rear end of its stroke)
    grip_cmd: tuple[bool, bool] = (False, True)  # (cart, forward) commanded closed
    coupled: bool = False  # the cart reference follows T (cart gripper drives the shaft)
    couple_T0: float = 0.0
    couple_cart0: float = 0.0
    direction: int = 0  # of the translation waiting for a re-grip: +1 insert, -1 retract
    return_to: float = 0.0  # CART_RETURN goal
    still_since: float | None = None  # DRIVE: translation still (at its goal, the goal not moving) since
    still_goal: float = 0.0  # the goal when it became still
    anchors: tuple[float | None, float | None, float | None] = (None, None, None)  # fwd h; cart h; cart c
    both_anchor_c: float | None = None  # cart position when both grippers started holding
    faults: tuple[str, ...] = ()
    hold_reason: str | None = None
    strokes: int = 0  # cart drive strokes (DRIVE phases entered)
    regrips: int = 0  # hand-over-hand cart returns
    strain_mm: float = 0.0  # latest shaft strain estimate (+ stretch, − compression)
    twist_deg: float = 0.0  # latest handler − feeder rotation


class SequencerOutput(msgspec.Struct, frozen=True):
    """Drive targets (DRIVE_KEYS order) with feed-forward, and the gripper commands."""

    position: tuple[float, float, float, float, float]
    velocity: tuple[float, float, float, float, float]
    accel: tuple[float, float, float, float, float]
    cart_closed: bool
    forward_closed: bool


# --------------------------------------------------------------------------- reference generation
# A reference is C1 by construction: each tick starts from where the board's extrapolation has the
# target (``coast``: position and velocity), and only chooses the acceleration the board holds from
# now on. The host and the board therefore never disagree about position or velocity, and every drive
# follows the same continuous reference with its feed-forward (v + tau * a), whatever its lag.
LAND_EPS = 1e-9  # mm or deg: this close to the target, with no speed to speak of, the reference is on it
LAND_SPEED = 1e-6  # mm/s or deg/s


def steer(axis: Axis, target: float, vmax: float, amax: float, horizon: float) -> Axis:
    """``axis`` (position and velocity now) with the acceleration to hold from now towards ``target``.

    The board holds that acceleration until the next tick or for ``horizon`` s (its extrapolation
    window), then brakes at ``amax``. It is chosen so that after ``horizon`` s the reference is on the
    braking curve (never above it: it can always stop on the target) and under ``vmax``; close to the
    target, the constant deceleration that comes to rest exactly on it. A continuous function of the
    state: no chatter between ticks, whatever their interval.
    """
    p, v = axis.p, axis.v
    e = target - p
    if abs(e) <= LAND_EPS and abs(v) <= LAND_SPEED:
        return Axis(target, 0.0, 0.0)
    sign = math.copysign(1.0, e) if e != 0.0 else -math.copysign(1.0, v)
    d, u = sign * e, sign * v  # distance to go (>= 0), speed towards the target
    if u > 0.0 and 2.0 * d <= u * horizon:  # it can come to rest on the target within the horizon
        alpha = -u * u / (2.0 * d) if d > 0.0 else -amax
    else:  # the speed x after the horizon on the braking curve: x^2 = 2 amax (d - horizon (u + x) / 2)
        c = amax * horizon
        x = 0.5 * (math.sqrt(c * c + 4.0 * amax * (2.0 * d - horizon * u)) - c)
        alpha = (min(x, vmax) - u) / horizon
    return Axis(p, v, sign * min(max(alpha, -amax), amax))


def stopping_point(axis: Axis, amax: float) -> float:
    """Where the reference comes to rest braking at ``amax`` from now on."""
    return axis.p + axis.v * abs(axis.v) / (2.0 * amax)


def coast(axis: Axis, tau: float, extrapolation_s: float, decel: float) -> Axis:
    """Where the board has taken a reference ``tau`` s after the host last sent it.

    The host–board contract (follower_site/mcu_sim.py does the same, vectorized): follow the
    velocity and acceleration for ``extrapolation_s`` (never past a velocity zero), then brake
    at ``decel`` to a stop. After a late tick the sequencer continues from here, not from where
    its references were, so a stalled host never makes a reference jump.
    """
    p, v, a = axis.p, axis.v, axis.a
    t1 = min(tau, extrapolation_s)
    v1 = v + a * t1
    stops = v1 * v < 0.0  # the acceleration would reverse it: stop at the zero crossing
    if stops:
        t1 = -v / a
    p1 = p + v * t1 + 0.5 * a * t1 * t1
    if stops:
        v1, a = 0.0, 0.0
    if tau <= extrapolation_s or v1 == 0.0:
        return Axis(p1, v1, a if tau <= extrapolation_s else 0.0)
    late, stop = tau - extrapolation_s, abs(v1) / decel
    sign = math.copysign(1.0, v1)
    if late >= stop:  # stopped (decided by time: rounding would leave v2 ~ 1e-15 and a braking a)
        return Axis(p1 + v1 * stop - 0.5 * sign * decel * stop * stop, 0.0, 0.0)
    return Axis(p1 + v1 * late - 0.5 * sign * decel * late * late, v1 - sign * decel * late, -sign * decel)


# --------------------------------------------------------------------------- estimates from the encoders
def strain_estimate(state: SequencerState, reading: McuReading) -> float:
    """Shaft length change between the handler and the gripping point(s), from encoder readings."""
    h, c = reading.position[HANDLER_T], reading.position[CART_T]
    fwd_h, cart_h, cart_c = state.anchors
    worst = 0.0
    if fwd_h is not None:
        worst = -(h - fwd_h)
    if cart_h is not None:
        s = (c - cart_c) - (h - cart_h)
        worst = s if abs(s) > abs(worst) else worst
    if state.both_anchor_c is not None:
        s = c - state.both_anchor_c
        worst = s if abs(s) > abs(worst) else worst
    return worst


def _update_anchors(state: SequencerState, reading: McuReading) -> SequencerState:
    """Grip points: captured when a gripper confirms closed, dropped when it stops confirming."""
    h, c = reading.position[HANDLER_T], reading.position[CART_T]
    cart_closed = reading.grippers[CART] == GripState.CLOSED
    fwd_closed = reading.grippers[FORWARD] == GripState.CLOSED
    fwd_h, cart_h, cart_c = state.anchors
    both = state.both_anchor_c
    new_fwd = (fwd_h if fwd_h is not None else h) if fwd_closed else None
    new_cart_h, new_cart_c = ((cart_h, cart_c) if cart_h is not None else (h, c)) if cart_closed else (None, None)
    if cart_closed and fwd_closed:
        both = both if both is not None else c
    else:
        both = None
    anchors = (new_fwd, new_cart_h, new_cart_c)
    if anchors == state.anchors and both == state.both_anchor_c:
        return state
    return _replace(state, anchors=anchors, both_anchor_c=both)


# --------------------------------------------------------------------------- phases
@dataclass(frozen=True)
class PhaseSpec:
    """``run`` returns the next phase (or the same); ``timeout`` (s) and its fault name (None: a dwell)."""

    run: Callable[[SequencerState, McuReading, Joints, SequencerConfig], Phase]
    enter: Callable[[SequencerState, McuReading, SequencerConfig], SequencerState] = lambda s, r, c: s
    exit: Callable[[SequencerState, McuReading, SequencerConfig], SequencerState] = lambda s, r, c: s
    timeout: Callable[[SequencerState, SequencerConfig], float | None] = lambda s, c: None
    timeout_fault: str | None = None


def _request(state: SequencerState, target: Joints, cfg: SequencerConfig) -> float:
    """Translation still to do (signed mm); 0 inside the deadband."""
    e = target.T_mm - state.T.p
    return e if abs(e) > cfg.deadband_mm else 0.0


def _room(state: SequencerState, direction: float, cfg: SequencerConfig) -> float:
    return cfg.stroke_mm - state.cart.p if direction > 0 else state.cart.p


def _forward_hold_run(s: SequencerState, r: McuReading, target: Joints, cfg: SequencerConfig) -> Phase:
    e = _request(s, target, cfg)
    if e == 0.0:
        return Phase.FORWARD_HOLD
    if _room(s, e, cfg) >= min(abs(e), cfg.min_drive_mm):
        return Phase.CART_CLOSING
    return Phase.CART_RETURN


def _confirmed(gripper: int, state: GripState, then: Phase):
    def run(s: SequencerState, r: McuReading, target: Joints, cfg: SequencerConfig) -> Phase:
        return then if r.grippers[gripper] == state else s.phase
    return run


def _dwell(then: Phase):
    def run(s: SequencerState, r: McuReading, target: Joints, cfg: SequencerConfig) -> Phase:
        return then if r.t - s.since >= cfg.overlap_s else s.phase
    return run


def _drive_reach(s: SequencerState, cfg: SequencerConfig) -> tuple[float, float]:
    """Handler T range the cart can follow from its grip, within the joint limits."""
    lo = s.couple_T0 - s.couple_cart0
    hi = s.couple_T0 + (cfg.stroke_mm - s.couple_cart0)
    return max(lo, cfg.limits.lower.T_mm), min(hi, cfg.limits.upper.T_mm)


def _drive_goal(s: SequencerState, target: Joints, cfg: SequencerConfig) -> float:
    lo, hi = _drive_reach(s, cfg)
    return min(max(target.T_mm, lo), hi)


def _drive_run(s: SequencerState, r: McuReading, target: Joints, cfg: SequencerConfig) -> Phase:
    goal = _drive_goal(s, target, cfg)
    arrived = abs(s.T.p - goal) <= 1e-9 and s.T.v == 0.0
    if arrived and abs(target.T_mm - goal) > cfg.deadband_mm:
        return Phase.FORWARD_CLOSING  # the cart's stroke ends here: re-grip hand over hand
    if s.still_since is not None and r.t - s.still_since >= cfg.idle_release_s:
        return Phase.FORWARD_CLOSING  # translation done: the forward gripper holds at all other times
    return Phase.DRIVE


def _drive_enter(s: SequencerState, r: McuReading, cfg: SequencerConfig) -> SequencerState:
    return _replace(s, coupled=True, couple_T0=s.T.p, couple_cart0=s.cart.p, still_since=None,
                   strokes=s.strokes + 1, direction=0)


def _cart_opening_run(s: SequencerState, r: McuReading, target: Joints, cfg: SequencerConfig) -> Phase:
    if r.grippers[CART] != GripState.OPEN:
        return Phase.CART_OPENING
    e = _request(s, target, cfg)
    if e != 0.0 and _room(s, e, cfg) < min(abs(e), cfg.min_drive_mm):
        return Phase.CART_RETURN
    return Phase.FORWARD_HOLD


def _cart_return_enter(s: SequencerState, r: McuReading, cfg: SequencerConfig) -> SequencerState:
    goal = 0.0 if s.direction > 0 else cfg.stroke_mm  # back to the far end, against the pending travel
    return _replace(s, return_to=goal, regrips=s.regrips + 1)


def _cart_return_run(s: SequencerState, r: McuReading, target: Joints, cfg: SequencerConfig) -> Phase:
    if s.cart.p == s.return_to and s.cart.v == 0.0 and abs(r.position[CART_T] - s.return_to) <= 0.05:
        return Phase.FORWARD_HOLD
    return Phase.CART_RETURN


def _cart_return_timeout(s: SequencerState, cfg: SequencerConfig) -> float:
    """A full stroke at the return speed, plus accelerating and braking, plus a margin."""
    return cfg.stroke_mm / cfg.cart_return_speed + cfg.cart_return_speed / cfg.cart_accel \
        + cfg.return_timeout_margin_s


def _set_grip(cart: bool | None = None, forward: bool | None = None):
    def enter(s: SequencerState, r: McuReading, cfg: SequencerConfig) -> SequencerState:
        c, f = s.grip_cmd
        return _replace(s, grip_cmd=(c if cart is None else cart, f if forward is None else forward))
    return enter


def _forward_closing_enter(s: SequencerState, r: McuReading, cfg: SequencerConfig) -> SequencerState:
    return _replace(_set_grip(forward=True)(s, r, cfg), coupled=False, still_since=None)


def _gripper_timeout(s: SequencerState, cfg: SequencerConfig) -> float:
    return cfg.gripper_timeout_s


def _hold_enter(s: SequencerState, r: McuReading, cfg: SequencerConfig) -> SequencerState:
    return _set_grip(forward=True)(s, r, cfg)  # never opens anything; the cart keeps its last command


def _stay(s: SequencerState, r: McuReading, target: Joints, cfg: SequencerConfig) -> Phase:
    return s.phase


PHASES: dict[Phase, PhaseSpec] = {
    Phase.FORWARD_HOLD: PhaseSpec(_forward_hold_run),  # rest: waits for the operator, not on hardware
    Phase.CART_CLOSING: PhaseSpec(_confirmed(CART, GripState.CLOSED, Phase.HANDOVER_TO_CART),
                                  enter=_set_grip(cart=True), timeout=_gripper_timeout,
                                  timeout_fault="gripper_timeout:cart"),
    Phase.HANDOVER_TO_CART: PhaseSpec(_dwell(Phase.FORWARD_OPENING), timeout=lambda s, c: c.overlap_s),
    Phase.FORWARD_OPENING: PhaseSpec(_confirmed(FORWARD, GripState.OPEN, Phase.DRIVE),
                                     enter=_set_grip(forward=False), timeout=_gripper_timeout,
                                     timeout_fault="gripper_timeout:forward"),
    Phase.DRIVE: PhaseSpec(_drive_run, enter=_drive_enter, timeout=lambda s, c: c.idle_release_s),
    Phase.FORWARD_CLOSING: PhaseSpec(_confirmed(FORWARD, GripState.CLOSED, Phase.HANDOVER_TO_FORWARD),
                                     enter=_forward_closing_enter, timeout=_gripper_timeout,
                                     timeout_fault="gripper_timeout:forward"),
    Phase.HANDOVER_TO_FORWARD: PhaseSpec(_dwell(Phase.CART_OPENING), timeout=lambda s, c: c.overlap_s),
    Phase.CART_OPENING: PhaseSpec(_cart_opening_run, enter=_set_grip(cart=False), timeout=_gripper_timeout,
                                  timeout_fault="gripper_timeout:cart"),
    Phase.CART_RETURN: PhaseSpec(_cart_return_run, enter=_cart_return_enter, timeout=_cart_return_timeout,
                                 timeout_fault="cart_return_timeout"),
    Phase.HOLD: PhaseSpec(_stay, enter=_hold_enter),  # the safe state: waits for resume()
}


def _transition(s: SequencerState, new: Phase, r: McuReading, target: Joints, cfg: SequencerConfig) -> SequencerState:
    if new not in TRANSITIONS[s.phase]:
        raise AssertionError(f"sequencer: no transition {s.phase.value} -> {new.value}")
    s = PHASES[s.phase].exit(s, r, cfg)
    if new == Phase.CART_RETURN:
        e = target.T_mm - s.T.p
        s = _replace(s, direction=1 if e > 0 else -1)
    s = _replace(s, phase=new, since=r.t)
    return PHASES[new].enter(s, r, cfg)


def _check(s: SequencerState, r: McuReading, cfg: SequencerConfig) -> str | None:
    """The every-tick check: the first fault found, or None."""
    for name, active in zip(SWITCHES, r.switches):
        if active:
            return f"limit:{name}"
    if abs(s.strain_mm) > cfg.max_strain_mm:
        return "desync:translation"
    if abs(s.twist_deg) > cfg.max_twist_deg:
        return "desync:rotation"
    spec = PHASES[s.phase]
    if spec.timeout_fault is not None:
        limit = spec.timeout(s, cfg)
        if limit is not None and r.t - s.since > limit:
            return spec.timeout_fault
    return None


# --------------------------------------------------------------------------- public API
def initial_state(reading: McuReading, cfg: SequencerConfig) -> SequencerState:
    """Start at rest where the mechanism is; HOLD (fault ``not_loaded``) unless the forward gripper holds."""
    p = reading.position
    s = SequencerState(phase=Phase.FORWARD_HOLD, since=reading.t, t=reading.t, T=Axis(p[HANDLER_T]),
                       R=Axis(p[HANDLER_R]), B=Axis(p[HANDLER_B]), cart=Axis(p[CART_T]))
    s = _update_anchors(s, reading)
    if reading.grippers[FORWARD] != GripState.CLOSED or not reading.homed:
        s = _replace(s, phase=Phase.HOLD, faults=("not_loaded" if reading.homed else "not_homed",),
                    hold_reason="not_loaded" if reading.homed else "not_homed")
    return s


def hold(s: SequencerState, t: float, reason: str) -> SequencerState:
    """Commanded stop (clutch, watchdog, master gone): HOLD without a fault."""
    if s.phase == Phase.HOLD:
        return s
    return _replace(s, phase=Phase.HOLD, since=t, hold_reason=s.hold_reason if s.faults else reason,
                   grip_cmd=(s.grip_cmd[CART], True))


def resume(s: SequencerState, t: float) -> SequencerState:
    """Leave HOLD (after a deliberate re-engage): re-establish the forward grip, then carry on."""
    if s.phase != Phase.HOLD:
        return s
    return _replace(s, phase=Phase.FORWARD_CLOSING, since=t, faults=(), hold_reason=None, coupled=False,
                   still_since=None, grip_cmd=(s.grip_cmd[CART], True))


def step(s: SequencerState, r: McuReading, target: Joints, cfg: SequencerConfig) -> tuple[SequencerState, SequencerOutput]:
    """Advance to the reading's time: check, run the phase, steer the references, emit drive targets."""
    dt = max(0.0, r.t - s.t)
    s = _coast_all(s, dt, cfg)
    if dt > cfg.extrapolation_s:  # a stalled host saw nothing meanwhile: the gap counts against no timeout or dwell
        away = dt - cfg.extrapolation_s
        s = _replace(s, since=s.since + away, still_since=None if s.still_since is None else s.still_since + away)
    target = cfg.limits.clamp(target)
    s = _update_anchors(s, r)
    strain = strain_estimate(s, r)
    twist = r.position[HANDLER_R] - r.position[FEEDER_R]
    s = _replace(s, t=r.t, strain_mm=strain, twist_deg=twist)
    if s.phase != Phase.HOLD:
        fault = _check(s, r, cfg)
        if fault is not None:
            s = _replace(s, faults=s.faults + (fault,), hold_reason=fault)
            s = _transition(s, Phase.HOLD, r, target, cfg)
        else:
            nxt = PHASES[s.phase].run(s, r, target, cfg)
            if nxt != s.phase:
                s = _transition(s, nxt, r, target, cfg)
    s = _steer_all(s, target, cfg)
    return s, _output(s)


def _coast_all(s: SequencerState, dt: float, cfg: SequencerConfig) -> SequencerState:
    """The references where the board's extrapolation has taken them ``dt`` s after the last tick: each
    tick plans on from there, so position and velocity never step at an update (on time or late)."""
    if dt <= 0.0:
        return s
    a, ext = cfg.max_accel, cfg.extrapolation_s
    T = coast(s.T, dt, ext, a.T_mm)
    cart = Axis(s.couple_cart0 + (T.p - s.couple_T0), T.v, T.a) if s.coupled else \
        coast(s.cart, dt, ext, cfg.cart_accel)
    return _replace(s, T=T, R=coast(s.R, dt, ext, a.R_deg), B=coast(s.B, dt, ext, a.B_deg), cart=cart)


def _steer_all(s: SequencerState, target: Joints, cfg: SequencerConfig) -> SequencerState:
    vmax, amax = cfg.limits.max_speed, cfg.max_accel
    horizon = cfg.extrapolation_s
    phase = s.phase
    cart_accel = cfg.cart_accel
    if phase == Phase.HOLD:
        k = cfg.hold_decel_factor
        amax = Joints(amax.T_mm * k, amax.R_deg * k, amax.B_deg * k)
        cart_accel *= k
        goal_T = stopping_point(s.T, amax.T_mm)
        goal_R = stopping_point(s.R, amax.R_deg)
        goal_B = stopping_point(s.B, amax.B_deg)
    else:
        goal_T = _drive_goal(s, target, cfg) if phase == Phase.DRIVE else stopping_point(s.T, amax.T_mm)
        goal_R, goal_B = target.R_deg, target.B_deg
    lo, hi = cfg.limits.lower, cfg.limits.upper
    goal_T = min(max(goal_T, lo.T_mm), hi.T_mm)
    T = steer(s.T, goal_T, vmax.T_mm, amax.T_mm, horizon)
    R = steer(s.R, min(max(goal_R, lo.R_deg), hi.R_deg), vmax.R_deg, amax.R_deg, horizon)
    B = steer(s.B, min(max(goal_B, lo.B_deg), hi.B_deg), vmax.B_deg, amax.B_deg, horizon)
    if s.coupled:
        cart = Axis(s.couple_cart0 + (T.p - s.couple_T0), T.v, T.a)
    elif phase == Phase.CART_RETURN:
        cart = steer(s.cart, s.return_to, cfg.cart_return_speed, cfg.cart_accel, horizon)
    else:
        cart = steer(s.cart, min(max(stopping_point(s.cart, cart_accel), 0.0), cfg.stroke_mm),
                     cfg.cart_return_speed, cart_accel, horizon)
    still_since, still_goal = s.still_since, s.still_goal
    if phase == Phase.DRIVE:
        goal = _drive_goal(s, target, cfg)
        if abs(goal - T.p) > cfg.deadband_mm:
            still_since = None
        elif still_since is None or abs(goal - still_goal) > cfg.deadband_mm:  # a slow operator is not still
            still_since, still_goal = s.t, goal
    return _replace(s, T=T, R=R, B=B, cart=cart, still_since=still_since, still_goal=still_goal)


def _output(s: SequencerState) -> SequencerOutput:
    return SequencerOutput(
        position=(s.T.p, s.R.p, s.B.p, s.cart.p, s.R.p),
        velocity=(s.T.v, s.R.v, s.B.v, s.cart.v, s.R.v),
        accel=(s.T.a, s.R.a, s.B.a, s.cart.a, s.R.a),
        cart_closed=s.grip_cmd[CART], forward_closed=s.grip_cmd[FORWARD],
    )


def grippers_holding(reading: McuReading) -> int:
    """How many grippers confirm closed (a gripper in motion does not count)."""
    return sum(1 for g in reading.grippers if g == GripState.CLOSED)


__all__ = ["Phase", "TRANSITIONS", "PHASES", "PhaseSpec", "SequencerConfig", "SequencerState", "SequencerOutput",
           "Axis", "steer", "coast", "stopping_point", "strain_estimate", "initial_state", "step", "hold", "resume",
           "grippers_holding"]
