"""The physical master as a simulation: three axes with inertia, friction, reaction-motor limits
and encoder quantization, a foot pedal, driven by a simulated operator's hand.

Implements :class:`master_site.device.MasterDevice`. Parameters come from the paper's
``tab:motors`` (master columns): translation by a gearless Maxon A32 through a pulley and
cord (stall 153 mN·m, 0.72 deg per count), rotation by an N20 150:1 (stall 127 mN·m,
0.086 deg), the knob by an N20 100:1 (stall 68.6 mN·m, 0.13 deg). The pulley radius,
masses, inertias and friction are not in the paper: they are assumptions, stated below.

The axes are integrated semi-implicitly in SI units with sub-steps of at most
``max_substep_s``; the rendered force is held between ``servo_jf`` calls (zero-order hold).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from master_site.encoder import DEFAULT_WINDOW_S, EncoderFit
from telecath.core.coupling import FORCE_SI, POSITION_SI
from telecath.core.joints import Forces, Joints

PULLEY_RADIUS_M = 0.006  # capstan of the translation cord (assumed)
MAXON_A32_STALL_NM = 0.153
N20_150_STALL_NM = 0.127
N20_100_STALL_NM = 0.0686


@dataclass(frozen=True)
class AxisParams:
    """One master axis, SI: inertia (kg or kg·m²), friction (N or N·m; viscous per m/s or rad/s),
    force limit (N or N·m), encoder count (m or rad), travel (m or rad, None: unlimited)."""

    inertia: float
    viscous: float
    coulomb: float
    coulomb_smoothing: float  # velocity (SI) over which Coulomb friction ramps in (tanh)
    force_limit: float
    count: float
    travel: tuple[float, float] | None = None
    stop_stiffness: float = 0.0  # end stops: spring-damper beyond the travel (passive)
    stop_damping: float = 0.0

    def __post_init__(self) -> None:
        if not (self.inertia > 0 and self.count > 0 and self.force_limit > 0):
            raise ValueError("axis: inertia, count and force_limit must be > 0")


TRANSLATION = AxisParams(
    inertia=0.25 + 4.1e-6 / PULLEY_RADIUS_M ** 2,  # handle assembly on the rail + reflected A32 rotor
    viscous=1.0, coulomb=0.15, coulomb_smoothing=2e-3,
    force_limit=MAXON_A32_STALL_NM / PULLEY_RADIUS_M,  # 25.5 N
    count=math.radians(0.72) * PULLEY_RADIUS_M,  # 75 µm
    travel=(0.0, 0.050), stop_stiffness=5000.0, stop_damping=20.0,  # about a third of the follower's 150 mm
)
ROTATION = AxisParams(
    inertia=2.5e-4, viscous=2e-4, coulomb=2e-3, coulomb_smoothing=0.05,  # N20 rotor reflected through 150:1
    force_limit=N20_150_STALL_NM, count=math.radians(0.086),
)
KNOB = AxisParams(
    inertia=1.2e-4, viscous=1e-4, coulomb=1.5e-3, coulomb_smoothing=0.05,  # reflected through 100:1
    force_limit=N20_100_STALL_NM, count=math.radians(0.13),
    travel=(math.radians(-60.0), math.radians(60.0)), stop_stiffness=5.0, stop_damping=0.05,
)
MASTER_AXES: tuple[AxisParams, AxisParams, AxisParams] = (TRANSLATION, ROTATION, KNOB)


def axis_step(p: AxisParams, extra_mass: float, q: float, qd: float, force: float, dt: float) -> tuple[float, float]:
    """Semi-implicit Euler of one axis under an external force (SI); friction and stops are inside.

    Viscous and end-stop damping are taken implicitly, Coulomb friction with its local slope,
    so the step stays stable for small smoothing velocities.
    """
    m = p.inertia + extra_mass
    f = force - p.coulomb * math.tanh(qd / p.coulomb_smoothing)
    slope = p.coulomb / p.coulomb_smoothing / math.cosh(min(qd / p.coulomb_smoothing, 50.0)) ** 2
    damping = p.viscous + slope
    if p.travel is not None:
        lo, hi = p.travel
        if q < lo:
            f += p.stop_stiffness * (lo - q)
            damping += p.stop_damping
        elif q > hi:
            f -= p.stop_stiffness * (q - hi)
            damping += p.stop_damping
    # m (qd' - qd)/dt = f - (viscous + stop damping) qd' - slope (qd' - qd)
    qd_new = (m * qd + dt * (f + slope * qd)) / (m + dt * damping)
    return q + dt * qd_new, qd_new


class HapticMasterDevice:
    """The simulated master device held by a simulated operator (``ImpedanceOperator``).

    ``measured_js`` is quantized to encoder counts; ``measured_jv`` is the slope of the quantized
    positions over the last ``velocity_window_s`` of simulated time (:class:`master_site.encoder.EncoderFit`,
    the estimator the serial driver of the real handle uses).
    ``servo_jf`` clips each DOF to its motor's stall force/torque. Interface units out
    (mm, deg; N, mN·m in).
    """

    def __init__(self, operator, axes: tuple[AxisParams, AxisParams, AxisParams] = MASTER_AXES,
                 initial: Joints = Joints.ZERO, velocity_window_s: float = DEFAULT_WINDOW_S,
                 max_substep_s: float = 2.5e-4):
        self.operator = operator
        self.axes = axes
        self._q = [v * s for v, s in zip(initial.as_tuple(), POSITION_SI)]
        self._qd = [0.0, 0.0, 0.0]
        self._force = [0.0, 0.0, 0.0]
        self._t0: float | None = None
        self._t_last: float | None = None
        self._velocity = EncoderFit(velocity_window_s)
        self._max_substep = max_substep_s
        self._meas = self._quantized()
        self._vel = [0.0, 0.0, 0.0]
        self.last_force = Forces.ZERO
        self.operator_force = (0.0, 0.0, 0.0)
        self.t = 0.0

    # -- MasterDevice
    def measured_js(self) -> Joints:
        return Joints.of(m / s for m, s in zip(self._meas, POSITION_SI))

    def measured_jv(self) -> Joints:
        return Joints.of(v / s for v, s in zip(self._vel, POSITION_SI))

    def pedal_pressed(self) -> bool:
        return self.operator.pedal_pressed(self.t)

    def servo_jf(self, force: Forces) -> None:
        clipped = []
        for f, s, axis in zip(force.as_tuple(), FORCE_SI, self.axes):
            f_si = f * s if math.isfinite(f) else 0.0
            clipped.append(max(-axis.force_limit, min(axis.force_limit, f_si)))
        self._force = clipped
        self.last_force = Forces(*(f / s for f, s in zip(clipped, FORCE_SI)))

    def update(self, now: float) -> None:
        if self._t0 is None:
            self._t0 = self._t_last = now
            return
        dt_total = now - self._t_last
        self._t_last = now
        if dt_total <= 0:
            return
        n = max(1, math.ceil(dt_total / self._max_substep - 1e-9))
        h = dt_total / n
        masses = self.operator.mass
        for _ in range(n):
            self.t += h
            hand = self.operator.force(self.t, self._q, self._qd)
            for i, axis in enumerate(self.axes):
                self._q[i], self._qd[i] = axis_step(axis, masses[i], self._q[i], self._qd[i],
                                                    hand[i] + self._force[i], h)
        self.operator_force = hand
        self._meas = self._quantized()
        self._vel = self._velocity.update(self.t, self._meas)

    def close(self) -> None:
        pass

    # -- simulation truth (for experiments and tests)
    def true_js(self) -> Joints:
        return Joints.of(q / s for q, s in zip(self._q, POSITION_SI))

    def _quantized(self) -> list[float]:
        return [round(q / a.count) * a.count for q, a in zip(self._q, self.axes)]
