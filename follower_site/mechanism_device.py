"""The follower as handler + grip-insert-release feeder: the sequencer driving a microcontroller.

:class:`MechanismFollowerDevice` implements :class:`~follower_site.device.FollowerDevice` (and
:class:`~follower_site.device.MechanismReporting`). Setpoints from the follower loop become the
sequencer's target; each ``update(now)`` advances the board (simulated: :class:`McuSim`), reads it,
steps the sequencer and sends the new drive targets and gripper commands. It is the follower
site's default device.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field, replace

import msgspec

from follower_site import sequencer as seq
from follower_site.device import FollowerMcu
from follower_site.drives import (
    CART_T,
    FEEDER_R,
    HANDLER_B,
    HANDLER_R,
    HANDLER_T,
    PAPER_STROKE_MM,
    FollowerDrives,
    reference_speed_limits,
)
from follower_site.mcu_sim import McuConfig, McuSim
from follower_site.sim_device import LagFollowerDevice
from telecath.core.errors import UserError
from telecath.core.joints import DOF_NAMES, Forces, JointLimits, Joints
from telecath.core.units import parse_positive_float


@dataclass(frozen=True)
class MechanismConfig:
    """Geometry, drives and sequencing of the follower mechanism."""

    drives: FollowerDrives = field(default_factory=FollowerDrives)
    stroke_mm: float = PAPER_STROKE_MM
    limits: JointLimits = JointLimits()
    mcu_rate_hz: float = 1000.0
    sequencer: seq.SequencerConfig | None = None  # None: defaults with this stroke and these limits

    def __post_init__(self):
        if not (math.isfinite(self.stroke_mm) and self.stroke_mm > 0):
            raise ValueError(f"mechanism: stroke_mm must be > 0, got {self.stroke_mm!r}")
        ref = reference_speed_limits(self.drives)
        for name, limit, allowed in zip(DOF_NAMES, self.limits.max_speed.as_tuple(), ref):
            if limit > allowed + 1e-9:
                raise ValueError(
                    f"mechanism: limits.max_speed.{name} = {limit:g} exceeds what the drives that move "
                    f"together can follow ({allowed:.3g}); lower it (see drives.reference_speed_limits)")
        cart_safe = self.drives.cart_T.safe_speed
        sc = self.sequencer_config()
        if sc.cart_return_speed > cart_safe:
            raise ValueError(f"mechanism: cart_return_speed exceeds the cart's safe speed {cart_safe:.3g} mm/s")
        if sc.cart_accel != sc.max_accel.T_mm:  # the board brakes each drive's stale target at its own rate
            raise ValueError(f"mechanism: sequencer.cart_accel ({sc.cart_accel:g}) must equal max_accel.T_mm "
                             f"({sc.max_accel.T_mm:g}): after a host stall the board brakes the cart's and the "
                             "handler's targets at these, and while both grip the shaft they must stop together")

    def sequencer_config(self) -> seq.SequencerConfig:
        if self.sequencer is not None:
            return replace(self.sequencer, stroke_mm=self.stroke_mm, limits=self.limits)
        return seq.SequencerConfig(stroke_mm=self.stroke_mm, limits=self.limits,
                                   cart_return_speed=min(40.0, self.drives.cart_T.safe_speed))

    def mcu_config(self) -> McuConfig:
        """The board's config, with its stale-target braking matched to the sequencer's references."""
        sc = self.sequencer_config()
        a = sc.max_accel
        return McuConfig(rate_hz=self.mcu_rate_hz, drives=self.drives, stroke_mm=self.stroke_mm,
                         stale_decel=(a.T_mm, a.R_deg, a.B_deg, sc.cart_accel, a.R_deg),
                         extrapolation_s=sc.extrapolation_s)

    @classmethod
    def consistent(cls, drives: FollowerDrives = FollowerDrives(), stroke_mm: float = PAPER_STROKE_MM,
                   limits: JointLimits = JointLimits(), **kwargs) -> "MechanismConfig":
        """A config whose speed limits are lowered (never raised) to what the drives can follow."""
        ref = reference_speed_limits(drives)
        speeds = Joints.of(min(a, b) for a, b in zip(limits.max_speed.as_tuple(), ref))
        return cls(drives=drives, stroke_mm=stroke_mm, limits=msgspec.structs.replace(limits, max_speed=speeds), **kwargs)


FAULT_LOG_KEPT = 100  # the newest mechanism faults kept for the summary (all are counted)
VELOCITY_FILTER_HZ = 40.0  # the shaft velocity the loads see, from the handler's encoders


class MechanismFollowerDevice:
    """Handler + feeder behind the sequencer. Call :meth:`home` before the loop starts."""

    def __init__(self, config: MechanismConfig = MechanismConfig(), mcu: FollowerMcu | None = None,
                 loads=None, sensors=None):
        """loads: what the catheter meets (``loads(now, q, qd) -> Forces``, true values: e.g.
        :class:`follower_site.rod_worker.LiveCatheter`); sensors: what reads them
        (:class:`follower_site.load_cell.ForceSensors`). Without loads the mechanism senses nothing."""
        self.config = config
        self.loads = loads
        self.sensors = sensors
        self.environment = getattr(loads, "environment", None)  # the vessel, for views (shape.wall_of)
        self._true_force = self._sensed_force = Forces.ZERO
        self._prev_q: tuple[float, Joints] | None = None
        self._qd = Joints.ZERO
        self.seq_config = config.sequencer_config()
        self.mcu: FollowerMcu = mcu if mcu is not None else McuSim(config.mcu_config())
        self._offset: float | None = None  # device time = mcu time: the board's clock runs on from homing
        self._reading = self.mcu.read()
        self._state: seq.SequencerState | None = None
        self._target = Joints.of(self._reading.position[:3])
        self._min_closed: int | None = None
        self._max_strain = 0.0
        self._max_twist = 0.0
        self._fault_log: deque[dict] = deque(maxlen=FAULT_LOG_KEPT)
        self._fault_count = 0

    # ------------------------------------------------------------------ homing
    def home(self, timeout_s: float = 120.0) -> None:
        """Run the board's homing routine; the sequencer starts at rest with the forward gripper closed."""
        if not self.mcu.home(timeout_s):
            faults = ", ".join(self.mcu.read().faults) or "timeout"
            raise RuntimeError(f"follower homing failed: {faults}")
        self._reading = self.mcu.read()
        self._state = seq.initial_state(self._reading, self.seq_config)
        self._target = Joints.of(self._reading.position[:3])
        self._offset = None

    @property
    def homed(self) -> bool:
        return self._state is not None

    # ------------------------------------------------------------------ FollowerDevice
    def measured_js(self) -> Joints:
        p = self._reading.position
        return Joints(p[HANDLER_T], p[HANDLER_R], p[HANDLER_B])

    def setpoint_js(self) -> Joints:
        return self._target

    def servo_jp(self, setpoint: Joints) -> None:
        if self._state is not None and self._state.phase != seq.Phase.HOLD:
            self._target = self.config.limits.clamp(setpoint)

    def hold(self) -> None:
        if self._state is None:
            return
        self._state = seq.hold(self._state, self._reading.t, "commanded")
        self._target = self.measured_js()

    def measured_jf(self) -> Forces:
        """The sensors' reading: the load cell at the feeder's gripping point (T) and the handler's
        torque estimates (R, B); zero without loads."""
        return self._sensed_force

    def force_jump_bounds(self) -> tuple[float, float, float]:
        """The largest sensed force step not due to this tick's motion, per DOF in port units (N, N·m):
        friction reversals of the loads plus the sensors' quantum and noise (6 sigma). The coupling's
        follower port plans with it (``follower_site.haptics.params_for_device``)."""
        loads = getattr(self.loads, "friction_jump", None)
        friction = loads() if loads is not None else (0.0, 0.0, 0.0)
        sensor = self.sensors.jump() if self.sensors is not None else (0.0, 0.0, 0.0)
        return tuple(f + s for f, s in zip(friction, sensor))

    def true_jf(self) -> Forces:
        """The model's true loads on the catheter (for reports: sensed vs true)."""
        return self._true_force

    def step_fraction(self, dt: float) -> float:
        """The fraction of its setpoint error the handler closes in one tick of dt seconds.

        The board's P loop at kp = 1/(4τ) around each drive's lag τ is critically damped: a double
        pole at 1/(2τ). The slowest handler drive sets it (what the coupling may plan on)."""
        tau = max(self.config.drives.handler_T.tau_s, self.config.drives.handler_R.tau_s,
                  self.config.drives.handler_B.tau_s)
        return 1.0 - math.exp(-dt / (2.0 * tau))

    def update(self, now: float) -> None:
        if self._offset is None:
            self._offset = self._reading.t - now
        self.mcu.step_to(now + self._offset)
        self._reading = self.mcu.read()
        if self.loads is not None:
            self._sense(now)

    def _sense(self, now: float) -> None:
        q = self.measured_js()
        prev, self._prev_q = self._prev_q, (now, q)
        if prev is None or now <= prev[0]:
            qd = Joints.ZERO
        else:
            raw = ((a - b) / (now - prev[0]) for a, b in zip(q.as_tuple(), prev[1].as_tuple()))
            k = 1.0 - math.exp(-2.0 * math.pi * VELOCITY_FILTER_HZ * (now - prev[0]))  # encoder counts -> smooth
            qd = Joints.of(old + (new - old) * k for old, new in zip(self._qd.as_tuple(), raw))
        self._qd = qd
        self._true_force = self.loads.loads(now, q, qd)
        self._sensed_force = self.sensors.sense(now, self._true_force) if self.sensors is not None else self._true_force

    def write(self, now: float) -> None:
        """Run the feeder's sequencer on this tick's reading and setpoint (or HOLD) and send the
        board its targets."""
        state, reading = self._state, self._reading
        if state is None:
            return
        before = state.faults
        state, out = seq.step(state, reading, self._target, self.seq_config)
        self._state = state
        self.mcu.set_targets(out.position, out.velocity, out.accel)
        self.mcu.set_grippers(out.cart_closed, out.forward_closed)
        if state.faults != before:
            for name in state.faults[len(before):]:
                self._log_fault(reading.t, name)
            self._target = self.measured_js()
        if state.phase == seq.Phase.HOLD:  # where the brakes are taking it
            self._target = Joints(state.T.p, state.R.p, state.B.p)
        closed = seq.grippers_holding(reading)
        self._min_closed = closed if self._min_closed is None else min(self._min_closed, closed)
        self._max_strain = max(self._max_strain, abs(state.strain_mm))
        self._max_twist = max(self._max_twist, abs(state.twist_deg))

    def close(self) -> None:
        if self.loads is not None and hasattr(self.loads, "close"):
            self.loads.close()

    def _log_fault(self, t: float, name: str) -> None:
        phase = self._state.phase.value if self._state is not None else "NOT_HOMED"
        self._fault_log.append({"t": round(t, 4), "fault": name, "phase": phase})
        self._fault_count += 1

    # ------------------------------------------------------------------ MechanismReporting
    @property
    def state(self) -> seq.SequencerState | None:
        return self._state

    @property
    def reading(self):
        return self._reading

    def faults(self) -> list[str]:
        return list(self._state.faults) if self._state is not None else ["not_homed"]

    def resume(self) -> None:
        if self._state is not None:
            self._state = seq.resume(self._state, self._reading.t)
            self._target = self.measured_js()

    def feeder_status(self) -> dict:
        s, r = self._state, self._reading
        grippers = r.grippers
        return {
            "phase": s.phase.value if s is not None else "NOT_HOMED",
            "cart_gripper": grippers[0].value,
            "forward_gripper": grippers[1].value,
            "cart_mm": round(r.position[CART_T], 4),
            "feeder_R_deg": round(r.position[FEEDER_R], 4),
            "strain_mm": round(s.strain_mm, 4) if s is not None else 0.0,
            "rotation_desync_deg": round(s.twist_deg, 4) if s is not None else 0.0,
            "strokes": s.strokes if s is not None else 0,
            "regrips": s.regrips if s is not None else 0,
            "homing": r.homing.value,
            "faults": self.faults(),
        }

    def feeder_summary(self) -> dict:
        s = self._state
        return {
            "strokes": s.strokes if s is not None else 0,
            "regrips": s.regrips if s is not None else 0,
            "min_grippers_closed": self._min_closed,
            "max_shaft_strain_mm": round(self._max_strain, 4),
            "max_rotation_desync_deg": round(self._max_twist, 4),
            "faults": list(self._fault_log),
            "fault_count": self._fault_count,
            "phase": s.phase.value if s is not None else "NOT_HOMED",
            "stroke_mm": round(self.config.stroke_mm, 4),
            "limits": {"max_strain_mm": self.seq_config.max_strain_mm,
                       "max_rotation_desync_deg": self.seq_config.max_twist_deg},
        }


