"""A simulated master: the handle follows a scripted operator motion (ideally, or read through its
encoders as the master reads the real handle); the pedal is pressed."""

from __future__ import annotations

from collections.abc import Sequence

from master_site.encoder import INSIDE_COUNT, EncoderFit
from sim.scripted import ScriptedMotion
from telecath.core.joints import Forces, Joints


class ScriptedMasterDevice:
    """Handle positions from a :class:`ScriptedMotion`; implements ``MasterDevice``.

    By default an ideal sensor: the motion's own positions and velocities (the operator of the demo,
    the experiments and the tests). With ``count_size`` (per DOF, interface units; e.g.
    ``MASTER_COUNT_SIZE``, the paper's handle) the handle is read as its board reads it: encoder counts
    on the device's clock through the serial driver's estimator (:class:`master_site.encoder.EncoderFit`,
    inside the count read), the handle ``telecath demo --boards emulated`` sees over its board. Its
    position read stays inside the count, so a board that quantizes it again sends the motion's counts.
    (Not the default: the estimator overshoots the sweep's step to 37.7 deg/s at its start past the
    follower's 40 deg/s limit, a few over-speed drops that an ideal operator has no reason to cause.)

    ``pedal_released`` lists (start_s, end_s) windows, relative to the first update, in
    which the pedal is up (clutch). Rendered forces are recorded, not felt.
    """

    def __init__(self, motion: ScriptedMotion, pedal_released: tuple[tuple[float, float], ...] = (),
                 count_size: Sequence[float] | None = None):
        self.motion = motion
        self.pedal_released = pedal_released
        self._count_size = tuple(count_size) if count_size is not None else None
        self._encoder = EncoderFit() if count_size is not None else None
        self._t0: float | None = None
        self._t = 0.0
        self._q, self._qd = self._read(*motion(0.0))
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
        self._q, self._qd = self._read(*self.motion(self._t))

    def close(self) -> None:
        pass

    def _read(self, q: Joints, qd: Joints) -> tuple[Joints, Joints]:
        """The handle at (q, qd) as the master reads it at the device's time."""
        encoder = self._encoder
        if encoder is None:
            return q, qd
        sizes = self._count_size
        counts = [round(v / c) for v, c in zip(q.as_tuple(), sizes)]
        velocity = encoder.update(self._t, [n * c for n, c in zip(counts, sizes)])
        read = [min(n + INSIDE_COUNT, max(n - INSIDE_COUNT, p / c)) * c
                for p, n, c in zip(encoder.position(self._t), counts, sizes)]
        return Joints.of(read), Joints.of(velocity)
