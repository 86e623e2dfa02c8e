"""The three degrees of freedom shared by master and follower, in interface units.

T: translation of the catheter (mm, + inserts), R: rotation of the handle (deg),
B: bending-knob angle (deg). Forces/torques use the same order: T in N, R and B in mN·m.
"""

from __future__ import annotations

import math
from typing import ClassVar

import msgspec

DOF_NAMES: tuple[str, str, str] = ("T_mm", "R_deg", "B_deg")
FORCE_NAMES: tuple[str, str, str] = ("T_n", "R_mnm", "B_mnm")


class Joints(msgspec.Struct, array_like=True, frozen=True, forbid_unknown_fields=True):
    """A value per DOF: (T mm, R deg, B deg), or their rates per second.

    Encoded as an array of exactly 3 numbers on the wire (a shorter or longer one is a decode error:
    no DOF is ever filled in). ``Joints.ZERO``: all zero.
    """

    ZERO: ClassVar["Joints"]
    T_mm: float
    R_deg: float
    B_deg: float

    def as_tuple(self) -> tuple[float, float, float]:
        return (self.T_mm, self.R_deg, self.B_deg)

    @classmethod
    def of(cls, values) -> "Joints":
        t, r, b = values
        return cls(float(t), float(r), float(b))

    def is_finite(self) -> bool:
        # Called per command on the follower loop: plain field checks, no generator.
        return math.isfinite(self.T_mm) and math.isfinite(self.R_deg) and math.isfinite(self.B_deg)

    def __add__(self, other: "Joints") -> "Joints":
        return Joints(self.T_mm + other.T_mm, self.R_deg + other.R_deg, self.B_deg + other.B_deg)

    def __sub__(self, other: "Joints") -> "Joints":
        return Joints(self.T_mm - other.T_mm, self.R_deg - other.R_deg, self.B_deg - other.B_deg)

    def scaled(self, factors: "Joints") -> "Joints":
        return Joints(self.T_mm * factors.T_mm, self.R_deg * factors.R_deg, self.B_deg * factors.B_deg)

    def as_dict(self) -> dict[str, float]:
        return dict(zip(DOF_NAMES, self.as_tuple()))


class Forces(msgspec.Struct, array_like=True, frozen=True, forbid_unknown_fields=True):
    """Force feedback per DOF: T in N, R and B in mN·m (exactly 3 numbers on the wire; ``Forces.ZERO``)."""

    ZERO: ClassVar["Forces"]
    T_n: float
    R_mnm: float
    B_mnm: float

    def as_tuple(self) -> tuple[float, float, float]:
        return (self.T_n, self.R_mnm, self.B_mnm)

    def is_finite(self) -> bool:
        return all(math.isfinite(v) for v in self.as_tuple())


Joints.ZERO = Joints(0.0, 0.0, 0.0)
Forces.ZERO = Forces(0.0, 0.0, 0.0)
# How far from where the follower stands an engaging command may be (mm, deg, deg): the follower's
# gate refuses more (follower_site.safety), and the master takes no larger engage offset (master_site.core).
MAX_ENGAGE_JUMP = Joints(1.0, 2.0, 2.0)


class JointLimits(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Position range and speed limit per DOF of the follower (interface units)."""

    lower: Joints = Joints(0.0, -720.0, -60.0)
    upper: Joints = Joints(150.0, 720.0, 60.0)
    # Reference speed limits: 80 % of the safe speed of the slower drive of each synchronized pair
    # (follower_site/drives.py: T handler stepper 40 / cart 49 mm/s, R handler 55 / feeder 93 deg/s,
    # B knob 112 deg/s), rounded down. The spine had 30, 60, 120 (no-load speeds, no PID headroom).
    max_speed: Joints = Joints(30.0, 40.0, 80.0)

    def position_violation(self, q: Joints) -> str | None:
        """Name of the first DOF outside its range, or None (unrolled: it runs per command)."""
        lo, hi = self.lower, self.upper
        if not lo.T_mm <= q.T_mm <= hi.T_mm:
            return "T_mm"
        if not lo.R_deg <= q.R_deg <= hi.R_deg:
            return "R_deg"
        if not lo.B_deg <= q.B_deg <= hi.B_deg:
            return "B_deg"
        return None

    def speed_violation(self, qd: Joints) -> str | None:
        vmax = self.max_speed
        if abs(qd.T_mm) > vmax.T_mm:
            return "T_mm"
        if abs(qd.R_deg) > vmax.R_deg:
            return "R_deg"
        if abs(qd.B_deg) > vmax.B_deg:
            return "B_deg"
        return None

    def clamp(self, q: Joints) -> Joints:
        """``q`` limited to the range per DOF (unrolled: it runs per tick)."""
        lo, hi = self.lower, self.upper
        return Joints(min(max(q.T_mm, lo.T_mm), hi.T_mm), min(max(q.R_deg, lo.R_deg), hi.R_deg),
                      min(max(q.B_deg, lo.B_deg), hi.B_deg))
