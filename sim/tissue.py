"""Force sources at the follower: tip contact with a tissue wall, insertion friction, and the
knob's resisting torque from the catheter's tendon load.

Interface units at the boundary (T mm, R and B deg; forces T N, R and B mN·m), SI inside.
Forces are what the environment applies on the catheter/tool: negative when resisting
insertion (+T), rotation (+R) or bending (+B). Every element is passive: the wall is a
unilateral spring-damper (it pushes, never pulls), friction only dissipates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from telecath.core.joints import Forces, Joints
from telecath.core.units import parse_float

WALL_STIFFNESS_RANGE_N_PER_M = (100.0, 2000.0)
# Where a contact experiment may put the wall (mm from the start, master and follower alike at
# scale 1): room for the approach before it and the push past it on the master's 50 mm rail.
WALL_POSITION_RANGE_MM = (5.0, 40.0)
KNOB_RADIUS_M = 0.004  # tendon pulley radius inside the catheter handle (assumed; not in the paper)



def parse_wall_stiffness(text: str) -> float:
    """``--wall-stiffness`` in N/m, within :data:`WALL_STIFFNESS_RANGE_N_PER_M`."""
    return parse_float(text, "--wall-stiffness", *WALL_STIFFNESS_RANGE_N_PER_M, unit="N/m")


def parse_wall_position(text: str, flag: str) -> float:
    """A contact wall's distance from the start (mm), within :data:`WALL_POSITION_RANGE_MM`."""
    return parse_float(text, flag, *WALL_POSITION_RANGE_MM, unit="mm")


@dataclass(frozen=True)
class TissueWall:
    """A wall across the insertion axis at ``position_mm`` (follower T)."""

    position_mm: float = 20.0
    stiffness_n_per_m: float = 1000.0
    damping_n_s_per_m: float = 0.5

    def __post_init__(self) -> None:
        if not (math.isfinite(self.stiffness_n_per_m) and self.stiffness_n_per_m > 0):
            raise ValueError(f"wall stiffness: must be > 0 N/m, got {self.stiffness_n_per_m!r}")
        if not (math.isfinite(self.damping_n_s_per_m) and self.damping_n_s_per_m >= 0):
            raise ValueError(f"wall damping: must be >= 0, got {self.damping_n_s_per_m!r}")
        if not math.isfinite(self.position_mm):
            raise ValueError(f"wall position: must be finite, got {self.position_mm!r}")

    def force_n(self, x_mm: float, v_mm_s: float) -> float:
        """Contact force on the tip (N, <= 0): -(k d + c v) while penetrating by d > 0, never pulling."""
        d = (x_mm - self.position_mm) * 1e-3
        if d <= 0:
            return 0.0
        return -max(0.0, self.stiffness_n_per_m * d + self.damping_n_s_per_m * v_mm_s * 1e-3)


@dataclass(frozen=True)
class InsertionFriction:
    """Friction along the shaft and about it: viscous plus Coulomb (regularized by tanh)."""

    coulomb_n: float = 0.02
    viscous_n_s_per_m: float = 1.0
    rotation_coulomb_mnm: float = 0.05
    rotation_viscous_mnm_s_per_rad: float = 0.05
    smoothing_mm_s: float = 1.0
    smoothing_deg_s: float = 2.0

    def forces(self, qd: Joints) -> tuple[float, float]:
        """(T N, R mN·m) opposing the velocity."""
        v = qd.T_mm
        w = qd.R_deg
        t = -(self.viscous_n_s_per_m * v * 1e-3 + self.coulomb_n * math.tanh(v / self.smoothing_mm_s))
        r = -(self.rotation_viscous_mnm_s_per_rad * math.radians(w)
              + self.rotation_coulomb_mnm * math.tanh(w / self.smoothing_deg_s))
        return t, r


class KnobLoad:
    """Resisting knob torque from the tendon tension the catheter model needs for its tip angle.

    Uses ``sim.catheter``'s public API (knob model -> tip angle -> tendon tension); the torque
    is tension x :data:`KNOB_RADIUS_M`, opposing the knob's deflection. Keeps the knob model's
    hysteresis state. ``available`` is False (zero torque) when ``sim.catheter`` is missing.
    """

    def __init__(self, radius_m: float = KNOB_RADIUS_M):
        self.radius_m = radius_m
        try:  # start-up: the catheter model (scipy) loads only when a contact is simulated, not with sim.tissue
            from sim.catheter import DEFAULT_KNOB, CatheterParams, knob_step
        except ImportError:  # the hook: no catheter model, no knob load
            self.available = False
            return
        self.available = True
        self._knob, self._step, self._params = DEFAULT_KNOB, knob_step, CatheterParams()
        self._state = DEFAULT_KNOB.initial_state()
        self.tip_angle_deg = 0.0

    def torque_mnm(self, knob_deg: float) -> float:
        if not self.available:
            return 0.0
        self.tip_angle_deg, self._state = self._step(self._knob, self._state, knob_deg)
        tension = float(sum(self._params.tension_for_tip_angle(math.radians(self.tip_angle_deg))))
        return -math.copysign(tension * self.radius_m * 1e3, self.tip_angle_deg) if tension else 0.0


@dataclass
class ContactEnvironment:
    """Everything the follower's catheter touches; :meth:`forces` is called once per tick."""

    wall: TissueWall = field(default_factory=TissueWall)
    friction: InsertionFriction = field(default_factory=InsertionFriction)
    knob: KnobLoad | None = field(default_factory=KnobLoad)

    def forces(self, q: Joints, qd: Joints) -> Forces:
        f_fric, r_fric = self.friction.forces(qd)
        t = self.wall.force_n(q.T_mm, qd.T_mm) + f_fric
        b = self.knob.torque_mnm(q.B_deg) if self.knob is not None else 0.0
        return Forces(t, r_fric, b)
