"""The handle's motion from quantized encoder counts: :class:`EncoderEstimator` for the simulated
haptic handle (inside the haptic loop), :class:`EncoderFit` (a 30 ms line) for the serial driver of
the real handle and the in-process scripted master that models it (see EncoderFit for why).

What a count sequence says exactly is when the handle crossed a count's edge: a count that changes
between two samples crossed the boundary half-way between the two counts, between the two sample
times. :class:`EncoderEstimator` keeps those crossings ("edges") and, per axis, fits the edges of the
last ``window_s`` (at least the newest ``MIN_EDGES``): a line, with the edges of the newest run that
one straight line crosses inside their sample intervals placed where it crosses them (so uneven
sample intervals do not scatter a steady speed), plus as much of a quadratic's bend as the edges'
timing can tell from noise. The velocity is the fit's slope at the newest sample, the position its
value there inside the count read.

Why not a line through the raw counts: a least-squares line's slope is the velocity of the window's
middle, 15 ms of lag over 30 ms; a short line or a low-pass of the per-tick difference is noisy,
because between edges the counts carry no motion at all (one count per ms or nothing). Edges are
exact positions, so a fit through them needs no long window to be quiet, and the bend makes it
follow a turning handle (tests/master_site/test_encoder.py measures both against the line).

Between edges the estimate decays: since the newest edge the handle has stayed inside one count,
so its mean speed since then is below one count over the time since; the velocity is clamped to
that (the 1/T method's bound), which brings a stopped handle to rest without a new edge.

``travel_slack``: for a reader whose positions are the counts themselves (the simulated haptic
handle), the velocity is kept consistent with them: where its integral runs past the count read
± the slack (counts), the excess is taken back at ``TRAVEL_PULL_PER_S``. TDPA books the master
port's energy with this velocity and the follower's with the positions sent; a velocity that runs
on after the handle stopped at the wall is energy neither side has, and the lag tdpa contact
oscillated with the line (and with this fit alone). A hard clamp (no slack) makes the velocity
pause or jump at each count, which TDPA's damper over a long round trip turns into force noise.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence

DEFAULT_WINDOW_S = 0.040
LINE_WINDOW_S = 0.030  # EncoderFit's
MAX_EDGE_AGE_S = 0.25  # older edges say nothing about the motion now (below 1 count per 0.25 s: at rest)
MIN_EDGES = 3  # a quadratic's three points; with two, the line through them (the 1/T method)
MIN_QUADRATIC_SPAN_S = 0.004  # edges closer together than this in time fit a line, not a curve
CURVATURE_EVIDENCE = 1.0  # the quadratic's residual gain (in edge scatters) at which half its bend is taken
INSIDE_COUNT = 0.5 - 1e-6  # counts: a position read inside the count quantizes back to it
TRAVEL_PULL_PER_S = 100.0  # travel_slack: the integral's excess past the slack is taken back at this rate
TIMING_FLOOR = 1e-4  # counts²: the least scatter assumed of an edge (at rest)


class EncoderEstimator:
    """Per axis, the motion through the count edges of the last ``window_s`` (s) of the encoder's clock.

    ``count_sizes``: one count per axis, in the units positions are wanted in (mm, deg...).
    ``update(t, counts)``: the encoder's time (s) and its integer counts per axis; returns the velocities
    (units/s). A sample whose time is not newer than the last one changes nothing. ``travel_slack``
    (counts, None: off): the velocities' integral is pulled back within the count read ± this."""

    def __init__(self, count_sizes: Sequence[float], window_s: float = DEFAULT_WINDOW_S,
                 travel_slack: float | None = None):
        if not window_s > 0:
            raise ValueError(f"window_s must be > 0, got {window_s!r}")
        if not count_sizes or not all(c > 0 for c in count_sizes):
            raise ValueError(f"count_sizes must be > 0, got {count_sizes!r}")
        if travel_slack is not None and not travel_slack >= 0:
            raise ValueError(f"travel_slack must be >= 0 or None, got {travel_slack!r}")
        self.count_sizes = tuple(float(c) for c in count_sizes)
        self.window_s = window_s
        self.travel_slack = travel_slack
        self.reset()

    def reset(self) -> None:
        n = len(self.count_sizes)
        self._t: float | None = None
        self._counts: tuple[int, ...] = (0,) * n
        self._edges: list[deque[tuple[float, float]]] = [deque() for _ in range(n)]  # (t, boundary in counts)
        # per axis: the edges fitted (oldest, newest) and the fit (t_ref, c0, c1, c2) about t_ref: counts, /s, /s²
        self._fitted: list[tuple | None] = [None] * n
        self._fits: list[tuple[float, float, float, float] | None] = [None] * n
        self._velocity = [0.0] * n
        self._travel = [0.0] * n  # counts: the reported velocities integrated (inside the count read, +-slack)

    @property
    def newest_t(self) -> float | None:
        return self._t

    def update(self, t: float, counts: Sequence[int]) -> list[float]:
        counts = tuple(int(c) for c in counts)
        if len(counts) != len(self.count_sizes):
            raise ValueError(f"expected {len(self.count_sizes)} counts, got {len(counts)}")
        if self._t is not None and t <= self._t:
            return self.velocity()
        previous_t, previous = self._t, self._counts
        self._t, self._counts = t, counts
        for axis, (edges, c) in enumerate(zip(self._edges, counts)):
            if previous_t is not None and c != previous[axis]:
                edges.append((0.5 * (t + previous_t), 0.5 * (c + previous[axis]), t - previous_t))
            while edges and edges[0][0] < t - MAX_EDGE_AGE_S:
                edges.popleft()
            selected = _window_edges(edges, t, self.window_s)
            key = (selected[0], selected[-1], len(selected)) if selected else None
            if key != self._fitted[axis]:  # the edges in the window changed: fit them again
                self._fitted[axis], self._fits[axis] = key, _fit_edges(selected)
            slope = _bounded_slope(self._fits[axis], edges, t)
            if previous_t is None:
                self._travel[axis] = float(c)
            else:
                dt, travel, slack = t - previous_t, self._travel[axis], self.travel_slack
                moved = travel + slope * dt
                if slack is not None:
                    excess = moved - min(c + 0.5 + slack, max(c - 0.5 - slack, moved))
                    moved -= excess * min(1.0, TRAVEL_PULL_PER_S * dt)
                    slope = (moved - travel) / dt
                self._travel[axis] = moved
            self._velocity[axis] = slope * self.count_sizes[axis]
        return self.velocity()

    def velocity(self) -> list[float]:
        """The velocities at the newest sample (units/s); zeros before two edges."""
        return list(self._velocity)

    def position(self, t: float) -> list[float]:
        """The positions at time ``t`` (units): the fit at the newest sample, inside the count read there,
        followed from there at the velocity (a reader between samples: the board's clock at the host's tick)."""
        out = []
        for fit, c, v, size in zip(self._fits, self._counts, self._velocity, self.count_sizes):
            q = float(c)
            if fit is not None and self._t is not None:
                dt = self._t - fit[0]
                q = min(c + INSIDE_COUNT, max(c - INSIDE_COUNT, fit[1] + fit[2] * dt + fit[3] * dt * dt))
            out.append(q * size + (v * (t - self._t) if self._t is not None else 0.0))
        return out


