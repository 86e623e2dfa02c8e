"""Master -> follower motion mapping: per-DOF scale, clutch/indexing, rate limit. Pure (times passed in).

The follower setpoint of DOF i is ``scale_i * handle_i + offset_i``. The offset is set at
engage so the first setpoint equals where the follower is (no jump; when the follower engaged on a
later command, the first ones lost, the master moves it once by what the follower reports, ``reindex``),
and re-set whenever
the pedal comes back down after indexing or a scale changes at run time, so the setpoint
is continuous (and kept inside the follower's range, ``limits``: past an edge it stops there): the master's rail (about a third of the follower's travel) can command the
follower's whole travel by lifting the pedal, moving back, and pressing it again.

The foot pedal clutches only the DOFs in ``pedal_dofs`` (translation and rotation, as on
the paper's prototype); the knob stays connected. The setpoint moves at most at
``max_speed`` per DOF (the follower's speed limits), so a fast hand never produces a
setpoint the follower would reject.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from telecath.core.joints import JointLimits, Joints

PEDAL_DOFS_DEFAULT: tuple[bool, bool, bool] = (True, True, False)  # T and R clutch, the knob does not
FOLLOWER_SPEED = JointLimits().max_speed.scaled(Joints(0.95, 0.95, 0.95))  # a rate limit the follower accepts


@dataclass(frozen=True)
class MappingConfig:
    scale: Joints = Joints(1.0, 1.0, 1.0)
    pedal_dofs: tuple[bool, bool, bool] = PEDAL_DOFS_DEFAULT
    max_speed: Joints | None = None  # setpoint rate limit per DOF (None: none); see FOLLOWER_SPEED
    limits: JointLimits | None = None  # keep setpoints in the follower's range (None: unbounded)

    def __post_init__(self) -> None:
        for name, v in zip(("T", "R", "B"), self.scale.as_tuple()):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"scale {name}: must be finite and > 0, got {v!r}")


@dataclass(frozen=True)
class MappingState:
    offset: Joints = Joints.ZERO
    setpoint: Joints = Joints.ZERO
    scale: Joints = Joints(1.0, 1.0, 1.0)
    clutched: tuple[bool, bool, bool] = (False, False, False)


def engage(config: MappingConfig, state: MappingState, handle: Joints, follower: Joints) -> MappingState:
    """Index so that the setpoint equals the follower's position now."""
    offset = follower - handle.scaled(state.scale)
    return replace(state, offset=offset, setpoint=follower, clutched=(False, False, False))


def reindex(state: MappingState, shift: Joints) -> MappingState:
    """Move the mapping by ``-shift`` (offset and setpoint alike, so the setpoint moves on continuously
    from there): the follower engaged ``shift`` short of the setpoint it was sent and holds that offset
    until the master's setpoints include it."""
    return replace(state, offset=state.offset - shift, setpoint=state.setpoint - shift)


def initial_state(config: MappingConfig) -> MappingState:
    return MappingState(scale=config.scale)


def step(config: MappingConfig, state: MappingState, handle: Joints, handle_velocity: Joints, pedal: bool,
         dt: float) -> tuple[MappingState, Joints, Joints, Joints]:
    """Advance one tick while engaged. Returns (state, setpoint, setpoint rate, port velocity).

    The port velocity is the handle velocity scaled into the follower's frame, zero on a
    clutched DOF (the handle is disconnected from the follower there).
    """
    h, hv, s = handle.as_tuple(), handle_velocity.as_tuple(), state.scale.as_tuple()
    off, sp = list(state.offset.as_tuple()), list(state.setpoint.as_tuple())
    vmax = config.max_speed.as_tuple() if config.max_speed is not None else None
    clutched = tuple(config.pedal_dofs[i] and not pedal for i in range(3))
    velocity = [0.0, 0.0, 0.0]
    rate = [0.0, 0.0, 0.0]
    for i in range(3):
        if clutched[i]:
            continue  # the setpoint holds; the offset is re-indexed when the pedal comes down
        if state.clutched[i]:
            off[i] = sp[i] - s[i] * h[i]  # pedal down again: index, no jump
        target = s[i] * h[i] + off[i]
        if vmax is None:
            move = target - sp[i]
            rate[i] = s[i] * hv[i]
        else:
            limit = vmax[i] * dt if dt > 0 else 0.0
            move = max(-limit, min(limit, target - sp[i]))
            rate[i] = max(-vmax[i], min(vmax[i], move / dt if dt > 0 else 0.0))
        sp[i] += move
        velocity[i] = s[i] * hv[i]
    if config.limits is not None:
        _keep_in_range(config.limits, sp, rate, velocity)
    new = replace(state, offset=Joints.of(off), setpoint=Joints.of(sp), clutched=clutched)
    return new, new.setpoint, Joints.of(rate), Joints.of(velocity)


