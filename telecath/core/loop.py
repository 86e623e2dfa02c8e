"""A fixed-rate loop against absolute deadlines, measuring its own period jitter.

How the loop is run is a :class:`LoopTuning` (``telecath master|follower`` flags, deploy/README.md):
the garbage collector frozen after start-up and collected only between ticks, a short spin before
each deadline, and the loop thread pinned to a CPU and/or given a real-time priority. A site sets
the process's tuning (:func:`set_loop_tuning`) before it builds its loop; :class:`LoopTimer` and
:func:`run_fixed_rate` read it unless given their own, and the library default is all off.
"""

from __future__ import annotations

import contextlib
import gc
import os
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass

from telecath.core.errors import UserError

_BIN_S = 5e-6
MAX_TICK_S = 0.1  # a longer gap between ticks (a stalled loop) is integrated as this long
_BINS = 4000  # up to 20 ms; anything larger lands in the last bin (max is kept exactly)


@dataclass(frozen=True)
class LoopTuning:
    """How a fixed-rate loop is run; every field off by default (the sites' defaults: ``SITE_TUNING``
    in telecath/cli/site.py, chosen by benchmarks/loop_jitter.py).

    ``gc``: at loop start collect everything, :func:`gc.freeze` the survivors (start-up's modules
    and objects are never traversed again) and turn automatic collection off; the young generation
    is collected explicitly ``gc_hz`` times a second between ticks (generation 1 every
    ``GC_GEN1_EVERY``-th time, generation 2 never inside the loop), restored when the loop ends.
    ``spin_s``: sleep until ``deadline - spin_s``, then busy-wait on the clock (the wake-up
    latency and timer slack of the sleep are hidden; costs ``spin_s * rate`` of a core).
    ``cpu``: pin the loop thread to this CPU. ``rt_priority``: run the loop thread SCHED_FIFO at
    this priority (1-99; needs root, CAP_SYS_NICE or an RLIMIT_RTPRIO at least as high).
    ``rt_io_priority`` (below ``rt_priority``): also run the threads the process already has when
    the loop starts (Zenoh's I/O and callback threads, the impairment delay line) SCHED_FIFO at
    this priority. Their callbacks take the GIL; one preempted by unrelated load while it holds the
    GIL stalls the real-time loop behind it (priority inversion), which this prevents.
    """

    gc: bool = False
    gc_hz: float = 10.0
    spin_s: float = 0.0
    cpu: int | None = None
    rt_priority: int | None = None
    rt_io_priority: int | None = None

    def __post_init__(self):
        if not self.gc_hz > 0:
            raise ValueError(f"gc_hz must be > 0, got {self.gc_hz!r}")
        if not 0.0 <= self.spin_s < 1.0:
            raise ValueError(f"spin_s must be in [0, 1) s, got {self.spin_s!r}")
        if self.cpu is not None and self.cpu < 0:
            raise ValueError(f"cpu must be >= 0, got {self.cpu!r}")
        if self.rt_priority is not None and not 1 <= self.rt_priority <= 99:
            raise ValueError(f"rt_priority must be 1-99, got {self.rt_priority!r}")
        if self.rt_io_priority is not None and not (
                self.rt_priority is not None and 1 <= self.rt_io_priority < self.rt_priority):
            raise ValueError(f"rt_io_priority must be 1 or more and below rt_priority, got {self.rt_io_priority!r}")

    def describe(self) -> dict:
        return {"gc": self.gc, "spin_us": round(self.spin_s * 1e6, 1), "cpu": self.cpu,
                "rt_priority": self.rt_priority, "rt_io_priority": self.rt_io_priority}


_process_tuning = LoopTuning()


def set_loop_tuning(tuning: LoopTuning) -> LoopTuning:
    """Make ``tuning`` this process's default for loops built from now on; returns the previous one."""
    global _process_tuning
    previous, _process_tuning = _process_tuning, tuning
    return previous


def loop_tuning() -> LoopTuning:
    """This process's default :class:`LoopTuning` (all off unless a site set one)."""
    return _process_tuning


class LoopTimer:
    """Ticks at ``rate_hz`` against absolute deadlines (no drift), records period jitter.

    ``wait()`` sleeps until the next deadline and returns the tick's start time. A tick
    that overruns by more than one period skips the missed deadlines (counted in
    ``overruns``) instead of bursting to catch up. With ``spin_s`` > 0 (default: the process's
    :func:`loop_tuning`) it sleeps until ``spin_s`` before the deadline and busy-waits on
    ``clock`` for the rest, so ``clock`` must advance by itself (a fake clock: on each call).
    """

    def __init__(self, rate_hz: float, clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep, spin_s: float | None = None):
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz!r}")
        self.period = 1.0 / rate_hz
        self.spin_s = _process_tuning.spin_s if spin_s is None else spin_s
        if not 0.0 <= self.spin_s < self.period:
            raise ValueError(f"spin_s must be in [0, period {self.period:g} s), got {self.spin_s!r}")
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
            if delay > self.spin_s:
                self._sleep(delay - self.spin_s)
            if self.spin_s > 0:
                clock, deadline = self._clock, self._next
                while clock() < deadline:
                    pass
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
        histogram = _coarse_histogram(self._jitter_bins)
        return {
            "rate_hz_target": round(1.0 / self.period, 3),
            "loop_hz": round((self.ticks - 1) / elapsed, 2) if elapsed > 0 else 0.0,
            "ticks": self.ticks,
            "overruns": self.overruns,
            "period_jitter_p50_us": histogram_quantile_us(histogram, (), 0.50),
            "period_jitter_p99_us": histogram_quantile_us(histogram, (), 0.99),
            "period_jitter_max_us": round(self._jitter_max * 1e6, 1) if histogram else None,
            "period_jitter_histogram": histogram,
        }


