"""Actuation (T mm, R deg, knob B deg) to tip pose in the follower's world frame (cm).

World frame (the paper's X_w, Y_w, Z_w, in cm): X_w along the insertion axis (the
feeder's rails), Z_w up (gravity is -Z_w), Y_w = Z_w x X_w. The active section's base
(the feeder exit) sits at ``origin_cm`` when T = 0 and moves by T along X_w. At R = 0 a
positive bend turns the tip toward ``bend_direction`` (default +Y_w, horizontal); R
rotates the catheter, and so the bending plane, about the insertion axis
(right-handed about X_w). The default origin puts the straight, unloaded tip at home
(0, 0, 0) on the paper's measured home point (24.517, -3.587, 38.768) cm
(``tab:approaching``).

The rod base frame of :mod:`sim.catheter.rod` (z along the base tangent, x toward the
J tendon) maps to the world by W(R) = [bend(R), insertion x bend(R), insertion].
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from sim.catheter.knob import DEFAULT_KNOB, KnobParams, knob_step
from sim.catheter.params import (
    STANDARD_GRAVITY_M_S2,
    CatheterParameterError,
    CatheterParams,
    RodLoads,
    finite_vector,
)
from sim.catheter.rod import StaticSolution, solve_static

PAPER_HOME_TIP_CM = (24.517, -3.587, 38.768)
M_TO_CM = 100.0
MM_TO_CM = 0.1
# Ideal (design) knob gain: the paper's "at least 90 deg of tip at 35 deg of knob".
IDEAL_TIP_DEG_PER_KNOB_DEG = 90.0 / 35.0


def _unit(name: str, value) -> np.ndarray:
    vector = finite_vector(name, value)
    norm = float(np.linalg.norm(vector))
    if norm == 0:
        raise CatheterParameterError(f"{name}: must be a non-zero vector")
    return vector / norm


@dataclass(frozen=True)
class FollowerFrame:
    """Where the catheter sits in the follower's world frame (see module docstring)."""

    origin_cm: tuple[float, float, float] = (PAPER_HOME_TIP_CM[0] - 8.0, PAPER_HOME_TIP_CM[1], PAPER_HOME_TIP_CM[2])
    insertion_axis: tuple[float, float, float] = (1.0, 0.0, 0.0)
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    bend_direction: tuple[float, float, float] = (0.0, 1.0, 0.0)
    gravity_m_s2: float = STANDARD_GRAVITY_M_S2

    def __post_init__(self) -> None:
        finite_vector("origin_cm", self.origin_cm)
        axis = _unit("insertion_axis", self.insertion_axis)
        bend = _unit("bend_direction", self.bend_direction)
        _unit("up", self.up)
        if abs(float(axis @ bend)) > 1e-9:
            raise CatheterParameterError("bend_direction: must be perpendicular to insertion_axis")
        if not (math.isfinite(self.gravity_m_s2) and self.gravity_m_s2 >= 0):
            raise CatheterParameterError(f"gravity_m_s2: must be finite and >= 0, got {self.gravity_m_s2!r}")
        # checked once here: the live rod asks for the base rotation three times a 5 ms step
        object.__setattr__(self, "_axis", axis)
        object.__setattr__(self, "_bend0", bend)
        object.__setattr__(self, "_axis_x_bend0", np.cross(axis, bend))
        object.__setattr__(self, "_origin", np.asarray(self.origin_cm, dtype=float))
        object.__setattr__(self, "_gravity_world", -self.gravity_m_s2 * _unit("up", self.up))

    def base_rotation(self, rotation_deg: float) -> np.ndarray:
        """W (3, 3): rod base frame -> world for catheter roll ``rotation_deg``."""
        angle = math.radians(rotation_deg)
        cos, sin = math.cos(angle), math.sin(angle)
        bend = self._bend0 * cos + self._axis_x_bend0 * sin
        binormal = self._axis_x_bend0 * cos - self._bend0 * sin  # axis x bend
        return np.column_stack([bend, binormal, self._axis])

    def base_origin_cm(self, translation_mm: float) -> np.ndarray:
        return self._origin + translation_mm * MM_TO_CM * self._axis

    def gravity_in_rod_frame(self, rotation_deg: float) -> np.ndarray:
        """Gravity acceleration (3,) m/s^2 in the rod base frame at roll ``rotation_deg``."""
        return self.base_rotation(rotation_deg).T @ self._gravity_world


DEFAULT_FRAME = FollowerFrame()


@dataclass(frozen=True)
class TipPose:
    """Tip pose in the world frame: position (3,) cm, rotation (3, 3) tip body -> world.

    ``direction`` (3,) is the unit tip tangent; ``bend_angle_deg`` its angle from the insertion axis.
    """

    position_cm: np.ndarray
    rotation: np.ndarray
    bend_angle_deg: float

    @property
    def direction(self) -> np.ndarray:
        return self.rotation[:, 2]


def _check_actuation(translation_mm: float, rotation_deg: float, knob_deg: float) -> None:
    for name, value in (("T_mm", translation_mm), ("R_deg", rotation_deg), ("B_deg", knob_deg)):
        if not math.isfinite(value):
            raise CatheterParameterError(f"{name}: must be finite, got {value!r}")


def pose_from_rod(
    frame: FollowerFrame, translation_mm: float, rotation_deg: float, tip_position_m, tip_rotation
) -> TipPose:
    """World tip pose from a rod-frame tip position (3,) m and rotation (3, 3)."""
    w = frame.base_rotation(rotation_deg)
    position = frame.base_origin_cm(translation_mm) + M_TO_CM * (w @ np.asarray(tip_position_m))
    rotation = w @ np.asarray(tip_rotation)
    cos_bend = float(np.clip(rotation[:, 2] @ w[:, 2], -1.0, 1.0))
    return TipPose(position_cm=position, rotation=rotation, bend_angle_deg=math.degrees(math.acos(cos_bend)))