__all__ = ["MechanismFollowerDevice", "MechanismConfig"]


# --------------------------------------------------------------------------- CLI glue (telecath follower)
DEVICE_KINDS = ("mechanism", "lag")
SIM_START = (1.0, -3.0, 0.0, 0.5, -2.0)  # where the simulated mechanism powers up (true T, R, B, cart, feeder R)


def add_arguments(parser) -> None:
    g = parser.add_argument_group("follower mechanism")
    g.add_argument("--follower-device", type=_device_kind, default="mechanism",
                   metavar="{mechanism,lag,serial:PATH[,baud=N]}",
                   help="mechanism: handler + grip-insert-release feeder behind the sequencer (simulated board); "
                        "lag: first-order lag per joint; serial:PATH: the mechanism on a real or emulated board "
                        "(docs/serial.md) (default mechanism)")
    g.add_argument("--stroke-mm", metavar="MM",
                   help=f"feeder cart stroke (default {PAPER_STROKE_MM:g} = 137.8 mm rack - 35 mm cart)")
    g.add_argument("--cart-mm-per-rev", metavar="MM",
                   help="cart travel per pinion revolution (default 34.56: 22 teeth, module 0.5; the paper's table "
                        "says 1.86, see docs/follower.md); speed limits drop to what the cart can follow")