def _window_edges(edges: deque[tuple[float, float]], t: float, window_s: float) -> list[tuple[float, float]]:
    """The edges of the window ending at ``t``, at least the newest MIN_EDGES (none with fewer than two)."""
    n = len(edges)
    if n < 2:
        return []
    first = max(0, n - MIN_EDGES)
    while first > 0 and edges[first - 1][0] >= t - window_s:
        first -= 1
    return [edges[i] for i in range(first, n)]


def _fit_edges(selected: list[tuple[float, float, float]]) -> tuple[float, float, float, float] | None:
    """Weighted least squares through the edges (t, boundary, width of the sample interval it was seen
    in): the line, plus as much of the quadratic's bend as the edges' timing can tell from noise. An
    edge's time is known to its interval (uniform: width²/12), so at speed v it scatters off the line
    by v² width²/12 counts² (its weight is the inverse); the quadratic's gain in weighted residual (in
    scatters, F) is how sure the bend is, and the bend is taken in by F / (F + CURVATURE_EVIDENCE).
    Returns (t_ref, coefficients about t_ref: counts, counts/s, counts/s²), t_ref the newest edge's time."""
    if not selected:
        return None
    t_ref = selected[-1][0]
    selected = _refined(selected)
    points = [(te - t_ref, b, 1.0 / (w * w)) for te, b, w in selected]
    line = _least_squares(points, 1)  # the speed that scales the scatter: by the widths alone
    if line is None:
        return None
    points = [(x, y, 1.0 / (line[1] ** 2 * w * w / 12.0 + TIMING_FLOOR)) for (x, y, _), (_t, _b, w)
              in zip(points, selected)]
    line = _least_squares(points, 1)
    if line is None or len(points) < 3 or points[-1][0] - points[0][0] < MIN_QUADRATIC_SPAN_S:
        return None if line is None else (t_ref, *line)
    quadratic = _least_squares(points, 2)
    if quadratic is None:
        return (t_ref, *line)
    evidence = max(0.0, _residual(points, line) - _residual(points, quadratic))
    share = evidence / (evidence + CURVATURE_EVIDENCE)
    return (t_ref, *(a + share * (b - a) for a, b in zip(line, quadratic)))


