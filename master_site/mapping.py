"""Master -> follower motion mapping: per-DOF scale, clutch/indexing, rate limit. Pure (times passed in).

The follower setpoint of DOF i is ``scale_i * handle_i + offset_i``. The offset is set at
engage so the first setpoint equals where the follower is (no jump), and re-set whenever
the pedal comes back down after indexing or a scale changes at run time, so the setpoint
is continuous: the master's rail (about a third of the follower's travel) can command the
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
    new = replace(state, offset=Joints.of(off), setpoint=Joints.of(sp), clutched=clutched)
    return new, new.setpoint, Joints.of(rate), Joints.of(velocity)


def set_scale(state: MappingState, handle: Joints, dof: int, value: float) -> MappingState:
    """Change one DOF's scale at run time; the offset moves so the setpoint does not jump."""
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"scale: must be finite and > 0, got {value!r}")
    s = list(state.scale.as_tuple())
    s[dof] = value
    off = list(state.offset.as_tuple())
    off[dof] = state.setpoint.as_tuple()[dof] - value * handle.as_tuple()[dof]
    return replace(state, scale=Joints.of(s), offset=Joints.of(off))
