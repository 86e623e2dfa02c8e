"""Network impairment injected on the receive path, per stream and direction.

The kernel here has no netem, so delay, jitter, loss, burst loss, duplication and
reordering are applied in the application, after Zenoh hands a sample over and before
the site sees it. Everything is seeded so an experiment is reproducible.

Pure part: :class:`ImpairmentModel` decides, for each arriving sample, the delivery
times of its copies (none if lost). I/O part: :class:`DelayLine` holds samples until
their delivery time on one scheduler thread.
"""

from __future__ import annotations

import heapq
import itertools
import random
import threading
import time
import tomllib
import traceback
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

from telecath.core.errors import UserError
from telecath.core.units import parse_duration, parse_fraction, parse_positive_float

DIRECTIONS = ("master_to_follower", "follower_to_master")
_DIRECTION_ALIASES = {
    "m2f": "master_to_follower",
    "master_to_follower": "master_to_follower",
    "f2m": "follower_to_master",
    "follower_to_master": "follower_to_master",
}


@dataclass(frozen=True)
class ImpairmentSpec:
    """Impairment of one stream in one direction.

    delay_s: constant one-way delay (s). jitter_s: standard deviation of a Gaussian
    added to it (s, clipped at ±3σ and at zero delay). reorder: with jitter, let
    samples overtake each other (False keeps FIFO order). loss: long-run loss
    probability. burst: mean length of a loss burst in samples; 1 (or None) means
    independent (Bernoulli) loss, > 1 a Gilbert–Elliott channel. duplicate: probability
    that a delivered sample is delivered twice.
    """

    delay_s: float = 0.0
    jitter_s: float = 0.0
    reorder: bool = False
    loss: float = 0.0
    burst: float | None = None
    duplicate: float = 0.0

    def is_zero(self) -> bool:
        return self.delay_s == 0 and self.jitter_s == 0 and self.loss == 0 and self.duplicate == 0

    def describe(self) -> str:
        if self.is_zero():
            return "none"
        parts = []
        if self.delay_s:
            parts.append(f"delay {self.delay_s * 1e3:g}ms")
        if self.jitter_s:
            parts.append(f"jitter {self.jitter_s * 1e3:g}ms{' reorder' if self.reorder else ''}")
        if self.loss:
            kind = f"burst {self.burst:g}" if self.burst and self.burst > 1 else "bernoulli"
            parts.append(f"loss {self.loss * 100:g}% ({kind})")
        if self.duplicate:
            parts.append(f"dup {self.duplicate * 100:g}%")
        return ", ".join(parts)


@dataclass(frozen=True)
class ImpairmentProfile:
    """Impairment for every (direction, stream); ``streams`` overrides the direction default."""

    seed: int = 0
    default: dict[str, ImpairmentSpec] = field(
        default_factory=lambda: {d: ImpairmentSpec() for d in DIRECTIONS}
    )
    streams: dict[tuple[str, str], ImpairmentSpec] = field(default_factory=dict)

    def spec_for(self, direction: str, stream: str) -> ImpairmentSpec:
        return self.streams.get((direction, stream), self.default[direction])

    def seed_for(self, direction: str, stream: str) -> int:
        """A per-(direction, stream) seed derived from the profile seed, stable across runs."""
        return zlib.crc32(f"{self.seed}/{direction}/{stream}".encode())

    def is_zero(self) -> bool:
        return all(s.is_zero() for s in self.default.values()) and all(s.is_zero() for s in self.streams.values())

    def to_dict(self) -> dict:
        return {
            "seed": self.seed,
            **{d: self.default[d].describe() for d in DIRECTIONS},
            **{f"{d}.{s}": spec.describe() for (d, s), spec in self.streams.items()},
        }


