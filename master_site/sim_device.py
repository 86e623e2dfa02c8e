"""A simulated master: the handle follows a scripted operator motion; the pedal is pressed."""

from __future__ import annotations

from sim.scripted import ScriptedMotion
from telecath.core.joints import Forces, Joints


class ScriptedMasterDevice:
    """Handle positions from a :class:`ScriptedMotion`; implements ``MasterDevice``.

    ``pedal_released`` lists (start_s, end_s) windows, relative to the first update, in
    which the pedal is up (clutch). Rendered forces are recorded, not felt.
    """

    def __init__(self, motion: ScriptedMotion, pedal_released: tuple[tuple[float, float], ...] = ()):
        self.motion = motion
        self.pedal_released = pedal_released
        self._t0: float | None = None
        self._t = 0.0
        self._q, self._qd = motion(0.0)
        self.last_force = Forces.ZERO

    def measured_js(self) -> Joints:
        return self._q

    def measured_jv(self) -> Joints:
        return self._qd

    def pedal_pressed(self) -> bool:
        return not any(a <= self._t < b for a, b in self.pedal_released)

    def servo_jf(self, force: Forces) -> None:
        self.last_force = force

    def update(self, now: float) -> None:
        if self._t0 is None:
            self._t0 = now
        self._t = now - self._t0
        self._q, self._qd = self.motion(self._t)

    def close(self) -> None:
        pass
