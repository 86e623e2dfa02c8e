"""Experiment scenarios: TOML files of waypoints in actuation space (T mm, R deg, B deg).

A scenario is played by the scripted master (``telecath master --scenario FILE``) as a pure
function of time, like every :mod:`sim.scripted` motion. Its timeline:

    lead-in hold (at the start pose) -> setup segments (once) -> cycle segments x repeat -> teardown (once)

Each segment moves all three joints together from the previous waypoint to ``to`` (a
straight line in joint space, so a spiral's T and R advance together), with a constant
speed and short raised-cosine speed ramps at both ends, then dwells ``dwell_s``. A
segment's duration is the shortest one whose peak joint speed stays at ``speed_fraction``
of the follower's speed limit per DOF (read at run time from the limits passed in), or the
``duration_s`` written in the file, which must not be faster.

File format (``sim/data/scenarios/*.toml``, see docs/experiments.md)::

    name = "circular"
    description = "..."
    kind = "path"             # "path" (errors along the cycle) or "approach" (points)
    repeat = 5
    start = [0, 0, 0]         # pose at t = 0 (the follower's home; default [0, 0, 0])
    lead_in_s = 1.0           # hold before moving (the master engages here)
    speed_fraction = 0.9
    ramp_s = 0.3
    [mocap]                   # simulated motion capture (sim/mocap.py)
    rate_hz = 250
    noise_cm = 0.03
    marker_g = 2.0            # the marker's mass, loading the tip at the follower
    [[setup]]                 # once, before the repeats
    to = [55, 0, 0]
    [[cycle]]                 # every repeat; measured
    to = [55, 360, 25]
    [[teardown]]              # once, at the end
    to = [0, 0, 0]

Segment keys: ``to`` (required, 3 numbers), ``duration_s``, ``dwell_s`` (default 0),
``label``, and for ``approach`` scenarios ``point = true`` to measure the dwell's end as an
approach point. Errors are :class:`ScenarioError` (a ``UserError``) naming file and field.
"""

from __future__ import annotations

import math
import tomllib
from bisect import bisect_right
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path

from telecath.core.errors import UserError
from telecath.core.joints import JointLimits, Joints

KINDS = ("path", "approach")
SECTIONS = ("setup", "cycle", "teardown")
DEFAULT_SPEED_FRACTION = 0.9
DEFAULT_RAMP_S = 0.3
DEFAULT_LEAD_IN_S = 1.0
DEFAULT_REPEAT = 5
POINT_WINDOW_S = 0.5  # an approach point is the mean tip position over the last this-much of its dwell
_TOP_KEYS = {"name", "description", "kind", "repeat", "start", "lead_in_s", "speed_fraction", "ramp_s", "mocap",
             *SECTIONS}
_SEGMENT_KEYS = {"to", "duration_s", "dwell_s", "label", "point"}
_MOCAP_KEYS = {"rate_hz", "noise_cm", "seed", "dropout", "marker_g"}


class ScenarioError(UserError):
    """A scenario file is invalid (the message names the file and the field)."""


@dataclass(frozen=True)
class SegmentSpec:
    """A waypoint as written in the file (duration not resolved yet)."""

    to: Joints
    duration_s: float | None = None
    dwell_s: float = 0.0
    label: str = ""
    point: bool = False


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    kind: str
    repeat: int
    start: Joints
    lead_in_s: float
    speed_fraction: float
    ramp_s: float
    setup: tuple[SegmentSpec, ...]
    cycle: tuple[SegmentSpec, ...]
    teardown: tuple[SegmentSpec, ...]
    mocap: dict = field(default_factory=dict)
    source: str = ""

    def with_repeat(self, repeat: int) -> "Scenario":
        if not (isinstance(repeat, int) and repeat >= 1):
            raise ScenarioError(f"{self.source or self.name}: repeat must be an integer >= 1, got {repeat!r}")
        return replace(self, repeat=repeat)

    def points(self) -> list[Joints]:
        """The approach points of one cycle, in order."""
        return [s.to for s in self.cycle if s.point]