def rod_solution(
    params: CatheterParams,
    frame: FollowerFrame,
    rotation_deg: float,
    tip_angle_deg: float,
    gravity: bool = True,
    tip_force_world_n=(0.0, 0.0, 0.0),
    guess: np.ndarray | None = None,
) -> StaticSolution:
    """Static rod shape (rod frame) for a commanded tip bending angle and roll, with gravity sag."""
    tension = params.tension_for_tip_angle(math.radians(tip_angle_deg))
    w = frame.base_rotation(rotation_deg)
    loads = RodLoads(
        tendon_tension_n=tension,
        tip_force_n=w.T @ finite_vector("tip_force_world_n", tip_force_world_n),
        gravity_m_s2=frame.gravity_in_rod_frame(rotation_deg) if gravity else (0.0, 0.0, 0.0),
    )
    return solve_static(params, loads, guess=guess)


@dataclass
class CatheterKinematics:
    """Forward kinematics with the rod model and the knob model, and the ideal kinematics.

    ``forward`` is stateful only through the knob state it takes and returns.
    """

    params: CatheterParams = field(default_factory=CatheterParams)
    frame: FollowerFrame = DEFAULT_FRAME
    knob: KnobParams = DEFAULT_KNOB
    ideal_gain: float = IDEAL_TIP_DEG_PER_KNOB_DEG

    def tip_pose(
        self, translation_mm: float, rotation_deg: float, tip_angle_deg: float, gravity: bool = True
    ) -> TipPose:
        """Tip pose for a tip bending angle (deg) as the tendons would set it without loads, then sagging."""
        _check_actuation(translation_mm, rotation_deg, tip_angle_deg)
        sol = rod_solution(self.params, self.frame, rotation_deg, tip_angle_deg, gravity)
        return pose_from_rod(self.frame, translation_mm, rotation_deg, sol.tip_position, sol.tip_rotation)

    def forward(
        self,
        translation_mm: float,
        rotation_deg: float,
        knob_deg: float,
        knob_state: np.ndarray | None = None,
        gravity: bool = True,
    ) -> tuple[TipPose, np.ndarray]:
        """(T mm, R deg, B deg) -> (tip pose, new knob state) through the knob and rod models."""
        _check_actuation(translation_mm, rotation_deg, knob_deg)
        state = self.knob.initial_state() if knob_state is None else knob_state
        tip_angle, state = knob_step(self.knob, state, knob_deg)
        return self.tip_pose(translation_mm, rotation_deg, tip_angle, gravity), state

    def ideal_forward(self, translation_mm: float, rotation_deg: float, knob_deg: float) -> TipPose:
        """Ideal kinematics: constant curvature, tip angle = ideal_gain * B, no gravity, no dead zone."""
        _check_actuation(translation_mm, rotation_deg, knob_deg)
        theta = math.radians(self.ideal_gain * knob_deg)
        length = self.params.length_m
        if abs(theta) < 1e-9:
            lateral, axial = 0.5 * length * theta, length
        else:
            lateral, axial = length * (1.0 - math.cos(theta)) / theta, length * math.sin(theta) / theta
        c, s = math.cos(theta), math.sin(theta)
        tip_rotation = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
        return pose_from_rod(self.frame, translation_mm, rotation_deg, np.array([lateral, 0.0, axial]), tip_rotation)

    def ideal_inverse(self, position_cm) -> tuple[float, float, float]:
        """Actuation (T mm, R deg, B deg) whose ideal tip reaches ``position_cm`` (3,).

        Chooses B >= 0 and R in (-180, 180]; the bend is the one with |theta| <= 180 deg
        whose arc has the requested lateral offset. Raises if the point is out of reach.
        """
        target = finite_vector("position_cm", position_cm)
        axis = _unit("insertion_axis", self.frame.insertion_axis)
        bend0 = _unit("bend_direction", self.frame.bend_direction)
        relative_m = (target - np.asarray(self.frame.origin_cm, dtype=float)) / M_TO_CM
        axial_world = float(relative_m @ axis)
        radial_vector = relative_m - axial_world * axis
        lateral = float(np.linalg.norm(radial_vector))
        length = self.params.length_m
        rotation_deg = 0.0
        if lateral > 1e-12:
            rotation_deg = math.degrees(
                math.atan2(float(np.cross(bend0, radial_vector) @ axis), float(bend0 @ radial_vector))
            )
        theta = _bend_for_lateral(lateral / length)
        axial_arc = length * (math.sin(theta) / theta if theta > 1e-12 else 1.0)
        translation_mm = (axial_world - axial_arc) * 1000.0
        knob_deg = math.degrees(theta) / self.ideal_gain
        return translation_mm, rotation_deg, knob_deg


_MAX_LATERAL_BEND_RAD = 2.3311223704144226  # argmax of (1 - cos t) / t


def _bend_for_lateral(lateral_over_length: float) -> float:
    """Bend angle t in [0, 2.33] rad with (1 - cos t) / t = lateral / L (bisection)."""
    peak = (1.0 - math.cos(_MAX_LATERAL_BEND_RAD)) / _MAX_LATERAL_BEND_RAD
    if lateral_over_length > peak + 1e-12:
        raise CatheterParameterError(
            f"position_cm: lateral offset {lateral_over_length:.3f} L exceeds the reach of the bending section "
            f"({peak:.3f} L)"
        )
    lo, hi = 0.0, _MAX_LATERAL_BEND_RAD
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        if (1.0 - math.cos(mid)) / mid < lateral_over_length if mid > 0 else True:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)
