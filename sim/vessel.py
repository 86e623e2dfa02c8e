"""A vessel the follower's catheter moves in: a compliant end wall, the introducer and the lumen.

Three passive elements, what the mechanism and the rod model see (SI inside, interface units at
the boundary: T mm, R and B deg, forces T N and R/B mN·m, negative when resisting +motion):

* :class:`VesselWall` - a compliant plane across the insertion axis at follower T
  ``position_mm`` (the cardiac wall the tip is pushed into): a unilateral spring-damper
  (100-2000 N/m, never pulls) along the axis and Coulomb friction (regularized) across it. It
  loads the rod **at the tip**: :func:`step_rod_in_vessel` solves it implicitly inside the
  BDF-alpha step, so a catheter pushed past its buckling load (about 0.2 N for the free
  active section) bends and slides along the wall instead of chattering.
* :class:`Introducer` - the sheath's hemostatic valve: Coulomb plus viscous friction on
  the shaft in translation and rotation (insertion friction; what the master feels in free
  space).
* :class:`Lumen` - the shaft's friction along the vessel, proportional to the inserted length
  (the load along the shaft behind the active section).

:class:`VesselEnvironment` sums them for the mechanism's sensors. Every element only stores
or dissipates energy (the wall is a spring-damper, frictions oppose the velocity).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from sim.tissue import WALL_STIFFNESS_RANGE_N_PER_M, KnobLoad
from telecath.core.joints import Forces, Joints

DEFAULT_WALL_FRICTION = 0.1  # wet endothelium on a polymer tip (low; hydrophilic coatings go lower)
FRICTION_SMOOTHING_M_S = 1e-2  # Coulomb friction is regularized as mu N tanh(|v| / this)


def _coulomb(coulomb: float, viscous: float, v: float, smoothing: float) -> float:
    """Friction opposing v: viscous plus Coulomb regularized by tanh(v / smoothing)."""
    return -(viscous * v + coulomb * math.tanh(v / smoothing))


@dataclass(frozen=True)
class VesselWall:
    """A compliant plane across the insertion axis at follower T ``position_mm``."""

    position_mm: float = 10.0
    stiffness_n_per_m: float = 1000.0
    damping_n_s_per_m: float = 0.5
    friction_coefficient: float = DEFAULT_WALL_FRICTION

    def __post_init__(self) -> None:
        lo, hi = WALL_STIFFNESS_RANGE_N_PER_M
        if not (math.isfinite(self.stiffness_n_per_m) and lo <= self.stiffness_n_per_m <= hi):
            raise ValueError(f"vessel wall: stiffness must be in [{lo:g}, {hi:g}] N/m, got {self.stiffness_n_per_m!r}")
        for name in ("damping_n_s_per_m", "friction_coefficient"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"vessel wall: {name} must be >= 0, got {value!r}")
        if not math.isfinite(self.position_mm):
            raise ValueError(f"vessel wall: position_mm must be finite, got {self.position_mm!r}")

    def normal_force_n(self, penetration_m: np.ndarray, normal_velocity_m_s: np.ndarray) -> np.ndarray:
        """Force along the insertion axis on the tip (N, <= 0) for penetrations (k,) m and their
        rates (k,) m/s: -(k d + c v) while d > 0, never pulling."""
        push = self.stiffness_n_per_m * penetration_m + self.damping_n_s_per_m * normal_velocity_m_s
        return -np.where(penetration_m > 0, np.maximum(push, 0.0), 0.0)

    def tip_force_rod(self, tip_m: np.ndarray, tip_velocity_m_s: np.ndarray, wall_z_m: float,
                      wall_velocity_m_s: float) -> np.ndarray:
        """Wall force on the tip (k, 3) N in the rod's base frame (z = the insertion axis) for tip
        positions and velocities (k, 3) in that frame; the wall at z = ``wall_z_m`` moving at
        ``wall_velocity_m_s`` relative to the base (the base moves with the shaft)."""
        tip_m = np.atleast_2d(tip_m)
        vel = np.atleast_2d(tip_velocity_m_s)
        normal = self.normal_force_n(tip_m[:, 2] - wall_z_m, vel[:, 2] - wall_velocity_m_s)
        lateral = vel[:, 0:2]
        speed = np.sqrt(np.sum(lateral * lateral, axis=1))
        # mu |N| along -v, regularized: tanh(|v|/vs)/|v| -> 1/vs at rest (smooth for the shooting Newton)
        gain = np.where(speed > 1e-12, np.tanh(speed / FRICTION_SMOOTHING_M_S) / np.maximum(speed, 1e-12),
                        1.0 / FRICTION_SMOOTHING_M_S)
        friction = -(self.friction_coefficient * np.abs(normal) * gain)[:, None] * lateral
        return np.concatenate([friction, normal[:, None]], axis=1)


@dataclass(frozen=True)
class Introducer:
    """The sheath's valve around the shaft: friction in translation (N) and rotation (mN·m)."""

    coulomb_n: float = 0.1
    viscous_n_s_per_m: float = 1.0
    rotation_coulomb_mnm: float = 0.05
    rotation_viscous_mnm_s_per_rad: float = 0.05
    smoothing_mm_s: float = 1.0
    smoothing_deg_s: float = 2.0

    def __post_init__(self) -> None:
        for name, value in vars(self).items():
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"introducer: {name} must be >= 0, got {value!r}")
        if self.smoothing_mm_s <= 0 or self.smoothing_deg_s <= 0:
            raise ValueError("introducer: smoothing speeds must be > 0")

    def forces(self, qd: Joints) -> tuple[float, float]:
        """(T N, R mN·m) opposing the shaft's velocity ``qd`` (mm/s, deg/s)."""
        t = _coulomb(self.coulomb_n, self.viscous_n_s_per_m * 1e-3, qd.T_mm, self.smoothing_mm_s)
        w = math.radians(qd.R_deg)
        r = _coulomb(self.rotation_coulomb_mnm, self.rotation_viscous_mnm_s_per_rad, w,
                     math.radians(self.smoothing_deg_s))
        return t, r