def _coarse_edges() -> list[int]:
    """Group ends (in 5 µs bins) of the published histogram: 5 µs steps to 100 µs, then 10 % wider
    each (about 75 groups up to 20 ms, so a status stays small; a quantile is within 10 %)."""
    edges = list(range(1, 21))
    while edges[-1] < _BINS:
        edges.append(min(_BINS, max(edges[-1] + 1, round(edges[-1] * 1.1))))
    return edges


_COARSE_EDGES = _coarse_edges()


def _coarse_histogram(bins: list[int]) -> list[tuple[float, int]]:
    """(group upper edge µs, ticks) of the non-empty groups of ``bins``."""
    out, start = [], 0
    for end in _COARSE_EDGES:
        n = sum(bins[start:end])
        if n:
            out.append((round(end * _BIN_S * 1e6, 1), n))
        start = end
    return out


def histogram_quantile_us(later: Sequence[tuple[float, int]], earlier: Sequence[tuple[float, int]],
                          q: float) -> float | None:
    """Quantile q (µs) of the periods between two ``period_jitter_histogram`` snapshots of one loop
    (the upper edge of its bin); None when no tick fell between them."""
    before = dict(earlier)
    between = [(edge, n - before.get(edge, 0)) for edge, n in later]
    total = sum(n for _, n in between)
    if total <= 0:
        return None
    running = 0
    for edge, n in between:
        running += n
        if running >= q * total:
            return edge
    return between[-1][0]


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


class Schedule:
    """Due every ``period_s`` on an absolute grid from the first call (no drift); after a long tick
    it resynchronizes to ``now`` instead of bursting to catch up."""

    def __init__(self, period_s: float):
        self.period_s = period_s
        self._next: float | None = None

    def due(self, now: float) -> bool:
        """True (and the next slot booked) when a step is due at ``now``."""
        if self._next is None:
            self._next = now
        if now < self._next:
            return False
        self._next += self.period_s
        if self._next <= now:
            self._next = now + self.period_s
        return True


def elapsed_tick(last: float | None, now: float, period: float) -> float:
    """The time (s) a tick at ``now`` integrates over: since the tick at ``last`` (``period`` for
    the first), at least 1 µs, at most :data:`MAX_TICK_S`; a loop that overran loses no time."""
    if last is None:
        return period
    return min(max(now - last, 1e-6), MAX_TICK_S)


def run_fixed_rate(timer: LoopTimer, stop: "StopFlag", tick: Callable[[float], None],
                   periodic: list[Periodic], duration_s: float | None = None,
                   tuning: LoopTuning | None = None) -> None:
    """Tick at the timer's rate until ``stop`` is set or ``duration_s`` has passed, then the side tasks.

    ``tuning.gc`` (default: the process's :func:`loop_tuning`): the collector is frozen and off for
    the loop, and its young generation collected by a side task after the tick (see
    :class:`LoopTuning`). CPU and priority are the caller's (:func:`tuned_loop_thread`)."""
    tuning = _process_tuning if tuning is None else tuning
    with deferred_gc(tuning.gc, tuning.gc_hz) as gc_task:
        tasks = [*periodic, gc_task] if gc_task is not None else list(periodic)
        start = None
        while not stop.is_set():
            now = timer.wait()
            if start is None:
                start = now
            if duration_s is not None and now - start >= duration_s:
                break
            tick(now)
            for task in tasks:
                task.maybe_run(now)


GC_GEN1_EVERY = 10  # deferred gc: every 10th young collection takes generation 1 too


class YoungCollector:
    """The deferred collector's side task: generation 0, every ``GC_GEN1_EVERY``-th time 0 and 1."""

    def __init__(self, collect: Callable[[int], int] = gc.collect):
        self._collect = collect
        self.runs = 0

    def __call__(self, _now: float) -> None:
        self.runs += 1
        self._collect(1 if self.runs % GC_GEN1_EVERY == 0 else 0)