# ----------------------------------------------------------------------------- parsing
def _where(source: str, path: str) -> str:
    return f"{source}: {path}" if path else source


def _number(value, source: str, path: str, minimum: float | None = None, strict: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ScenarioError(f"{_where(source, path)}: expected a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ScenarioError(f"{_where(source, path)}: must be finite, got {value!r}")
    if minimum is not None and (value <= minimum if strict else value < minimum):
        raise ScenarioError(f"{_where(source, path)}: must be {'>' if strict else '>='} {minimum:g}, got {value:g}")
    return value


def _joints(value, source: str, path: str) -> Joints:
    if not isinstance(value, list) or len(value) != 3:
        raise ScenarioError(f"{_where(source, path)}: expected [T_mm, R_deg, B_deg], got {value!r}")
    return Joints.of(_number(v, source, f"{path}[{i}]") for i, v in enumerate(value))


def _unknown(table: dict, allowed: set, source: str, path: str) -> None:
    extra = sorted(set(table) - allowed)
    if extra:
        raise ScenarioError(f"{_where(source, path)}: unknown key {extra[0]!r} (known: {', '.join(sorted(allowed))})")


def _segment(table, source: str, path: str, kind: str) -> SegmentSpec:
    if not isinstance(table, dict):
        raise ScenarioError(f"{_where(source, path)}: expected a table with 'to', got {table!r}")
    _unknown(table, _SEGMENT_KEYS, source, path)
    if "to" not in table:
        raise ScenarioError(f"{_where(source, path)}: missing 'to' = [T_mm, R_deg, B_deg]")
    duration = table.get("duration_s")
    point = table.get("point", False)
    if not isinstance(point, bool):
        raise ScenarioError(f"{_where(source, path + '.point')}: expected true or false, got {point!r}")
    if point and kind != "approach":
        raise ScenarioError(f"{_where(source, path + '.point')}: points belong to kind = \"approach\" scenarios")
    dwell = _number(table.get("dwell_s", 0.0), source, f"{path}.dwell_s", 0.0)
    if point and dwell < POINT_WINDOW_S:
        raise ScenarioError(f"{_where(source, path + '.dwell_s')}: an approach point needs a dwell of at least "
                            f"{POINT_WINDOW_S:g} s (its position is averaged over the last {POINT_WINDOW_S:g} s)")
    label = table.get("label", "")
    if not isinstance(label, str):
        raise ScenarioError(f"{_where(source, path + '.label')}: expected a string, got {label!r}")
    return SegmentSpec(to=_joints(table["to"], source, f"{path}.to"),
                       duration_s=None if duration is None else _number(duration, source, f"{path}.duration_s", 0.0),
                       dwell_s=dwell, label=label, point=point)


def parse_scenario(text: str, source: str = "<scenario>") -> Scenario:
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{source}: not valid TOML: {exc}") from None
    _unknown(doc, _TOP_KEYS, source, "")
    name = doc.get("name")
    if not isinstance(name, str) or not name.strip():
        raise ScenarioError(f"{source}: name: a non-empty string is required")
    kind = doc.get("kind", "path")
    if kind not in KINDS:
        raise ScenarioError(f"{source}: kind: expected one of {', '.join(KINDS)}, got {kind!r}")
    repeat = doc.get("repeat", DEFAULT_REPEAT)
    if isinstance(repeat, bool) or not isinstance(repeat, int) or repeat < 1:
        raise ScenarioError(f"{source}: repeat: expected an integer >= 1, got {repeat!r}")
    fraction = _number(doc.get("speed_fraction", DEFAULT_SPEED_FRACTION), source, "speed_fraction", 0.0, strict=True)
    if fraction > 1.0:
        raise ScenarioError(f"{source}: speed_fraction: at most 1 (the follower drops over-speed setpoints), "
                            f"got {fraction:g}")
    sections = {}
    for section in SECTIONS:
        items = doc.get(section, [])
        if not isinstance(items, list):
            raise ScenarioError(f"{source}: {section}: expected an array of tables ([[{section}]])")
        sections[section] = tuple(_segment(t, source, f"{section}[{i}]", kind) for i, t in enumerate(items))
    if not sections["cycle"]:
        raise ScenarioError(f"{source}: cycle: at least one [[cycle]] segment is required")
    if kind == "approach" and not any(s.point for s in sections["cycle"]):
        raise ScenarioError(f"{source}: an approach scenario needs [[cycle]] segments with point = true")
    mocap = doc.get("mocap", {})
    if not isinstance(mocap, dict):
        raise ScenarioError(f"{source}: mocap: expected a table")
    _unknown(mocap, _MOCAP_KEYS, source, "mocap")
    description = doc.get("description", "")
    if not isinstance(description, str):
        raise ScenarioError(f"{source}: description: expected a string")
    return Scenario(
        name=name.strip(), description=description, kind=kind, repeat=repeat,
        start=_joints(doc.get("start", [0, 0, 0]), source, "start"),
        lead_in_s=_number(doc.get("lead_in_s", DEFAULT_LEAD_IN_S), source, "lead_in_s", 0.0),
        speed_fraction=fraction, ramp_s=_number(doc.get("ramp_s", DEFAULT_RAMP_S), source, "ramp_s", 0.0),
        setup=sections["setup"], cycle=sections["cycle"], teardown=sections["teardown"], mocap=dict(mocap),
        source=source,
    )


def builtin_names() -> list[str]:
    folder = resources.files("sim").joinpath("data", "scenarios")
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))