@dataclass(frozen=True)
class Lumen:
    """Friction of the shaft along the vessel: Coulomb, ``coulomb_n_per_m`` per metre inserted
    beyond ``start_mm`` (follower T); R: the same per-length rule about the shaft (mN·m/m)."""

    start_mm: float = 0.0
    coulomb_n_per_m: float = 0.5
    rotation_coulomb_mnm_per_m: float = 0.2
    smoothing_mm_s: float = 1.0
    smoothing_deg_s: float = 2.0

    def forces(self, q: Joints, qd: Joints) -> tuple[float, float]:
        inserted_m = max(0.0, (q.T_mm - self.start_mm) * 1e-3)
        t = -self.coulomb_n_per_m * inserted_m * math.tanh(qd.T_mm / self.smoothing_mm_s)
        r = -self.rotation_coulomb_mnm_per_m * inserted_m * math.tanh(qd.R_deg / self.smoothing_deg_s)
        return t, r


@dataclass
class VesselEnvironment:
    """The vessel as the follower's mechanism meets it: wall, introducer, lumen, knob load."""

    wall: VesselWall = field(default_factory=VesselWall)
    introducer: Introducer = field(default_factory=Introducer)
    lumen: Lumen = field(default_factory=Lumen)
    knob: KnobLoad | None = field(default_factory=KnobLoad)

    def shaft_forces(self, q: Joints, qd: Joints) -> Forces:
        """What the shaft behind the active section feels (introducer + lumen) and the knob's load."""
        t_int, r_int = self.introducer.forces(qd)
        t_lum, r_lum = self.lumen.forces(q, qd)
        b = self.knob.torque_mnm(q.B_deg) if self.knob is not None else 0.0
        return Forces(t_int + t_lum, r_int + r_lum, b)

    def quasi_static_tip_force_n(self, tip_axial_mm: float, tip_axial_velocity_mm_s: float) -> float:
        """The wall's axial force on a tip at follower-T ``tip_axial_mm`` (N, <= 0), as if the active
        section were rigid (the tip-map fallback: no rod model to bend under the load)."""
        d = np.array([(tip_axial_mm - self.wall.position_mm) * 1e-3])
        return float(self.wall.normal_force_n(d, np.array([tip_axial_velocity_mm_s * 1e-3]))[0])


