"""The follower's microcontroller, simulated with its plant (paper: an Arduino Due running a PID
per motor with a safe velocity range; limit switches on the handler rail; infrared proximity
sensors for the rotational zero of handler and feeder).

What the host exchanges with the board is the :class:`~follower_site.device.FollowerMcu`
interface: position targets with velocity/acceleration feed-forward for the five drives, two
gripper commands, a homing request, and back encoder readings, gripper states, switches and
sensors. Everything else here (true positions, the shaft's strain, fault injection) is the
simulated plant, for tests and the demo.

Drive order everywhere: ``drives.DRIVE_KEYS`` = handler T, handler R, handler B, cart T, feeder R.

Control per drive, at ``rate_hz``: velocity command
``u = v_ff + tau·a_ff + kp·e + ki·∫e + kd·ė`` (e: target − encoder), clamped to ± the drive's
safe speed; the motor's velocity follows ``u`` with a first-order lag ``tau`` and an acceleration
limit. The integrator runs only within a few counts of the target and while ``u`` is not clamped
(anti-windup): it removes static errors (friction, load) without slowing transients. Since the velocity is always a convex
step towards a clamped command, it never leaves the safe range.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from follower_site.device import SWITCHES, GripState, HomingPhase, McuReading
from follower_site.drives import (
    CART_T,
    DRIVE_KEYS,
    FEEDER_R,
    HANDLER_B,
    HANDLER_R,
    HANDLER_T,
    PAPER_STROKE_MM,
    FollowerDrives,
    gripper_step,
)

GRIPPERS: tuple[str, str] = ("cart", "forward")
CART, FORWARD = 0, 1
MAX_TICKS_PER_STEP = 200  # simulated per step; a longer host stall skips the rest (the drives are at rest by then)


@dataclass(frozen=True)
class SwitchLayout:
    """Where switches and sensors sit, in the calibrated joint coordinates (mm, deg)."""

    handler_rear_mm: float = -2.0  # the handler's soft range is [0, 150] mm (JointLimits)
    handler_front_mm: float = 152.0
    cart_rear_mm: float = -1.5  # the cart's range is [0, stroke]
    cart_front_margin_mm: float = 1.5  # front switch at stroke + this
    proximity_width_deg: float = 5.0  # the sensor sees its target over [0, width) degrees (mod 360)


@dataclass(frozen=True)
class McuConfig:
    rate_hz: float = 1000.0
    drives: FollowerDrives = field(default_factory=FollowerDrives)
    stroke_mm: float = PAPER_STROKE_MM
    switches: SwitchLayout = SwitchLayout()
    # Integral and derivative gains default to 0: the simulated plant has no load to reject, and an
    # integrator on a 28-pulse encoder hunts by a count at rest. Set them for a plant with friction.
    ki_over_kp: float = 0.0  # integral gain as a multiple of kp (1/s)
    integral_band_counts: float = 10.0  # integrate only this close to the target (no windup in transients)
    kd_s: float = 0.0  # derivative gain × kp (s); the velocity lag already damps the loop
    homing_speed: tuple[float, float, float, float, float] = (5.0, 20.0, 0.0, 5.0, 20.0)
    # a late host's last target brakes at this (pairs equal: T with cart, handler R with feeder R)
    stale_decel: tuple[float, float, float, float, float] = (1000.0, 1500.0, 2000.0, 1000.0, 1500.0)
    extrapolation_s: float = 0.005  # then a target not refreshed by the host brakes to a stop
    homing_phase_timeout_s: float = 40.0  # per homing phase (T seek covers the whole rail at 5 mm/s)

    def __post_init__(self):
        if not (self.rate_hz > 0 and math.isfinite(self.rate_hz)):
            raise ValueError(f"mcu: rate_hz must be > 0, got {self.rate_hz!r}")
        if not self.stroke_mm > 0:
            raise ValueError(f"mcu: stroke_mm must be > 0, got {self.stroke_mm!r}")

    @property
    def kp(self) -> np.ndarray:
        """Proportional gain per drive (1/s): critical damping of the P loop around the lag tau."""
        return 1.0 / (4.0 * self.drives.array("tau_s"))


@dataclass(frozen=True)
class PlantTruth:
    """Ground truth of the simulated plant (what tests check the sequencer against)."""

    position: np.ndarray  # (5,)
    velocity: np.ndarray  # (5,)
    gripper_position: np.ndarray  # (2,) 0 open … 1 closed
    holding: tuple[bool, bool]  # pad in contact with the shaft (cart, forward)
    strain_mm: float  # signed shaft length change between the handler and the gripping point(s), + stretch
    twist_deg: float  # handler − feeder rotation change since the shaft was loaded


class McuSim:
    """Fixed-rate simulated board + plant. Implements :class:`follower_site.device.FollowerMcu`."""

    def __init__(self, config: McuConfig = McuConfig(), initial: np.ndarray | None = None):
        self.config = config
        drives = config.drives
        self.dt = 1.0 / config.rate_hz
        self._drives = drives.as_tuple()
        self._res = drives.array("resolution")
        self._safe = drives.array("safe_speed")
        self._tau = drives.array("tau_s")
        self._alpha = 1.0 - np.exp(-self.dt / self._tau)
        self._amax_dt = drives.array("max_accel") * self.dt
        self._kp = config.kp
        self._ki = self._kp * config.ki_over_kp
        self._kd = self._kp * config.kd_s
        self._band = config.integral_band_counts * self._res
        self._use_i, self._use_d = bool(np.any(self._ki)), bool(np.any(self._kd))
        self._any_stalled = False
        self._stale_decel = np.array(config.stale_decel, dtype=float)
        # plant
        self.x = np.zeros(5) if initial is None else np.array(initial, dtype=float)
        self.v = np.zeros(5)
        self._zero = self.x.copy()  # encoders read 0 at power-on
        self.grip_pos = np.zeros(2)
        self.grip_cmd = np.array([False, False])
        # controller
        self.target = np.zeros(5)
        self.v_ff = np.zeros(5)
        self.a_ff = np.zeros(5)
        self._integral = np.zeros(5)
        self._prev_e = np.zeros(5)
        self._saturated = np.zeros(5, dtype=bool)
        self.t: float | None = None
        self._t_set = 0.0
        self._lead = 0.0
        self.lost_ticks = 0
        self.homing = HomingPhase.NOT_HOMED
        self._homing_since = 0.0
        self._homed_axes = np.zeros(5, dtype=bool)
        self.faults: list[str] = []
        # fault injection (sim only)
        self._jammed = np.array([False, False])
        self._stalled = np.zeros(5, dtype=bool)
        self._forced_switch: dict[str, bool] = {}
        # shaft ground truth
        self._holding = (False, False)
        self._anchor: list[tuple[float, float] | None] = [None, None]  # (h, c) at contact onset
        self._both_anchor_c: float | None = None
        self._twist_anchor: float | None = None
        self.target[:] = self._encoder()

    # ------------------------------------------------------------------ host interface
    def set_targets(self, position, velocity=None, accel=None, lead_s: float = 0.0) -> None:
        """New targets; between two of them the board extrapolates along velocity and acceleration.

        ``lead_s``: how long ago (s) the host planned them (a setpoint that waited for this tick):
        they start that far along their extrapolation (at most ``extrapolation_s``), and a stale
        target still brakes ``extrapolation_s`` after it arrived."""
        self.target = np.array(position, dtype=float)
        self.v_ff = np.zeros(5) if velocity is None else np.array(velocity, dtype=float)
        self.a_ff = np.zeros(5) if accel is None else np.array(accel, dtype=float)
        self._lead = min(max(lead_s, 0.0), self.config.extrapolation_s)
        self._t_set = (self.t or 0.0) - self._lead

    def set_grippers(self, cart_closed: bool, forward_closed: bool) -> None:
        if self.homing not in (HomingPhase.DONE, HomingPhase.NOT_HOMED, HomingPhase.FAILED):
            return  # homing owns the grippers
        self.grip_cmd = np.array([bool(cart_closed), bool(forward_closed)])

    def hold(self) -> None:
        self.set_targets(self._encoder())

    def start_homing(self) -> None:
        self.faults = [f for f in self.faults if not f.startswith("homing")]
        self._homed_axes[:] = False
        self._enter_homing(HomingPhase.RELEASE)

    def step_to(self, now: float) -> None:
        if self.t is None:
            self.t = now
            return
        n = int((now - self.t) / self.dt + 1e-9)
        for _ in range(min(n, MAX_TICKS_PER_STEP)):
            self._tick()
            self.t += self.dt
        if n > MAX_TICKS_PER_STEP:  # by now a stale target has braked to rest: skip the quiet rest
            self.lost_ticks += n - MAX_TICKS_PER_STEP
            self.t += (n - MAX_TICKS_PER_STEP) * self.dt

    def read(self) -> McuReading:
        return McuReading(t=self.t or 0.0, position=tuple(self._encoder().tolist()), grippers=self._grip_states(),
                          switches=self.switches(), proximity=self.proximity(), homing=self.homing,
                          faults=tuple(self.faults))

    def home(self, timeout_s: float = 120.0) -> bool:
        """Home in simulated time (no waiting on the wall clock); True when homed."""
        if self.t is None:
            self.t = 0.0
        self.start_homing()
        deadline = self.t + timeout_s
        while self.homing not in (HomingPhase.DONE, HomingPhase.FAILED) and self.t < deadline:
            self._tick()
            self.t += self.dt
        return self.homing == HomingPhase.DONE

    # ------------------------------------------------------------------ sensors
    def _encoder(self) -> np.ndarray:
        return np.round((self.x - self._zero) / self._res) * self._res

    def switches(self) -> tuple[bool, bool, bool, bool]:
        sw = self.config.switches
        h, c = float(self.x[HANDLER_T]), float(self.x[CART_T])
        state = (h <= sw.handler_rear_mm, h >= sw.handler_front_mm, c <= sw.cart_rear_mm,
                 c >= self.config.stroke_mm + sw.cart_front_margin_mm)
        if self._forced_switch:
            state = tuple(self._forced_switch.get(name, s) for name, s in zip(SWITCHES, state))
        return state

    def proximity(self) -> tuple[bool, bool]:
        width = self.config.switches.proximity_width_deg
        return (float(self.x[HANDLER_R]) % 360.0 < width, float(self.x[FEEDER_R]) % 360.0 < width)

    def _grip_states(self) -> tuple[GripState, GripState]:
        out = []
        for pos, closing in zip(self.grip_pos.tolist(), self.grip_cmd.tolist()):
            if closing:
                out.append(GripState.CLOSED if pos >= 1.0 else GripState.CLOSING)
            else:
                out.append(GripState.OPEN if pos <= 0.0 else GripState.OPENING)
        return (out[0], out[1])

    # ------------------------------------------------------------------ the fixed-rate tick
    def _tick(self) -> None:
        if self.homing not in (HomingPhase.NOT_HOMED, HomingPhase.DONE, HomingPhase.FAILED):
            self._homing_tick()
        enc = self._encoder()
        target, v_ff, a_ff = self._interpolated()
        e = target - enc
        u = v_ff + self._tau * a_ff + self._kp * e
        if self._use_i:
            integrate = ~self._saturated & (np.abs(e) < self._band)
            self._integral += np.where(integrate, e * self.dt, 0.0)
            u += self._ki * self._integral
        if self._use_d:
            u += self._kd * (e - self._prev_e) / self.dt
            self._prev_e = e
        u_safe = np.clip(u, -self._safe, self._safe)
        self._saturated = u_safe != u
        dv = np.clip((u_safe - self.v) * self._alpha, -self._amax_dt, self._amax_dt)
        self.v = self.v + dv
        if self._any_stalled:
            self.v[self._stalled] = 0.0
        self.x = self.x + self.v * self.dt
        if self._grippers_moving():
            self.grip_pos = gripper_step(self.grip_pos, self.grip_cmd, self.dt, self.config.drives.gripper,
                                         self._jammed)
            self._update_shaft()  # contacts only change while a gripper moves

    def _grippers_moving(self) -> bool:
        return any((p < 1.0) if c else (p > 0.0) for p, c in zip(self.grip_pos.tolist(), self.grip_cmd.tolist()))

    def _interpolated(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The target moved on since the host planned it: along its velocity and acceleration until
        ``extrapolation_s`` after it arrived (never past a velocity zero), then braking at ``stale_decel`` to a stop. The
        two drives of a synchronized pair get the same (position offset, velocity, acceleration) from
        the sequencer, so a late host stops them together (sequencer.coast mirrors this)."""
        tau = max((self.t or 0.0) - self._t_set, 0.0)
        if tau == 0.0 or not (self.v_ff.any() or self.a_ff.any()):
            return self.target, self.v_ff, self.a_ff
        v0, a0 = self.v_ff, self.a_ff
        window = self.config.extrapolation_s + self._lead
        tau1 = min(tau, window)
        v1 = v0 + a0 * tau1
        stops = v1 * v0 < 0.0  # the acceleration would reverse it: stop at the zero crossing
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            t1 = np.where(stops, -v0 / np.where(a0 == 0.0, 1.0, a0), tau1)
        p1 = self.target + v0 * t1 + 0.5 * a0 * t1 * t1
        v1 = np.where(stops, 0.0, v1)
        if tau <= window:
            return p1, v1, np.where(stops, 0.0, a0)
        d = self._stale_decel
        late = tau - window
        braking = late < np.abs(v1) / d  # by time, not by v2 != 0: rounding leaves v2 ~ 1e-15 at the stop
        tb = np.where(braking, late, np.abs(v1) / d)
        sign = np.sign(v1)
        p2 = p1 + v1 * tb - 0.5 * sign * d * tb * tb
        v2 = np.where(braking, v1 - sign * d * tb, 0.0)
        return p2, v2, np.where(braking, -sign * d, 0.0)

    # ------------------------------------------------------------------ homing (firmware routine)
    def _enter_homing(self, phase: HomingPhase) -> None:
        self.homing = phase
        self._homing_since = self.t or 0.0
        if phase == HomingPhase.RELEASE:
            self.grip_cmd = np.array([False, False])
        elif phase == HomingPhase.LOAD:
            self.grip_cmd = np.array([False, True])
        elif phase == HomingPhase.DONE:
            self.set_targets(self._encoder())
            self._integral[:] = 0.0

    def _seek(self, axes: list[int], direction: float) -> None:
        speed = np.array(self.config.homing_speed)
        for i in axes:
            self.v_ff[i] = direction * speed[i]
            self.a_ff[i] = 0.0
            self.target[i] += direction * speed[i] * self.dt

    def _stop(self, i: int) -> None:
        self.target[i] = self._encoder()[i]
        self.v_ff[i] = self.a_ff[i] = 0.0

    def _homing_tick(self) -> None:
        phase, cfg = self.homing, self.config
        self._t_set = self.t or 0.0  # homing sets its targets tick by tick: nothing to extrapolate
        if (self.t or 0.0) - self._homing_since > cfg.homing_phase_timeout_s:
            self.faults.append(f"homing_timeout:{phase.value}")
            self.homing = HomingPhase.FAILED
            self.hold()
            return
        sw = dict(zip(SWITCHES, self.switches()))
        if phase == HomingPhase.RELEASE:
            if all(s == GripState.OPEN for s in self._grip_states()):
                self.set_targets(self._encoder())
                self._enter_homing(HomingPhase.SEEK_SWITCHES)
        elif phase == HomingPhase.SEEK_SWITCHES:
            for axis, switch, coordinate in ((HANDLER_T, "handler_rear", cfg.switches.handler_rear_mm),
                                             (CART_T, "cart_rear", cfg.switches.cart_rear_mm)):
                if self._homed_axes[axis]:
                    continue
                if sw[switch]:
                    self._zero[axis] = self.x[axis] - coordinate  # this encoder reading becomes `coordinate`
                    self._stop(axis)
                    self._homed_axes[axis] = True
                else:
                    self._seek([axis], -1.0)
            if self._homed_axes[HANDLER_T] and self._homed_axes[CART_T]:
                self._enter_homing(HomingPhase.CLEAR_PROXIMITY)
        elif phase == HomingPhase.CLEAR_PROXIMITY:
            prox = self.proximity()
            for k, axis in enumerate((HANDLER_R, FEEDER_R)):
                if prox[k]:
                    self._seek([axis], -1.0)
                else:
                    self._stop(axis)
            if not any(prox):
                self._enter_homing(HomingPhase.SEEK_PROXIMITY)
        elif phase == HomingPhase.SEEK_PROXIMITY:
            prox = self.proximity()
            for k, axis in enumerate((HANDLER_R, FEEDER_R)):
                if self._homed_axes[axis]:
                    continue
                if prox[k]:  # rising edge, approached in + : the rotational zero
                    self._zero[axis] = self.x[axis]
                    self._stop(axis)
                    self._homed_axes[axis] = True
                else:
                    self._seek([axis], +1.0)
            if self._homed_axes[HANDLER_R] and self._homed_axes[FEEDER_R]:
                self._homed_axes[HANDLER_B] = True  # the knob has no sensor: its power-on position is neutral
                self.set_targets(self._encoder())
                self._enter_homing(HomingPhase.GO_HOME)
        elif phase == HomingPhase.GO_HOME:
            self._ramp_targets_to_zero()
            at_zero = np.all(np.abs(self._encoder()) < 0.5 * self._res)  # every encoder reads exactly 0
            if at_zero and np.all(np.abs(self.v) < 1e-3 * self._safe + 1e-9):
                self._enter_homing(HomingPhase.LOAD)
        elif phase == HomingPhase.LOAD:
            if self._grip_states()[FORWARD] == GripState.CLOSED:
                self._enter_homing(HomingPhase.DONE)

    def _ramp_targets_to_zero(self) -> None:
        """Move every target towards 0 at its homing speed (the knob, speed 0, stays at its zero)."""
        step = np.array(self.config.homing_speed) * self.dt
        move = np.clip(-self.target, -step, step)
        self.target = self.target + move
        self.v_ff = np.where(np.abs(move) >= step, np.sign(move) * step / self.dt, 0.0)
        self.a_ff[:] = 0.0

    # ------------------------------------------------------------------ shaft ground truth
    def _update_shaft(self) -> None:
        contact = self.config.drives.gripper.contact_fraction
        holding = (bool(self.grip_pos[CART] >= contact), bool(self.grip_pos[FORWARD] >= contact))
        h, c = self.x[HANDLER_T], self.x[CART_T]
        for g in (CART, FORWARD):
            if holding[g] and not self._holding[g]:
                self._anchor[g] = (h, c)
                if holding[1 - g]:
                    self._both_anchor_c = c
            elif not holding[g]:
                self._anchor[g] = None
        if not (holding[CART] and holding[FORWARD]):
            self._both_anchor_c = None
        if any(holding) and self._twist_anchor is None and self.homing in (HomingPhase.LOAD, HomingPhase.DONE):
            self._twist_anchor = self.x[HANDLER_R] - self.x[FEEDER_R]
        if not any(holding):
            self._twist_anchor = None
        self._holding = holding

    def truth(self) -> PlantTruth:
        h, c = self.x[HANDLER_T], self.x[CART_T]
        strains = []
        if self._holding[FORWARD] and self._anchor[FORWARD] is not None:
            strains.append(-(h - self._anchor[FORWARD][0]))
        if self._holding[CART] and self._anchor[CART] is not None:
            h0, c0 = self._anchor[CART]
            strains.append((c - c0) - (h - h0))
        if self._both_anchor_c is not None:
            strains.append(c - self._both_anchor_c)  # segment between the two grippers
        strain = max(strains, key=abs) if strains else 0.0
        twist = 0.0 if self._twist_anchor is None else (self.x[HANDLER_R] - self.x[FEEDER_R]) - self._twist_anchor
        return PlantTruth(self.x.copy(), self.v.copy(), self.grip_pos.copy(), self._holding, float(strain),
                          float(twist))

    # ------------------------------------------------------------------ fault injection (sim only)
    def jam_gripper(self, name: str, jammed: bool = True) -> None:
        self._jammed[GRIPPERS.index(name)] = jammed

    def stall_drive(self, key: str, stalled: bool = True) -> None:
        self._stalled[DRIVE_KEYS.index(key)] = stalled
        self._any_stalled = bool(self._stalled.any())

    def slip_encoder(self, key: str, delta: float) -> None:
        """The encoder (or a stepper losing steps) now reads ``delta`` more than it should."""
        self._zero[DRIVE_KEYS.index(key)] -= delta

    def force_switch(self, name: str, active: bool | None = True) -> None:
        if name not in SWITCHES:
            raise ValueError(f"unknown switch {name!r} (known: {', '.join(SWITCHES)})")
        if active is None:
            self._forced_switch.pop(name, None)
        else:
            self._forced_switch[name] = active


__all__ = ["McuSim", "McuConfig", "McuReading", "PlantTruth", "SwitchLayout", "GripState", "HomingPhase",
           "GRIPPERS", "SWITCHES", "CART", "FORWARD"]