def _refined(selected: list[tuple[float, float, float]]) -> list[tuple[float, float, float]]:
    """The edges with the newest ones' times where one straight line crosses them all inside their
    sample intervals: the longest such run back from the newest edge, the line the least-squares line
    of its edges kept inside its feasible slopes (and then intercepts). At a steady speed the run spans the window and its edges
    fall on that line, so sample intervals of uneven length (a loaded host sees the board's states
    1 to 8 ms apart) do not scatter them; where the handle turns the run is short, and the edges
    before it say by how much the path bends."""
    n = len(selected)
    lo, hi, first = -math.inf, math.inf, n - 1
    for k in range(n - 2, -1, -1):
        slopes = _slopes_through(selected[k], selected[k + 1:], lo, hi)
        if slopes is None:
            break
        (lo, hi), first = slopes, k
    if first == n - 1:
        return selected
    run = selected[first:]
    fit = _least_squares([(t - run[-1][0], b, 1.0 / (w * w)) for t, b, w in run], 1)
    if fit is None:
        return selected
    v = min(hi, max(lo, fit[1]))
    early, late = (-0.5, 0.5) if v > 0 else (0.5, -0.5)
    a_lo = max(b - v * (t + late * w) for t, b, w in run)
    a_hi = min(b - v * (t + early * w) for t, b, w in run)
    a = min(a_hi, max(a_lo, fit[0] - v * run[-1][0]))
    return selected[:first] + [(min(t + w / 2, max(t - w / 2, (b - a) / v)), b, w) for t, b, w in run]


def _slopes_through(edge: tuple[float, float, float], later: list[tuple[float, float, float]], lo: float,
                    hi: float) -> tuple[float, float] | None:
    """The slopes (counts/s) within [lo, hi] of a line that crosses ``edge`` and every ``later`` edge inside
    their sample intervals (t ± width/2); None if there is none (a turn: a boundary crossed twice)."""
    tk, bk, wk = edge
    for tj, bj, wj in later:
        db, gap_lo, gap_hi = bj - bk, (tj - wj / 2) - (tk + wk / 2), (tj + wj / 2) - (tk - wk / 2)
        if db == 0:
            return None
        if db > 0:
            lo, hi = max(lo, db / gap_hi), min(hi, db / gap_lo if gap_lo > 0 else math.inf)
        else:
            lo, hi = max(lo, db / gap_lo if gap_lo > 0 else -math.inf), min(hi, db / gap_hi)
        if lo > hi:
            return None
    return lo, hi