def _keep_in_range(limits: JointLimits, sp: list[float], rate: list[float], velocity: list[float]) -> None:
    """A setpoint past the follower's range stops at its edge, like a wall, and the handle is disconnected
    from the follower in that DOF until it comes back (rate and port velocity 0): the follower would drop
    such a setpoint as out_of_range, and a run of them starves its watchdog into HOLD."""
    for i, (lo, hi) in enumerate(zip(limits.lower.as_tuple(), limits.upper.as_tuple())):
        if not lo <= sp[i] <= hi:
            sp[i] = min(max(sp[i], lo), hi)
            rate[i] = velocity[i] = 0.0


def set_scale(state: MappingState, handle: Joints, dof: int, value: float) -> MappingState:
    """Change one DOF's scale at run time; the offset moves so the setpoint does not jump."""
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"scale: must be finite and > 0, got {value!r}")
    s = list(state.scale.as_tuple())
    s[dof] = value
    off = list(state.offset.as_tuple())
    off[dof] = state.setpoint.as_tuple()[dof] - value * handle.as_tuple()[dof]
    return replace(state, scale=Joints.of(s), offset=Joints.of(off))


# ----------------------------------------------------------------------------- tip space (--control closed)
@dataclass(frozen=True)
class TipSpace:
    """The design (ideal) kinematics that turns a joint setpoint into a tip target, world frame, cm:
    constant curvature, tip angle = ``gain`` x knob, no gravity, no dead zone (what the operator
    expects the 1:1 mapping to do; ``sim.catheter.kinematics.CatheterKinematics.ideal_forward``).

    With ``telecath master --control closed`` the handle drives the setpoint as in open loop (scale,
    clutch/indexing, rate limit), and the command carries ``tip_target(setpoint)``: a handle
    increment becomes a tip-space increment through this map, and the follower's controller
    (follower_site/tip_control.py) makes the measured tip follow it."""

    origin_cm: tuple[float, float, float]
    insertion_axis: tuple[float, float, float]
    bend_direction: tuple[float, float, float]
    length_cm: float
    gain: float  # tip degrees per knob degree

    @classmethod
    def of(cls, kinematics) -> "TipSpace":
        """From a ``CatheterKinematics`` (its frame, active length and ideal gain)."""
        f = kinematics.frame
        return cls(tuple(float(v) for v in f.origin_cm), tuple(float(v) for v in f.insertion_axis),
                   tuple(float(v) for v in f.bend_direction), float(kinematics.params.length_m) * 100.0,
                   float(kinematics.ideal_gain))

    def tip_target(self, setpoint: Joints) -> tuple[float, float, float]:
        x, b0 = _unit(self.insertion_axis), _unit(self.bend_direction)
        y = (x[1] * b0[2] - x[2] * b0[1], x[2] * b0[0] - x[0] * b0[2], x[0] * b0[1] - x[1] * b0[0])
        theta = math.radians(self.gain * setpoint.B_deg)
        if abs(theta) < 1e-9:
            lateral, axial = 0.5 * theta * self.length_cm, self.length_cm
        else:
            lateral = self.length_cm * (1.0 - math.cos(theta)) / theta
            axial = self.length_cm * math.sin(theta) / theta
        r = math.radians(setpoint.R_deg)
        along = 0.1 * setpoint.T_mm + axial
        return tuple(o + along * a + lateral * (math.cos(r) * b + math.sin(r) * c)
                     for o, a, b, c in zip(self.origin_cm, x, b0, y))


def _unit(v: tuple[float, float, float]) -> tuple[float, float, float]:
    n = math.sqrt(sum(c * c for c in v))
    return tuple(c / n for c in v)