class ImpairmentModel:
    """Seeded per-sample decisions for one stream in one direction (pure, no clock)."""

    def __init__(self, spec: ImpairmentSpec, seed: int):
        self.spec = spec
        self._rng = random.Random(seed)
        self._bad = False  # Gilbert–Elliott state
        self._last_delivery = float("-inf")
        burst = spec.burst if spec.burst and spec.burst > 1 else None
        if burst is not None and spec.loss > 0:
            if spec.loss >= 1.0:
                self._p_enter_bad, self._p_leave_bad = 1.0, 0.0
            else:
                # Two-state Gilbert channel: every sample in Bad is lost, none in Good.
                # Mean burst = 1/p_leave; stationary loss = p_enter/(p_enter+p_leave).
                self._p_leave_bad = 1.0 / burst
                self._p_enter_bad = min(1.0, spec.loss * self._p_leave_bad / (1.0 - spec.loss))
        else:
            self._p_enter_bad = None
            self._p_leave_bad = None

    def _lost(self) -> bool:
        if self.spec.loss <= 0:
            return False
        if self._p_enter_bad is None:
            return self._rng.random() < self.spec.loss
        if self._bad:
            if self._rng.random() < self._p_leave_bad:
                self._bad = False
        elif self._rng.random() < self._p_enter_bad:
            self._bad = True
        return self._bad

    def _delay(self) -> float:
        spec = self.spec
        if spec.jitter_s <= 0:
            return spec.delay_s
        noise = max(-3.0, min(3.0, self._rng.gauss(0.0, 1.0))) * spec.jitter_s
        return max(0.0, spec.delay_s + noise)

    def delivery_times(self, arrival: float) -> list[float]:
        """Delivery times (same clock as ``arrival``) of the copies of one sample; [] if lost."""
        if self._lost():
            return []
        copies = 2 if self.spec.duplicate > 0 and self._rng.random() < self.spec.duplicate else 1
        times = []
        for _ in range(copies):
            due = arrival + self._delay()
            if not self.spec.reorder:
                due = max(due, self._last_delivery)
                self._last_delivery = due
            times.append(due)
        return times


MAX_PENDING = 20_000  # items in flight across a site's streams: about 15 s of delay on its 1.2 kHz of messages


class DelayLine:
    """Holds items until their due time and hands them to their callback, in due order.

    One daemon thread serves every stream of a process. Callbacks run on that thread
    and must be quick (they drop the item into a mailbox).
    """

    def __init__(self, clock: Callable[[], float] = time.monotonic, max_pending: int = MAX_PENDING,
                 on_drop: Callable[[], None] = lambda: None):
        """max_pending: items held at most; one more is dropped (``dropped``, ``on_drop()``), never queued."""
        self._clock = clock
        self._max_pending = max_pending
        self._on_drop = on_drop
        self.dropped = 0
        self._heap: list[tuple[float, int, Callable, object]] = []
        self._counter = itertools.count()
        self._cv = threading.Condition()
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="telecath-delayline", daemon=True)
        self._thread.start()

    def schedule(self, due: float, callback: Callable[[object], None], item: object) -> None:
        with self._cv:
            if len(self._heap) >= self._max_pending:
                self.dropped += 1
                self._on_drop()
                return
            heapq.heappush(self._heap, (due, next(self._counter), callback, item))
            if self._heap[0][0] == due:
                self._cv.notify()

    def pending(self) -> int:
        with self._cv:
            return len(self._heap)

    def close(self) -> None:
        with self._cv:
            self._closed = True
            self._heap.clear()
            self._cv.notify()
        self._thread.join(timeout=1.0)

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._closed and (not self._heap or self._heap[0][0] > self._clock()):
                    timeout = None if not self._heap else max(0.0, self._heap[0][0] - self._clock())
                    self._cv.wait(timeout)
                if self._closed:
                    return
                _, _, callback, item = heapq.heappop(self._heap)
            try:
                callback(item)
            except Exception:  # a bad callback must not stop every other stream
                traceback.print_exc()


class ImpairedInlet:
    """The receive path of one stream: applies an :class:`ImpairmentModel` then delivers.

    With a zero spec it delivers synchronously in the caller's thread (no added latency).
    """

    def __init__(self, spec: ImpairmentSpec, seed: int, deliver: Callable[[object], None],
                 delay_line: DelayLine | None, clock: Callable[[], float] = time.monotonic):
        self.spec = spec
        self._model = ImpairmentModel(spec, seed)
        self._deliver = deliver
        self._delay_line = delay_line
        self._clock = clock
        self._lock = threading.Lock()
        self.arrived = 0
        self.dropped_by_impairment = 0
        if not spec.is_zero() and delay_line is None:
            raise ValueError("a non-zero impairment needs a DelayLine")

    def push(self, item: object) -> None:
        if self.spec.is_zero():
            self.arrived += 1
            self._deliver(item)
            return
        now = self._clock()
        with self._lock:
            self.arrived += 1
            times = self._model.delivery_times(now)
            if not times:
                self.dropped_by_impairment += 1
        for due in times:
            if due <= now and self.spec.delay_s == 0 and self.spec.jitter_s == 0:
                self._deliver(item)
            else:
                self._delay_line.schedule(due, self._deliver, item)


# ----------------------------------------------------------------------------- parsing

