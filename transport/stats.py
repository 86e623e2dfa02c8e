"""Link statistics of one received stream, and round-trip time from heartbeats.

Loss is estimated from gaps in the sender's sequence numbers, interarrival jitter as in
RFC 3550 §6.4.1 (using the sender's ``t_send`` as the RTP timestamp, in seconds).
"""

from __future__ import annotations

import threading
from collections import deque


class StreamStats:
    """Per-stream counters, updated by the receive path, read by anyone (thread-safe).

    ``rate_hz`` is measured over the last ``rate_window_s`` seconds of arrivals.
    """

    def __init__(self, rate_window_s: float = 2.0, dup_window: int = 4096):
        self._lock = threading.Lock()
        self._rate_window_s = rate_window_s
        self._arrivals: deque[float] = deque()
        self._recent: set[int] = set()
        self._recent_order: deque[int] = deque()
        self._dup_window = dup_window
        self.first_seq: int | None = None
        self.max_seq = 0
        self.unique = 0
        self.received = 0
        self.duplicates = 0
        self.reordered = 0
        self.jitter_s = 0.0
        self._prev_transit: float | None = None

    def observe(self, seq: int, t_send: float, t_recv: float) -> str:
        """Account one delivered sample; returns ``new``, ``duplicate`` or ``reordered``."""
        with self._lock:
            self.received += 1
            self._arrivals.append(t_recv)
            while self._arrivals and self._arrivals[0] < t_recv - self._rate_window_s:
                self._arrivals.popleft()
            if seq in self._recent:
                self.duplicates += 1
                return "duplicate"
            self._recent.add(seq)
            self._recent_order.append(seq)
            if len(self._recent_order) > self._dup_window:
                self._recent.discard(self._recent_order.popleft())
            self.unique += 1
            if self.first_seq is None or seq < self.first_seq:
                self.first_seq = seq
            transit = t_recv - t_send
            if self._prev_transit is not None:
                d = abs(transit - self._prev_transit)
                self.jitter_s += (d - self.jitter_s) / 16.0
            self._prev_transit = transit
            if seq < self.max_seq:
                self.reordered += 1
                return "reordered"
            self.max_seq = seq
            return "new"

    @property
    def expected(self) -> int:
        return 0 if self.first_seq is None else self.max_seq - self.first_seq + 1

    @property
    def loss(self) -> float:
        """Fraction of sequence numbers never received, since the first one seen."""
        expected = self.expected
        return 0.0 if expected == 0 else max(0.0, 1.0 - self.unique / expected)

    def rate_hz(self, now: float) -> float:
        # O(expired) not O(window): status queries run on a site's Zenoh thread and hold the GIL.
        with self._lock:
            arrivals = self._arrivals
            while arrivals and arrivals[0] < now - self._rate_window_s:
                arrivals.popleft()
            count = len(arrivals)
        return 0.0 if count < 2 else count / self._rate_window_s

    def snapshot(self, now: float) -> dict:
        return {
            "received": self.received,
            "expected": self.expected,
            "loss": round(self.loss, 6),
            "duplicates": self.duplicates,
            "reordered": self.reordered,
            "jitter_ms": round(self.jitter_s * 1e3, 4),
            "rate_hz": round(self.rate_hz(now), 2),
        }


class RttWindow:
    """Round-trip samples (s) over a sliding window of the last ``size`` samples."""

    def __init__(self, size: int = 2000, smoothing: float = 0.2):
        self._lock = threading.Lock()
        self._samples: deque[float] = deque(maxlen=size)
        self.count = 0
        self._smoothing = smoothing
        self.smoothed_s: float | None = None  # exponentially weighted mean of the samples (s); None before any

    def add(self, rtt_s: float) -> None:
        if rtt_s < 0:  # clock misuse; never silently fold into the statistics
            raise ValueError(f"negative RTT sample {rtt_s!r}")
        with self._lock:
            self._samples.append(rtt_s)
            self.count += 1
            prev = self.smoothed_s
            self.smoothed_s = rtt_s if prev is None else prev + self._smoothing * (rtt_s - prev)

    def percentiles_ms(self) -> dict[str, float | None]:
        with self._lock:
            data = sorted(self._samples)
        if not data:
            return {"p50": None, "p95": None, "max": None, "n": 0}
        return {
            "p50": round(_quantile(data, 0.50) * 1e3, 4),
            "p95": round(_quantile(data, 0.95) * 1e3, 4),
            "max": round(data[-1] * 1e3, 4),
            "n": len(data),
        }


def _quantile(sorted_data: list[float], q: float) -> float:
    """Linear-interpolated quantile of already sorted data."""
    if len(sorted_data) == 1:
        return sorted_data[0]
    pos = q * (len(sorted_data) - 1)
    lo = int(pos)
    hi = min(lo + 1, len(sorted_data) - 1)
    return sorted_data[lo] + (sorted_data[hi] - sorted_data[lo]) * (pos - lo)


def quantiles(values, qs=(0.5, 0.99)) -> list[float]:
    data = sorted(values)
    if not data:
        return [float("nan") for _ in qs]
    return [_quantile(data, q) for q in qs]


__all__ = ["StreamStats", "RttWindow", "quantiles"]