# --------------------------------------------------------------------------- the rod against the wall
def step_rod_in_vessel(model, state, loads, wall: VesselWall, wall_z_m: float, wall_velocity_m_s: float):
    """One BDF-alpha step of ``model`` (:class:`sim.catheter.dynamics.CatheterDynamics`) from ``state``
    with the wall's tip force solved implicitly: the tip condition of the model's solver (multiple or
    single shooting) is n(L) = F_tip + F_wall(p(L), v(L)) at the new time, so contact needs no
    smaller time step. ``wall_z_m``: the wall in the rod's base frame (its z is the insertion axis);
    ``wall_velocity_m_s``: the wall's velocity relative to the base (minus the shaft's).

    Returns (new state, wall force on the tip (3,) N in the base frame)."""

    def wall_force(tip):  # tip (k, 3, 8): [p, R, n, m, q, w]
        if np.all(tip[:, 2, 0] <= wall_z_m):  # no tip reaches the wall: no normal force, so no friction
            return np.zeros((tip.shape[0], 3))
        velocity = np.einsum("kij,kj->ki", tip[:, :, 1:4], tip[:, :, 6])  # body -> base frame
        return wall.tip_force_rod(tip[:, :, 0], velocity, wall_z_m, wall_velocity_m_s)

    new = model.step(state, loads, tip_force=wall_force)
    return new, wall_force(new.nodes[-1][None])[0]


def _rates(model, state, previous_aux: np.ndarray) -> np.ndarray:
    """x_t at ``state``'s time (n, S, 3, 4), recovered from its BDF-alpha history and the aux one
    step earlier (history = c1 x_i + c2 x_i-1 + d1 x_t,i; at rest x_i-1 = x_i gives x_t = 0)."""
    if model.d1 == 0.0:  # BDF2 (alpha = 0) keeps no rate in its history: the backward difference
        return (state.aux - previous_aux) / model.dt
    return (state.history - model.c1 * state.aux - model.c2 * previous_aux) / model.d1


def _with_history(model, state, aux_before: np.ndarray, rates: np.ndarray):
    """``state`` re-expressed for ``model``'s time step: its history from x now, x one of the
    model's steps earlier (``aux_before``) and x_t now."""
    history = model.c1 * state.aux + model.c2 * aux_before + model.d1 * rates
    return dataclasses.replace(state, dt=model.dt, history=history)


def substep_rod_in_vessel(model, fine_model, state, previous_aux: np.ndarray, loads, wall: VesselWall,
                          wall_z_from_m: float, wall_z_to_m: float, wall_velocity_m_s: float):
    """One of ``model``'s steps as m = model.dt / fine_model.dt steps of ``fine_model`` (the same
    rod, a shorter dt), the wall moving linearly from ``wall_z_from_m`` to ``wall_z_to_m``: for a
    snap-through (the tip breaking loose from the wall's friction) faster than one step, where
    the shooting does not converge at dt. ``previous_aux``: the aux of the state one step of
    ``model`` before ``state`` (``state.aux`` at rest). The BDF-alpha history is carried over
    through x_t (first order in the changed step), so the coarse stepping goes on afterwards.

    Returns (new state for ``model``, wall force on the tip (3,) N, fine steps taken)."""
    m = int(round(model.dt / fine_model.dt))
    if m < 2 or abs(m * fine_model.dt - model.dt) > 1e-12:
        raise ValueError(f"substeps: fine dt must divide dt into >= 2 steps, got {model.dt!r} / {fine_model.dt!r}")
    rates = _rates(model, state, previous_aux)
    start_aux = state.aux
    fine = _with_history(fine_model, state, state.aux - fine_model.dt * rates, rates)
    previous_nodes = None if state.previous_nodes is None else state.nodes - (state.nodes - state.previous_nodes) / m
    fine = dataclasses.replace(fine, previous_base_wrench=state.base_wrench
                               - (state.base_wrench - state.previous_base_wrench) / m,
                               previous_nodes=previous_nodes, earlier_nodes=None)
    before = start_aux
    force = np.zeros(3)
    for i in range(1, m + 1):
        wall_z = wall_z_from_m + (wall_z_to_m - wall_z_from_m) * i / m
        before = fine.aux
        fine, force = step_rod_in_vessel(fine_model, fine, loads, wall, wall_z, wall_velocity_m_s)
    rates = _rates(fine_model, fine, before)
    coarse = _with_history(model, fine, start_aux, rates)
    # the predictor (2 x_now - x_before) extrapolates one coarse step from here
    return dataclasses.replace(coarse, previous_base_wrench=state.base_wrench, previous_nodes=state.nodes,
                               earlier_nodes=None), force, m


__all__ = ["VesselWall", "Introducer", "Lumen", "VesselEnvironment", "step_rod_in_vessel", "substep_rod_in_vessel"]
