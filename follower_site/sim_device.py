"""A simulated follower: each joint tracks its setpoint with a first-order lag and a speed limit."""

from __future__ import annotations

import math

from telecath.core.joints import Forces, JointLimits, Joints


class LagFollowerDevice:
    """First-order lag per joint (time constant ``tau_s``), rate-limited at the joints' max speed.

    Implements :class:`follower_site.device.FollowerDevice`.
    """

    def __init__(self, tau_s: float = 0.02, limits: JointLimits = JointLimits(),
                 initial: Joints = Joints.ZERO):
        if not tau_s > 0:
            raise ValueError(f"tau_s must be > 0, got {tau_s!r}")
        self.tau_s = tau_s
        self.limits = limits
        self._q = list(initial.as_tuple())
        self._sp = list(initial.as_tuple())
        self._t: float | None = None

    def step_fraction(self, dt: float) -> float:
        """The fraction of its setpoint error the lag closes in one tick of dt seconds."""
        return 1.0 - math.exp(-dt / self.tau_s)

    def measured_js(self) -> Joints:
        return Joints.of(self._q)

    def setpoint_js(self) -> Joints:
        return Joints.of(self._sp)

    def servo_jp(self, setpoint: Joints) -> None:
        self._sp = list(self.limits.clamp(setpoint).as_tuple())

    def hold(self) -> None:
        self._sp = list(self._q)

    def measured_jf(self) -> Forces:
        return Forces.ZERO

    def update(self, now: float) -> None:
        if self._t is None:
            self._t = now
            return
        dt = now - self._t
        self._t = now
        if dt <= 0:
            return
        alpha = 1.0 - math.exp(-dt / self.tau_s)
        for i, vmax in enumerate(self.limits.max_speed.as_tuple()):
            step = (self._sp[i] - self._q[i]) * alpha
            limit = vmax * dt
            self._q[i] += max(-limit, min(limit, step))

    def write(self, now: float) -> None:
        pass  # the simulated servo acts on its setpoint in update()

    def close(self) -> None:
        pass