def _residual(points: list[tuple[float, float, float]], coef: tuple[float, float, float]) -> float:
    return sum(w * (y - coef[0] - coef[1] * x - coef[2] * x * x) ** 2 for x, y, w in points)


def _least_squares(points: list[tuple[float, float, float]], order: int) -> tuple[float, float, float] | None:
    """Polynomial of ``order`` (1 or 2) through weighted (x, y, weight) points by the normal equations,
    x scaled to ms; (c0, c1, c2) with c2 = 0 for a line."""
    k = order + 1
    sums = [0.0] * (2 * order + 1)  # sum of w x^i
    rhs = [0.0] * k  # sum of w y x^i
    for x, y, w in points:
        xm, power = x * 1e3, w
        for i in range(2 * order + 1):
            sums[i] += power
            if i < k:
                rhs[i] += y * power
            power *= xm
    coef = _solve([[sums[i + j] for j in range(k)] for i in range(k)], rhs)
    if coef is None:
        return None
    c = coef + [0.0] * (3 - k)
    return c[0], c[1] * 1e3, c[2] * 1e6


def _solve(a: list[list[float]], b: list[float]) -> list[float] | None:
    """Gaussian elimination with partial pivoting for a 2x2 or 3x3 system; None if singular."""
    n = len(b)
    m = [row[:] + [b[i]] for i, row in enumerate(a)]
    for col in range(n):
        pivot = max(range(col, n), key=lambda r: abs(m[r][col]))
        if abs(m[pivot][col]) < 1e-12:
            return None
        m[col], m[pivot] = m[pivot], m[col]
        for r in range(col + 1, n):
            f = m[r][col] / m[col][col]
            for j in range(col, n + 1):
                m[r][j] -= f * m[col][j]
    x = [0.0] * n
    for r in range(n - 1, -1, -1):
        x[r] = (m[r][n] - sum(m[r][j] * x[j] for j in range(r + 1, n))) / m[r][r]
    return x


def _bounded_slope(fit: tuple[float, float, float, float] | None, edges: deque[tuple[float, float, float]],
                   t: float) -> float:
    """The fit's slope at ``t`` (counts/s), at most one count over the time since the newest edge was seen
    (it was crossed before then: the mean speed since is below that, whatever the sample intervals)."""
    if fit is None or not edges:
        return 0.0
    t_ref, _c0, c1, c2 = fit
    t_edge, _boundary, width = edges[-1]
    bound = 1.0 / max(t - (t_edge + 0.5 * width), 1e-6)
    return max(-bound, min(bound, c1 + 2.0 * c2 * (t - t_ref)))


class EncoderFit:
    """Per axis, the least-squares line through the positions of the last ``window_s`` (s): the serial
    driver's reader (and the in-process scripted master's, which models the same handle). Its slope is
    the velocity of the window's middle (15 ms of lag over 30 ms); over the host's uneven view of the
    board's states it is quieter than :class:`EncoderEstimator` (whose bend gave the emulated demo
    over_speed drops, and whose line alone tracked R and B worse: benchmarks/serial_latency.py --demo).

    ``update(t, q)``: the encoder's time (s) and positions (one value per axis, any units); returns
    the velocities (units/s). The oldest sample kept is the newest at or before the window's start,
    so a reader that saw few samples (a host that saw no state for a while) still fits over the
    whole window, not over its last two samples a tick apart."""

    def __init__(self, window_s: float = LINE_WINDOW_S):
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


__all__ = ["EncoderEstimator", "EncoderFit", "DEFAULT_WINDOW_S", "LINE_WINDOW_S"]
