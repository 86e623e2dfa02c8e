"""A fixed-rate loop against absolute deadlines, measuring its own period jitter."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

_BIN_S = 5e-6
MAX_TICK_S = 0.1  # a longer gap between ticks (a stalled loop) is integrated as this long
_BINS = 4000  # up to 20 ms; anything larger lands in the last bin (max is kept exactly)


class LoopTimer:
    """Ticks at ``rate_hz`` against absolute deadlines (no drift), records period jitter.

    ``wait()`` sleeps until the next deadline and returns the tick's start time. A tick
    that overruns by more than one period skips the missed deadlines (counted in
    ``overruns``) instead of bursting to catch up.
    """

    def __init__(self, rate_hz: float, clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep):
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz!r}")
        self.period = 1.0 / rate_hz
        self._clock = clock
        self._sleep = sleep
        self._next = None
        self._last_start = None
        self.ticks = 0
        self.overruns = 0
        self.started_at = None
        # Histogram of |period - nominal| in 5 µs bins: O(1) per tick, quantiles off the loop.
        self._jitter_bins = [0] * _BINS
        self._jitter_max = 0.0

    def wait(self) -> float:
        now = self._clock()
        if self._next is None:
            self._next = now
            self.started_at = now
        else:
            self._next += self.period
            if now > self._next + self.period:
                missed = int((now - self._next) / self.period)
                self.overruns += missed
                self._next += missed * self.period
            delay = self._next - now
            if delay > 0:
                self._sleep(delay)
            now = self._clock()
        if self._last_start is not None:
            jitter = abs(now - self._last_start - self.period)
            self._jitter_bins[min(int(jitter / _BIN_S), _BINS - 1)] += 1
            if jitter > self._jitter_max:
                self._jitter_max = jitter
        self._last_start = now
        self.ticks += 1
        return now

    def summary(self) -> dict:
        elapsed = (self._last_start - self.started_at) if self.ticks > 1 else 0.0
        bins = list(self._jitter_bins)
        total = sum(bins)
        return {
            "rate_hz_target": round(1.0 / self.period, 3),
            "loop_hz": round((self.ticks - 1) / elapsed, 2) if elapsed > 0 else 0.0,
            "ticks": self.ticks,
            "overruns": self.overruns,
            "period_jitter_p50_us": _bin_quantile_us(bins, total, 0.50),
            "period_jitter_p99_us": _bin_quantile_us(bins, total, 0.99),
            "period_jitter_max_us": round(self._jitter_max * 1e6, 1) if total else None,
        }


def _bin_quantile_us(bins: list[int], total: int, q: float) -> float | None:
    """Upper edge (µs) of the histogram bin holding quantile q."""
    if total == 0:
        return None
    target = q * total
    running = 0
    for i, count in enumerate(bins):
        running += count
        if running >= target:
            return round((i + 1) * _BIN_S * 1e6, 1)
    return round(_BINS * _BIN_S * 1e6, 1)


class Periodic:
    """A side task run from the loop every ``1/rate_hz`` seconds (on the tick after it is due)."""

    def __init__(self, rate_hz: float, action: Callable[[float], None]):
        self.period = 1.0 / rate_hz
        self.action = action
        self.next_at = 0.0

    def maybe_run(self, now: float) -> None:
        if now >= self.next_at:
            self.next_at = now + self.period
            self.action(now)


def elapsed_tick(last: float | None, now: float, period: float) -> float:
    """The time (s) a tick at ``now`` integrates over: since the tick at ``last`` (``period`` for
    the first), at least 1 µs, at most :data:`MAX_TICK_S`; a loop that overran loses no time."""
    if last is None:
        return period
    return min(max(now - last, 1e-6), MAX_TICK_S)


def run_fixed_rate(timer: LoopTimer, stop: "StopFlag", tick: Callable[[float], None],
                   periodic: list[Periodic], duration_s: float | None = None) -> None:
    """Tick at the timer's rate until ``stop`` is set or ``duration_s`` has passed, then the side tasks."""
    start = None
    while not stop.is_set():
        now = timer.wait()
        if start is None:
            start = now
        if duration_s is not None and now - start >= duration_s:
            break
        tick(now)
        for task in periodic:
            task.maybe_run(now)


class StopFlag:
    """Set from a signal handler or another thread; the loop checks it every tick."""

    def __init__(self):
        self._event = threading.Event()

    def set(self, *_args) -> None:
        self._event.set()

    def is_set(self) -> bool:
        return self._event.is_set()

    def wait(self, timeout: float | None = None) -> bool:
        return self._event.wait(timeout)