_FLAG_FIELDS = {
    "delay": ("delay_s", "duration"),
    "jitter": ("jitter_s", "duration"),
    "loss": ("loss", "fraction"),
    "burst": ("burst", "burst"),
    "duplicate": ("duplicate", "fraction"),
}


def _parse_value(kind: str, raw, what: str):
    if kind == "duration":
        return parse_duration(raw, what)
    if kind == "fraction":
        return parse_fraction(raw, what)
    if kind == "burst":
        return parse_positive_float(raw, what, minimum=1.0, strict=False)
    raise AssertionError(kind)


def _split_direction(raw: str, flag: str) -> tuple[list[str], str]:
    """``m2f:50ms`` -> (["master_to_follower"], "50ms"); ``50ms`` -> (both, "50ms")."""
    text = str(raw)
    if ":" in text:
        head, value = text.split(":", 1)
        direction = _DIRECTION_ALIASES.get(head.strip())
        if direction is None:
            raise UserError(f"{flag}: unknown direction {head!r} (use m2f or f2m), in {raw!r}")
        return [direction], value
    return list(DIRECTIONS), text


def profile_from_flags(delay=(), jitter=(), loss=(), burst=(), duplicate=(), reorder: bool = False,
                       seed: int = 0, base: ImpairmentProfile | None = None) -> ImpairmentProfile:
    """Build a profile from CLI flag values (each a list of ``VALUE`` or ``m2f:VALUE``/``f2m:VALUE``)."""
    profile = base or ImpairmentProfile(seed=seed)
    per_dir = {d: {} for d in DIRECTIONS}
    for name, values in (("delay", delay), ("jitter", jitter), ("loss", loss), ("burst", burst),
                         ("duplicate", duplicate)):
        attr, kind = _FLAG_FIELDS[name]
        for raw in values or ():
            directions, value = _split_direction(raw, f"--{name}")
            parsed = _parse_value(kind, value, f"--{name}")
            for d in directions:
                per_dir[d][attr] = parsed
    default = dict(profile.default)
    for d in DIRECTIONS:
        changes = per_dir[d]
        if reorder:
            changes["reorder"] = True
        if changes:
            default[d] = replace(default[d], **changes)
    streams = {k: v for k, v in profile.streams.items()}
    return ImpairmentProfile(seed=seed if base is None else (seed or profile.seed), default=default,
                             streams=streams)


def _spec_from_table(table: dict, where: str, base: ImpairmentSpec) -> ImpairmentSpec:
    changes = {}
    for key, raw in table.items():
        if key == "streams":
            continue
        if key == "reorder":
            if not isinstance(raw, bool):
                raise UserError(f"{where}.reorder: expected true or false, got {raw!r}")
            changes["reorder"] = raw
            continue
        if key not in _FLAG_FIELDS:
            raise UserError(f"{where}: unknown field {key!r} (known: {', '.join([*_FLAG_FIELDS, 'reorder'])})")
        attr, kind = _FLAG_FIELDS[key]
        changes[attr] = _parse_value(kind, raw, f"{where}.{key}")
    return replace(base, **changes)


def load_profile(path: str | Path) -> ImpairmentProfile:
    """Read a TOML impairment profile.

    Layout: top-level ``seed``; ``[both]`` for both directions; ``[master_to_follower]`` /
    ``[follower_to_master]`` on top of it; ``[<direction>.streams.<stream>]`` per stream.
    Values as on the command line: ``delay = "50ms"``, ``loss = "2%"``, ``burst = 4``.
    """
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise UserError(f"--profile: file not found: {path}") from None
    except tomllib.TOMLDecodeError as exc:
        raise UserError(f"--profile: {path}: invalid TOML: {exc}") from None
    known = {"seed", "both", *DIRECTIONS}
    for key in data:
        if key not in known:
            raise UserError(f"--profile: {path}: unknown section or field {key!r} (known: {', '.join(sorted(known))})")
    seed = data.get("seed", 0)
    if not isinstance(seed, int):
        raise UserError(f"--profile: {path}: seed must be an integer, got {seed!r}")
    both = _spec_from_table(data.get("both", {}), f"{path.name}: both", ImpairmentSpec())
    default, streams = {}, {}
    for d in DIRECTIONS:
        table = data.get(d, {})
        default[d] = _spec_from_table(table, f"{path.name}: {d}", both)
        for stream, sub in (table.get("streams") or {}).items():
            streams[(d, stream)] = _spec_from_table(sub, f"{path.name}: {d}.streams.{stream}", default[d])
    return ImpairmentProfile(seed=seed, default=default, streams=streams)