def load_scenario(name_or_path: str) -> Scenario:
    """A built-in scenario by name (``circular``) or a TOML file by path."""
    path = Path(name_or_path)
    if name_or_path.endswith(".toml") or path.is_file():
        if not path.is_file():
            raise ScenarioError(f"{name_or_path}: scenario file not found")
        return parse_scenario(path.read_text(encoding="utf-8"), str(path))
    resource = resources.files("sim").joinpath("data", "scenarios", f"{name_or_path}.toml")
    if not resource.is_file():
        raise ScenarioError(f"--scenario: unknown scenario {name_or_path!r} (built in: {', '.join(builtin_names())}; "
                            "or give a FILE.toml)")
    return parse_scenario(resource.read_text(encoding="utf-8"), f"{name_or_path}.toml")


# ----------------------------------------------------------------------------- timeline
@dataclass(frozen=True)
class Segment:
    """A resolved segment: [t0, t0 + duration) moving, then [.., t_end) dwelling at ``end``."""

    section: str  # setup | cycle | teardown
    repeat: int  # cycle repeat index (0-based); -1 outside the cycle
    index: int  # index within its section
    label: str
    start: Joints
    end: Joints
    t0: float
    duration_s: float
    dwell_s: float
    ramp_s: float
    point: bool

    @property
    def t_move_end(self) -> float:
        return self.t0 + self.duration_s

    @property
    def t_end(self) -> float:
        return self.t0 + self.duration_s + self.dwell_s


def _profile(t: float, duration: float, ramp: float) -> tuple[float, float]:
    """Normalized progress s in [0, 1] and ds/dt at t in [0, duration]: constant speed, raised-cosine ramps."""
    if duration <= 0:
        return 1.0, 0.0
    ramp = min(ramp, duration / 2)
    v = 1.0 / (duration - ramp)  # peak speed: the ramps each cover v * ramp / 2
    if t <= 0:
        return 0.0, 0.0
    if t >= duration:
        return 1.0, 0.0
    if ramp > 0 and t < ramp:
        w = math.pi / ramp
        return v * (t / 2 - math.sin(w * t) / (2 * w)), v * (1 - math.cos(w * t)) / 2
    if ramp > 0 and t > duration - ramp:
        s, ds = _profile(duration - t, duration, ramp)
        return 1.0 - s, ds
    return v * (ramp / 2 + (t - ramp)), v


