"""The master handle driven from the keyboard, for people without the physical handle:
``telecath master --master-device keyboard``. Implements :class:`~master_site.device.MasterDevice`.

Keys (this terminal, no Enter needed):  w / s insert / retract,  a / d rotate - / +,
q / e bend - / +,  + / - the step size (x2, /2),  space: pedal only (keep engaged without moving).
The pedal is pressed while keys keep arriving and released ``PEDAL_RELEASE_S`` after the last
one: let go of the keyboard and the master clutches (the follower holds).

:class:`KeyboardHandle` is the pure part (keys in, handle out); :class:`KeyboardMasterDevice`
adds the terminal: cbreak mode, a reader thread, and the terminal restored on close.
"""

from __future__ import annotations

import os
import select
import sys
import termios
import threading
import time
import tty
from collections import deque

from telecath.core.errors import UserError
from telecath.core.joints import Forces, JointLimits, Joints

PEDAL_RELEASE_S = 0.5
STEP = Joints(0.5, 2.0, 2.0)  # per key press at scale 1 (mm, deg, deg)
SCALES = (0.25, 0.5, 1.0, 2.0, 4.0)
KEYS = {"w": (0, +1), "s": (0, -1), "d": (1, +1), "a": (1, -1), "e": (2, +1), "q": (2, -1)}
SPEED_FRACTION = 0.5  # the handle moves towards its target at this fraction of the follower's speed limits


class KeyboardHandle:
    """Keys in, handle out (pure): each movement key moves the target by one step; the handle
    follows it rate-limited (so the follower's speed gate never drops a command)."""

    def __init__(self, limits: JointLimits = JointLimits()):
        self.speed = Joints.of(v * SPEED_FRACTION for v in limits.max_speed.as_tuple())
        self.target = [0.0, 0.0, 0.0]
        self.q = [0.0, 0.0, 0.0]
        self.v = [0.0, 0.0, 0.0]
        self.scale_index = SCALES.index(1.0)
        self.last_key_at: float | None = None
        self._t: float | None = None

    @property
    def scale(self) -> float:
        return SCALES[self.scale_index]

    def key(self, char: str, t: float) -> None:
        if char in KEYS:
            dof, sign = KEYS[char]
            self.target[dof] += sign * STEP.as_tuple()[dof] * self.scale
        elif char == "+":
            self.scale_index = min(self.scale_index + 1, len(SCALES) - 1)
        elif char == "-":
            self.scale_index = max(self.scale_index - 1, 0)
        elif char != " ":
            return
        self.last_key_at = t

    def pedal(self, t: float) -> bool:
        return self.last_key_at is not None and t - self.last_key_at < PEDAL_RELEASE_S

    def update(self, t: float) -> None:
        dt = 0.0 if self._t is None else max(0.0, t - self._t)
        self._t = t
        for i, vmax in enumerate(self.speed.as_tuple()):
            step = max(-vmax * dt, min(vmax * dt, self.target[i] - self.q[i]))
            self.q[i] += step
            self.v[i] = step / dt if dt > 0 else 0.0


class KeyboardMasterDevice:
    """The handle from this terminal's keys (see the module doc)."""

    def __init__(self, fd: int, handle: KeyboardHandle | None = None, clock=time.monotonic):
        self.fd = fd
        self.handle = handle or KeyboardHandle()
        self.clock = clock
        self._keys: deque[tuple[str, float]] = deque(maxlen=256)
        self._saved = termios.tcgetattr(fd)
        tty.setcbreak(fd)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._read, name="keyboard", daemon=True)
        self._thread.start()
        self.last_force = Forces.ZERO
        self._now = clock()
        print("keyboard: w/s insert/retract, a/d rotate, q/e bend, +/- step size, space pedal; "
              "the pedal releases when keys stop", file=sys.stderr)

    @classmethod
    def from_terminal(cls) -> "KeyboardMasterDevice":
        if not sys.stdin.isatty():
            raise UserError("--master-device keyboard: needs an interactive terminal on stdin")
        return cls(sys.stdin.fileno())

    def _read(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self.fd], [], [], 0.1)
            if ready:
                data = os.read(self.fd, 64)
                if not data:
                    return
                t = self.clock()
                for char in data.decode(errors="ignore"):
                    self._keys.append((char, t))

    # ------------------------------------------------------------------ MasterDevice
    def measured_js(self) -> Joints:
        return Joints.of(self.handle.q)

    def measured_jv(self) -> Joints:
        return Joints.of(self.handle.v)

    def pedal_pressed(self) -> bool:
        return self.handle.pedal(self._now)

    def servo_jf(self, force: Forces) -> None:
        self.last_force = force  # no motors to render it: shown, not felt

    def update(self, now: float) -> None:
        self._now = now
        while self._keys:
            char, t = self._keys.popleft()
            self.handle.key(char, t)
        self.handle.update(now)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        termios.tcsetattr(self.fd, termios.TCSADRAIN, self._saved)


__all__ = ["KeyboardHandle", "KeyboardMasterDevice", "PEDAL_RELEASE_S"]
