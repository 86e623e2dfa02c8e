"""A simulated operator: the hand as an impedance (mass-spring-damper) tracking a target motion.

The hand holds the master handle, so its mass moves with it; it pushes with
``F = K (x_target - x) + B (v_target - v)`` per DOF. SI units inside (m, rad, N, N·m);
the target motion is in master handle units (mm, deg), as in :mod:`sim.scripted`.
Pure: :meth:`ImpedanceOperator.force` is a function of time and handle state.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from telecath.core.coupling import POSITION_SI
from telecath.core.joints import Joints

Trajectory = Callable[[float], tuple[Joints, Joints]]


@dataclass(frozen=True)
class HandImpedance:
    """One DOF of the hand: mass (kg or kg·m²), stiffness (N/m or N·m/rad), damping (N·s/m or N·m·s/rad)."""

    mass: float
    stiffness: float
    damping: float

    def __post_init__(self) -> None:
        for name in ("mass", "stiffness", "damping"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"hand {name}: must be finite and >= 0, got {value!r}")


# A relaxed grip: arm on the handle (T), wrist on the handle roll (R), fingers on the knob (B).
DEFAULT_HAND: tuple[HandImpedance, HandImpedance, HandImpedance] = (
    HandImpedance(mass=0.3, stiffness=300.0, damping=6.0),
    HandImpedance(mass=2e-4, stiffness=0.3, damping=5e-3),
    HandImpedance(mass=2e-5, stiffness=0.05, damping=5e-4),
)


class ImpedanceOperator:
    """A hand tracking ``target(t)`` through :class:`HandImpedance` per DOF; also works the pedal.

    ``pedal_up``: (start_s, end_s) windows in which the foot is off the pedal.
    """

    def __init__(self, target: Trajectory, hand: tuple[HandImpedance, HandImpedance, HandImpedance] = DEFAULT_HAND,
                 pedal_up: tuple[tuple[float, float], ...] = ()):
        self.target = target
        self.hand = hand
        self.pedal_up = pedal_up

    @property
    def mass(self) -> tuple[float, float, float]:
        return tuple(h.mass for h in self.hand)

    def force(self, t: float, q_si, qd_si) -> tuple[float, float, float]:
        """Force/torque of the hand on the handle (N, N·m) at time t (s) for handle state (SI)."""
        xt, vt = self.target(max(0.0, t))
        out = []
        for i, (h, xti, vti) in enumerate(zip(self.hand, xt.as_tuple(), vt.as_tuple())):
            out.append(h.stiffness * (xti * POSITION_SI[i] - q_si[i]) + h.damping * (vti * POSITION_SI[i] - qd_si[i]))
        return tuple(out)

    def pedal_pressed(self, t: float) -> bool:
        return not any(a <= t < b for a, b in self.pedal_up)


def _smooth(t: float, t0: float, t1: float, a: float, b: float) -> tuple[float, float]:
    """a -> b with a raised cosine over [t0, t1]; (position, velocity)."""
    if t <= t0:
        return a, 0.0
    if t >= t1:
        return b, 0.0
    w = math.pi / (t1 - t0)
    s = (1 - math.cos(w * (t - t0))) / 2
    return a + (b - a) * s, (b - a) * w * math.sin(w * (t - t0)) / 2


@dataclass(frozen=True)
class ContactScript:
    """The contact experiment's target motion on the master's translation (mm, master time s).

    Rest until ``t_move``; move in free space to ``wall_mm - standoff_mm`` by ``t_stop``;
    pause until ``t_approach`` (the free-space stop: the follower must settle within 1 mm);
    move to ``wall_mm + push_mm`` by ``t_hold`` (through the wall: the hand's spring then
    presses against it) and hold. ``wall_mm`` is the wall's distance from the start, in
    master handle millimetres.
    """

    wall_mm: float = 10.0
    standoff_mm: float = 3.0
    push_mm: float = 5.0
    t_move: float = 1.5
    t_stop: float = 3.0
    t_approach: float = 4.5
    t_hold: float = 6.0

    def __call__(self, t: float) -> tuple[Joints, Joints]:
        free = self.wall_mm - self.standoff_mm
        if t < self.t_approach:
            x, v = _smooth(t, self.t_move, self.t_stop, 0.0, free)
        else:
            x, v = _smooth(t, self.t_approach, self.t_hold, free, self.wall_mm + self.push_mm)
        return Joints(x, 0.0, 0.0), Joints(v, 0.0, 0.0)
