"""The follower's side of the haptic loop: the follower port of the bilateral coupling and a
simulated follower that feels its environment (``sim.tissue``).

:class:`FollowerHaptics` is called once per follower tick by ``FollowerSite``: from the
last accepted master setpoint and coupling packet and the measured force it computes the
setpoint to servo (which, with ``wave`` and ``tdpa``, differs from the master's) and the
coupling packet to send back in the ``Feedback``. It records a trace for experiments.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace

from follower_site.sim_device import LagFollowerDevice
from sim.tissue import ContactEnvironment
from telecath.core.coupling import (
    DEFAULT_PARAMS,
    FORCE_SI,
    POSITION_SI,
    CouplingKind,
    FollowerCoupling,
    packet_from_wire,
    packet_to_wire,
)
from telecath.core.joints import Forces, Joints
from telecath.core.loop import elapsed_tick
from telecath.core.messages import CouplingPacket, Mode

TRACE_FIELDS = ("t", "x_ref_T", "x_meas_T", "x_cmd_T", "force_T", "force_R", "force_B",
                "w_net_T", "w_net_R", "w_net_B", "w_split_T", "w_split_R", "w_split_B", "engaged")


class ContactFollowerDevice(LagFollowerDevice):
    """The lag follower (a stiff, non-backdrivable position servo) plus a force sensor that
    reads :class:`sim.tissue.ContactEnvironment` at the measured position and velocity."""

    def __init__(self, environment: ContactEnvironment, **kwargs):
        super().__init__(**kwargs)
        self.environment = environment
        self._force = Forces.ZERO
        self._prev: tuple[float, Joints] | None = None

    def update(self, now: float) -> None:
        super().update(now)
        q = self.measured_js()
        if self._prev is None or now <= self._prev[0]:
            qd = Joints.ZERO
        else:
            dt = now - self._prev[0]
            qd = Joints.of((a - b) / dt for a, b in zip(q.as_tuple(), self._prev[1].as_tuple()))
        self._prev = (now, q)
        self._force = self.environment.forces(q, qd)

    def measured_jf(self) -> Forces:
        return self._force


# Both sites' coupling parameters with the mechanism follower: its introducer friction (0.1 N, five times
# the lag follower's) is paid for by the master's damper alone where the force comes back only after the
# hand has moved, so b_m rises to 25 N s/m (0.1 N at the hand's 4 mm/s) towards a 1 s round trip.
MECHANISM_PARAMS = (replace(DEFAULT_PARAMS[0], tdpa=replace(DEFAULT_PARAMS[0].tdpa, master_damping_long=25.0,
                                                              book_window_s=0.0)),
                    *DEFAULT_PARAMS[1:])  # booked over 60 ms, the mechanism's 100 ms case oscillated (docs/coupling.md)
COUPLING_PARAMS_FOR = {"lag": DEFAULT_PARAMS, "mechanism": MECHANISM_PARAMS}  # by follower device kind


def device_braking(device, rate_hz: float = 1000.0) -> tuple[tuple[float, float], ...] | None:
    """(decel, lag s) per DOF in port units: how the device comes to rest once commanded to stop
    (:func:`telecath.core.coupling.stopping_travel`), or None for a servo that stops where commanded.

    The mechanism's sequencer brakes its references at ``seq_config.max_accel``; the lag covers the
    tick before the new target reaches the board, the tick the velocity estimate is old and the
    drive behind its reference (the board feeds the reference's velocity forward; 2 tau for margin)."""
    seq_config = getattr(device, "seq_config", None)
    drives = getattr(getattr(device, "config", None), "drives", None)
    if seq_config is None or drives is None:
        return None
    taus = (drives.handler_T.tau_s, drives.handler_R.tau_s, drives.handler_B.tau_s)
    return tuple((a * si, 2.0 / rate_hz + 2.0 * tau)
                 for a, si, tau in zip(seq_config.max_accel.as_tuple(), POSITION_SI, taus))


def device_step_fractions(device) -> Callable[[float], float | tuple[float, float, float]]:
    """The servo response the coupling plans with: per DOF for the mechanism, whose handler drives
    differ (T's stepper lags 1 ms, the knob's N20 10 ms; ``device.step_fraction`` gives the slowest,
    which made wave aim T's servo ten times past its wave position), else ``device.step_fraction``.
    The mechanism's board closes its P loop at kp = 1/(4 tau): a double pole at 1/(2 tau)."""
    drives = getattr(getattr(device, "config", None), "drives", None)
    if drives is None or getattr(device, "seq_config", None) is None:
        return device.step_fraction
    taus = (drives.handler_T.tau_s, drives.handler_R.tau_s, drives.handler_B.tau_s)
    return lambda dt: tuple(1.0 - math.exp(-dt / (2.0 * tau)) for tau in taus)


def params_for_device(device, params=DEFAULT_PARAMS, rate_hz: float = 1000.0):
    """The coupling's follower parameters for the device in use: TDPA plans each step against the
    largest force jump the device's own sensing can show (``device.force_jump_bounds()``, port
    units; friction reversals, sensor noise), never below the defaults, and keeps in reserve the
    energy of the device's own braking (:func:`device_braking`)."""
    bounds = getattr(device, "force_jump_bounds", None)
    if bounds is not None:
        # The drift correction may push through the device's own friction (a reversal is twice its
        # level; 0.6 x: the level with margin), not into a wall: without it, a cut in the introducer
        # would be drift for good.
        params = tuple(replace(dof, tdpa=replace(dof.tdpa, force_jump_bound=max(dof.tdpa.force_jump_bound, 1.5 * j),
                                                 push_friction=max(dof.tdpa.push_friction, 0.6 * j)))
                       for dof, j in zip(params, bounds()))
    braking = device_braking(device, rate_hz)
    if braking is not None:
        params = tuple(replace(dof, tdpa=replace(dof.tdpa, brake_decel=decel, brake_lag_s=lag))
                       for dof, (decel, lag) in zip(params, braking))
    return params


class FollowerHaptics:
    """Follower port of the coupling for three DOFs, in interface units at its boundary."""

    def __init__(self, kind: CouplingKind | str = CouplingKind.DIRECT, rate_hz: float = 1000.0,
                 params=DEFAULT_PARAMS, record: bool = False,
                 servo_response: float | Callable[[float], float] = 1.0):
        """servo_response: the largest fraction of its setpoint error the device's servo closes in
        one tick, or a function of the tick's length in s giving it (``LagFollowerDevice.step_fraction``);
        1 (the default) for a servo that may reach its setpoint within a tick. See
        :meth:`telecath.core.coupling.CouplingLaw.follower_step`."""
        self._response = servo_response if callable(servo_response) else (lambda _dt, r=servo_response: r)
        r = self._response(1.0 / rate_hz)
        if not all(0.0 < ri <= 1.0 for ri in ((r,) if isinstance(r, (int, float)) else r)):
            raise ValueError(f"servo_response: must be in (0, 1], got {r!r}")
        self.coupling = FollowerCoupling(kind, params)
        self.kind = self.coupling.kind
        self.dt = 1.0 / rate_hz
        self.record = record
        self.trace: list[tuple] = []
        self._session: str | None = None
        self._epoch: int | None = None
        self._engaged = False
        self._x_ref: list[float] | None = None
        self._last_now: float | None = None

    @classmethod
    def for_device(cls, kind, device, rate_hz: float = 1000.0, params=DEFAULT_PARAMS, record: bool = False):
        """The follower port configured from ``device``: its servo's step fraction and its sensing."""
        return cls(kind, rate_hz=rate_hz, params=params_for_device(device, params, rate_hz), record=record,
                   servo_response=device_step_fractions(device))

    def step(self, now: float, mode: Mode, session: str | None, epoch: int, setpoint: Joints | None,
             incoming: CouplingPacket | None, measured: Joints, force: Forces,
             rtt_s: float | None = None) -> Joints | None:
        """The setpoint to servo this tick (None: leave the device alone).

        The coupling integrates over the time since the last call (a loop that overran does not
        lose time); the servo's next step is planned for the longer of that and one period, so a
        loop that is running late plans for being late again. rtt_s: the measured round-trip time
        to the master (s; None: not known yet)."""
        dt = elapsed_tick(self._last_now, now, self.dt)
        self._last_now = now
        if session != self._session:
            self.coupling.forget_peer()
            self._session = session
        x_meas = [v * s for v, s in zip(measured.as_tuple(), POSITION_SI)]
        f = [v * s for v, s in zip(force.as_tuple(), FORCE_SI)]
        out = None
        if mode != Mode.ENGAGED:
            self._engaged = False
        else:
            if not self._engaged or epoch != self._epoch:
                self.coupling.reset(x_meas)
                self._x_ref = list(x_meas)
                self._engaged, self._epoch = True, epoch
            if setpoint is not None:
                self._x_ref = [v * s for v, s in zip(setpoint.as_tuple(), POSITION_SI)]
            response = self._response(max(dt, self.dt))
            response = min(1.0, response) if isinstance(response, (int, float)) else [min(1.0, r) for r in response]
            x = self.coupling.step(self._x_ref, f, packet_from_wire(incoming), dt, x_meas, response, rtt_s)
            out = Joints.of(v / s for v, s in zip(x, POSITION_SI))
        if self.record:
            st = self.coupling.states
            ref = self._x_ref[0] / POSITION_SI[0] if self._x_ref is not None else measured.T_mm
            self.trace.append((now, ref, measured.T_mm, out.T_mm if out is not None else measured.T_mm,
                               *force.as_tuple(), *(s.observed_net for s in st), *(s.observed_split for s in st),
                               1.0 if out is not None else 0.0))
        return out

    def packet(self) -> CouplingPacket:
        return packet_to_wire(self.kind, self.coupling.packets)

    def summary(self) -> dict:
        st = self.coupling.states
        return {"coupling": self.kind.value, "dissipated_j": [s.dissipated for s in st],
                "e_in_j": [s.e_in for s in st], "e_out_j": [s.e_out for s in st]}
