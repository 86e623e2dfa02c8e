"""A simulated electromagnetic tip tracker: the tip's true position, sampled, delayed, noisy, with dropouts.

Modelled on an NDI Aurora 5-DOF sensor coil in the catheter tip: the Aurora updates at 40 Hz
(its published rate, whatever the number of sensors) with a positional accuracy of about
0.9 mm for the 5-DOF sensor in its measurement volume (Fuchs, Moreau, Guitton, *Virtual Reality:
Concepts and Technologies*, 2011, sec. 6.3); ``noise_mm`` is the per-axis standard deviation of
independent Gaussian noise (0.5 mm per axis is 0.87 mm RMS in 3-D). ``latency_s`` is the time from
the measurement to its delivery (EM trackers report 10-30 ms); ``dropout`` is the chance that a
sample is lost (field distortion, a sensor out of the volume) and ``outages`` are whole windows
without samples (a tracker that stops). Rates from 40 to 250 Hz are accepted (250 Hz: the motion
capture of the paper). Seeded: the same tip history gives the same samples.

:class:`SimulatedTracker` is a :class:`TrackerSource`: the follower site (or the lockstep harness)
calls :meth:`observe` with the true tip after each catheter step and :meth:`poll` for the samples
due by now. A bridge to a real device implements the same two-method Protocol (``observe`` does
nothing; ``poll`` returns what the device delivered), see docs/closed_loop.md.
"""

from __future__ import annotations

import math
import random
from collections import deque
from dataclasses import dataclass
from typing import Protocol

from telecath.core.messages import TrackerSample

MIN_RATE_HZ, MAX_RATE_HZ = 40.0, 250.0
AURORA_RATE_HZ = 40.0
AURORA_NOISE_MM = 0.5  # per axis (the tracker noise; 0.87 mm RMS in 3-D, Aurora 5-DOF: ~0.9 mm)
DEFAULT_LATENCY_S = 0.02
MAX_PENDING = 1024  # samples in flight (bounded: a stalled consumer cannot make it grow)


class TrackerConfigError(ValueError):
    """A tracker setting is invalid (the message names it)."""


@dataclass(frozen=True)
class TrackerConfig:
    """rate_hz (40-250), latency_s (>= 0, < 1), noise_mm per axis (>= 0), dropout per sample in [0, 1),
    outages: ((start s, end s), ...) of the source's clock without samples; seed."""

    rate_hz: float = AURORA_RATE_HZ
    latency_s: float = DEFAULT_LATENCY_S
    noise_mm: float = AURORA_NOISE_MM
    dropout: float = 0.0
    outages: tuple[tuple[float, float], ...] = ()
    seed: int = 0
    source: str = "sim:aurora"

    def __post_init__(self) -> None:
        if not (_number(self.rate_hz) and MIN_RATE_HZ <= self.rate_hz <= MAX_RATE_HZ):
            raise TrackerConfigError(f"tracker rate_hz: must be {MIN_RATE_HZ:g} to {MAX_RATE_HZ:g} Hz, "
                                     f"got {self.rate_hz!r}")
        if not (_number(self.latency_s) and 0 <= self.latency_s < 1):
            raise TrackerConfigError(f"tracker latency_s: must be >= 0 and < 1 s, got {self.latency_s!r}")
        if not (_number(self.noise_mm) and 0 <= self.noise_mm <= 20):
            raise TrackerConfigError(f"tracker noise_mm: must be 0 to 20 mm, got {self.noise_mm!r}")
        if not (_number(self.dropout) and 0 <= self.dropout < 1):
            raise TrackerConfigError(f"tracker dropout: must be in [0, 1), got {self.dropout!r}")
        for start, end in self.outages:
            if not (_number(start) and _number(end) and end > start):
                raise TrackerConfigError(f"tracker outages: ({start!r}, {end!r}) is not a window (start < end)")


def _number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


class TrackerSource(Protocol):
    """Where tip measurements come from: a simulation or a bridge to a device."""

    def observe(self, now: float, position_cm) -> None:
        """The true tip position (cm, (3,)) at ``now`` (s); a real device ignores it."""

    def poll(self, now: float) -> list[TrackerSample]:
        """The samples delivered by ``now``, oldest first (each once)."""


class SimulatedTracker:
    """An EM tracker on its own clock: a sample every ``1/rate_hz`` s of the newest true tip observed
    (zero-order hold), noise added, delivered ``latency_s`` later unless dropped."""

    def __init__(self, config: TrackerConfig = TrackerConfig(), session_id: str = ""):
        self.config = config
        self.session_id = session_id
        self._rng = random.Random(config.seed)
        self._period = 1.0 / config.rate_hz
        self._next: float | None = None
        self._latest: tuple[float, float, float] | None = None
        self._pending: deque[TrackerSample] = deque(maxlen=MAX_PENDING)
        self.seq = 0
        self.dropped = 0
        self.delivered = 0

    def observe(self, now: float, position_cm) -> None:
        self._latest = (float(position_cm[0]), float(position_cm[1]), float(position_cm[2]))
        if self._next is None:
            self._next = now
        while self._next <= now + 1e-12:
            self._sample(self._next)
            self._next += self._period

    def _sample(self, t: float) -> None:
        self.seq += 1  # a lost sample still takes its seq: the consumer sees the gap
        if any(start <= t < end for start, end in self.config.outages) or self._rng.random() < self.config.dropout:
            self.dropped += 1
            return
        sigma_cm = self.config.noise_mm / 10.0
        p = tuple(v + self._rng.gauss(0.0, sigma_cm) for v in self._latest)
        self._pending.append(TrackerSample(session_id=self.session_id, seq=self.seq, t_send=t + self.config.latency_s,
                                           t_measured=t, position_cm=p, rms_mm=self.config.noise_mm * math.sqrt(3),
                                           source=self.config.source))

    def poll(self, now: float) -> list[TrackerSample]:
        out = []
        while self._pending and self._pending[0].t_send <= now + 1e-12:
            out.append(self._pending.popleft())
        self.delivered += len(out)
        return out

    def status(self) -> dict:
        return {"source": self.config.source, "rate_hz": self.config.rate_hz, "latency_ms": self.config.latency_s * 1e3,
                "noise_mm": self.config.noise_mm, "samples": self.seq, "dropped": self.dropped,
                "delivered": self.delivered}


__all__ = ["TrackerConfig", "TrackerConfigError", "TrackerSource", "SimulatedTracker", "AURORA_RATE_HZ",
           "AURORA_NOISE_MM"]