def minimum_duration(delta: Joints, max_speed: Joints, fraction: float, ramp_s: float) -> float:
    """Shortest duration of a move ``delta`` whose peak speed per DOF is at most ``fraction * max_speed``."""
    need = max(abs(d) / (fraction * v) for d, v in zip(delta.as_tuple(), max_speed.as_tuple()))
    return 0.0 if need == 0 else need + ramp_s


class ScenarioMotion:
    """A scenario resolved against the follower's speed limits: t -> (position, velocity).

    Callable like a :class:`sim.scripted.ScriptedMotion` trajectory. ``segments`` is the
    whole timeline; ``duration_s`` its end (the pose then holds).
    """

    def __init__(self, scenario: Scenario, limits: JointLimits = JointLimits()):
        self.scenario = scenario
        self.max_speed = limits.max_speed
        segments: list[Segment] = []
        t = scenario.lead_in_s
        at = scenario.start
        plan = [("setup", -1, scenario.setup)]
        plan += [("cycle", r, scenario.cycle) for r in range(scenario.repeat)]
        plan += [("teardown", -1, scenario.teardown)]
        for section, repeat, specs in plan:
            for i, spec in enumerate(specs):
                delta = spec.to - at
                need = minimum_duration(delta, self.max_speed, scenario.speed_fraction, scenario.ramp_s)
                if spec.duration_s is None:
                    duration = need
                elif spec.duration_s + 1e-9 < need:
                    where = f"{scenario.source or scenario.name}: {section}[{i}].duration_s"
                    raise ScenarioError(f"{where}: {spec.duration_s:g} s is too fast for the follower's speed limits "
                                        f"{self.max_speed.as_tuple()} x speed_fraction {scenario.speed_fraction:g}; "
                                        f"needs at least {need:.2f} s (or leave duration_s out)")
                else:
                    duration = spec.duration_s
                segments.append(Segment(section, repeat, i, spec.label or f"{section}{i}", at, spec.to, t, duration,
                                        spec.dwell_s, scenario.ramp_s, spec.point))
                t += duration + spec.dwell_s
                at = spec.to
        self.segments = tuple(segments)
        self._starts = [s.t0 for s in self.segments]
        self.duration_s = t
        self.end = at

    def segment_at(self, t: float) -> Segment | None:
        """The segment whose [t0, t_end) holds t (None in the lead-in or after the end)."""
        i = bisect_right(self._starts, t) - 1
        if i < 0:
            return None
        seg = self.segments[i]
        return seg if t < seg.t_end else None

    def __call__(self, t: float) -> tuple[Joints, Joints]:
        seg = self.segment_at(t)
        if seg is None:
            if t < self.scenario.lead_in_s or not self.segments:
                return self.scenario.start, Joints.ZERO
            return self.end, Joints.ZERO
        s, ds = _profile(t - seg.t0, seg.duration_s, seg.ramp_s)
        delta = seg.end - seg.start
        return (Joints.of(a + s * d for a, d in zip(seg.start.as_tuple(), delta.as_tuple())),
                Joints.of(ds * d for d in delta.as_tuple()))

    def cycle_window(self, repeat: int) -> tuple[float, float]:
        """[start, end) of one repeat of the cycle (s)."""
        segs = [s for s in self.segments if s.section == "cycle" and s.repeat == repeat]
        return segs[0].t0, segs[-1].t_end

    def peak_speed(self) -> Joints:
        """Largest |velocity| per DOF over the timeline (sampled at 1 ms)."""
        peak = [0.0, 0.0, 0.0]
        n = int(self.duration_s * 1000) + 1
        for k in range(n):
            _, v = self(k * 1e-3)
            peak = [max(p, abs(x)) for p, x in zip(peak, v.as_tuple())]
        return Joints.of(peak)
