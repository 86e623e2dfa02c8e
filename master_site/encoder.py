"""The handle's motion from quantized encoder positions, one estimator for every master device
that reads encoders (the simulated physical master, the serial driver of the real handle).

A per-tick count difference is one count per ms or nothing (86 deg/s for one count of R), which a
low-pass only smears. :class:`EncoderFit` fits a least-squares line per axis through the positions
over the last ``window_s`` of the encoder's own clock: its slope is the velocity (count noise under
1 deg/s on R and 1 mm/s on T over 30 ms, the slope being the window middle's: 15 ms of lag), and
the line evaluated at a time is the position between counts (:meth:`EncoderFit.position`).
"""

from __future__ import annotations

from collections import deque

DEFAULT_WINDOW_S = 0.030


class EncoderFit:
    """Per axis, the least-squares line through the positions of the last ``window_s`` (s).

    ``update(t, q)``: the encoder's time (s) and positions (one value per axis, any units); returns
    the velocities (units/s). The oldest sample kept is the newest at or before the window's start,
    so a reader that saw few samples (a host that saw no state for a while) still fits over the
    whole window, not over its last two samples a tick apart."""

    def __init__(self, window_s: float = DEFAULT_WINDOW_S):
        if not window_s > 0:
            raise ValueError(f"window_s must be > 0, got {window_s!r}")
        self.window_s = window_s
        self._samples: deque[tuple[float, tuple[float, ...]]] = deque()
        self._velocity: list[float] = []
        self._line: tuple[float, list[float]] | None = None  # (t_mean, q_mean per axis)

    def reset(self) -> None:
        self._samples.clear()
        self._velocity = []
        self._line = None

    def shift(self, offset) -> None:
        """The positions were re-indexed by ``offset`` (one value per axis): the same motion, no jump."""
        self._samples = deque((t, tuple(a + b for a, b in zip(q, offset))) for t, q in self._samples)
        if self._line is not None:
            t_mean, q_mean = self._line
            self._line = (t_mean, [a + b for a, b in zip(q_mean, offset)])

    @property
    def newest_t(self) -> float | None:
        return self._samples[-1][0] if self._samples else None

    def update(self, t: float, q) -> list[float]:
        samples = self._samples
        if samples and t <= samples[-1][0]:
            return self.velocity()  # no newer time: the same estimate
        samples.append((t, tuple(q)))
        while len(samples) > 2 and samples[1][0] <= t - self.window_s:
            samples.popleft()
        n = len(samples)
        if n < 2:
            self._velocity, self._line = [0.0] * len(samples[-1][1]), None
            return self.velocity()
        t_mean = sum(s[0] for s in samples) / n
        dts = [s[0] - t_mean for s in samples]
        spread = sum(d * d for d in dts)
        q_mean = [sum(s[1][axis] for s in samples) / n for axis in range(len(samples[-1][1]))]
        self._velocity = [sum(d * (s[1][axis] - m) for d, s in zip(dts, samples)) / spread
                          for axis, m in enumerate(q_mean)]
        self._line = (t_mean, q_mean)
        return self.velocity()

    def velocity(self) -> list[float]:
        """The slopes (units/s); zeros before two samples."""
        return list(self._velocity) if self._velocity else [0.0, 0.0, 0.0]

    def position(self, t: float) -> list[float]:
        """The fitted lines at time ``t`` (the newest sample as it is before two samples)."""
        if self._line is None:
            return list(self._samples[-1][1]) if self._samples else [0.0, 0.0, 0.0]
        t_mean, q_mean = self._line
        return [m + v * (t - t_mean) for m, v in zip(q_mean, self._velocity)]


__all__ = ["EncoderFit", "DEFAULT_WINDOW_S"]