def _device_kind(text: str) -> str:
    if text in DEVICE_KINDS or text.startswith("serial:"):
        return text
    raise UserError(f"--follower-device: expected mechanism, lag or serial:PATH[,baud=N], got {text!r}")


def _positive(text: str | None, flag: str) -> float | None:
    return None if text is None else parse_positive_float(text, flag)


def config_from_args(args, limits: JointLimits = JointLimits()) -> MechanismConfig:
    stroke = _positive(getattr(args, "stroke_mm", None), "--stroke-mm") or PAPER_STROKE_MM
    if stroke > 200:
        raise UserError(f"--stroke-mm: {stroke:g} mm is longer than the feeder (rack {137.8} mm)")
    drives = FollowerDrives()
    mm_per_rev = _positive(getattr(args, "cart_mm_per_rev", None), "--cart-mm-per-rev")
    if mm_per_rev is not None:
        drives = drives.with_cart_mm_per_rev(mm_per_rev)
    try:
        return MechanismConfig.consistent(drives=drives, stroke_mm=stroke, limits=limits)
    except ValueError as exc:
        raise UserError(str(exc)) from None


def follower_limits(args, limits: JointLimits = JointLimits()) -> JointLimits:
    """The safety gate's joint limits: those of the mechanism when it is the device."""
    if getattr(args, "follower_device", "mechanism") != "mechanism":
        return limits
    return config_from_args(args, limits).limits


def device_from_args(args, limits: JointLimits, fallback):
    """The mechanism (homed) in place of a plain lag follower, unless ``--follower-device lag``."""
    if getattr(args, "follower_device", "mechanism") != "mechanism" or type(fallback) is not LagFollowerDevice:
        return fallback
    config = config_from_args(args, limits)
    mcu = McuSim(config.mcu_config(), initial=SIM_START)
    device = MechanismFollowerDevice(config, mcu)
    device.home()
    return device