@contextlib.contextmanager
def deferred_gc(enabled: bool, rate_hz: float = 10.0) -> Iterator[Periodic | None]:
    """With ``enabled``: collect everything, freeze what is left (start-up never gets traversed
    again), turn automatic collection off and yield the side task that collects the young
    generation ``rate_hz`` times a second; afterwards unfreeze and restore automatic collection as it
    was. Cyclic garbage that outlives a generation-1 collection (about ``GC_GEN1_EVERY / rate_hz``
    s) waits for the loop to end. Without: yields None and changes nothing."""
    if not enabled:
        yield None
        return
    was_enabled = gc.isenabled()
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        yield Periodic(rate_hz, YoungCollector())
    finally:
        gc.unfreeze()
        if was_enabled:
            gc.enable()


def allowed_cpus() -> set[int] | None:
    """The CPUs this thread may run on, or None where the OS has no affinity call."""
    getter = getattr(os, "sched_getaffinity", None)
    return set(getter(0)) if getter is not None else None


@contextlib.contextmanager
def tuned_loop_thread(tuning: LoopTuning) -> Iterator[None]:
    """Pin the calling thread (the one that will run the loop) to ``tuning.cpu`` and run it
    SCHED_FIFO at ``tuning.rt_priority`` (and, with ``tuning.rt_io_priority``, the process's other
    threads at that); all restored on exit. Without ``rt_io_priority`` threads that already exist
    (Zenoh's) keep their own; threads and processes started later get normal scheduling
    (SCHED_RESET_ON_FORK) and inherit the CPU of the thread that starts them. A refusal is a
    :class:`UserError` naming the flag."""
    restore: list[Callable[[], None]] = []
    try:
        if tuning.cpu is not None:
            restore.append(_pin_to_cpu(tuning.cpu))
        if tuning.rt_priority is not None:
            restore.append(_set_fifo(tuning.rt_priority))
        if tuning.rt_io_priority is not None:
            restore.append(_set_fifo_others(tuning.rt_io_priority))
        yield
    finally:
        for undo in reversed(restore):
            with contextlib.suppress(OSError):
                undo()


def _pin_to_cpu(cpu: int) -> Callable[[], None]:
    cpus = allowed_cpus()
    if cpus is None:
        raise UserError(f"--cpu {cpu}: CPU affinity is not supported on this platform")
    if cpu not in cpus:
        raise UserError(f"--cpu {cpu}: not a CPU this process may use (allowed: {_cpu_list(cpus)})")
    try:
        os.sched_setaffinity(0, {cpu})
    except OSError as exc:
        raise UserError(f"--cpu {cpu}: cannot pin the loop thread: {exc.strerror or exc}") from None
    return lambda: os.sched_setaffinity(0, cpus)


def _set_fifo(priority: int) -> Callable[[], None]:
    setter = getattr(os, "sched_setscheduler", None)
    if setter is None or not hasattr(os, "SCHED_FIFO"):
        raise UserError(f"--rt-priority {priority}: real-time scheduling is not supported on this platform")
    lo, hi = os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO)
    if not lo <= priority <= hi:
        raise UserError(f"--rt-priority: must be {lo}-{hi} (SCHED_FIFO), got {priority}")
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        setter(0, os.SCHED_FIFO | getattr(os, "SCHED_RESET_ON_FORK", 0), os.sched_param(priority))
    except PermissionError:
        raise UserError(f"--rt-priority {priority}: not permitted (SCHED_FIFO needs root, CAP_SYS_NICE or "
                        f"LimitRTPRIO={priority}; see deploy/README.md)") from None
    except OSError as exc:
        raise UserError(f"--rt-priority {priority}: cannot set SCHED_FIFO: {exc.strerror or exc}") from None
    return lambda: setter(0, policy & ~getattr(os, "SCHED_RESET_ON_FORK", 0), param)


def _set_fifo_others(priority: int) -> Callable[[], None]:
    """SCHED_FIFO at ``priority`` for every thread of this process but the caller (Linux)."""
    flag = f"--rt-io-priority {priority}"
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        raise UserError(f"{flag}: needs Linux (/proc/self/task lists the threads)") from None
    me = threading.get_native_id()
    reset = getattr(os, "SCHED_RESET_ON_FORK", 0)
    undo: list[tuple[int, int, os.sched_param]] = []

    def restore() -> None:
        for tid, policy, param in undo:
            with contextlib.suppress(OSError):  # a thread may have ended meanwhile
                os.sched_setscheduler(tid, policy & ~reset, param)

    for tid in tids:
        if tid == me:
            continue
        try:
            policy, param = os.sched_getscheduler(tid), os.sched_getparam(tid)
            os.sched_setscheduler(tid, os.SCHED_FIFO | reset, os.sched_param(priority))
        except ProcessLookupError:
            continue  # ended between the listing and now
        except PermissionError:
            restore()
            raise UserError(f"{flag}: not permitted (SCHED_FIFO needs root, CAP_SYS_NICE or "
                            f"LimitRTPRIO; see deploy/README.md)") from None
        except OSError as exc:
            restore()
            raise UserError(f"{flag}: cannot set SCHED_FIFO on thread {tid}: {exc.strerror or exc}") from None
        undo.append((tid, policy, param))
    return restore


def _cpu_list(cpus: set[int]) -> str:
    return ",".join(str(c) for c in sorted(cpus))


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
