"""Scripted operator motions for the master: handle position as a pure function of time.

Each motion maps t (s since start) to (position, velocity) in master handle units
(T mm, R deg, B deg). They start at rest at zero and stay within the follower's
default speed limits.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from sim.operator import _smooth as _ramp  # a -> b with a raised cosine over [t0, t1]
from sim.scenario import ScenarioMotion, load_scenario
from telecath.core.errors import UserError
from telecath.core.joints import JointLimits, Joints


@dataclass(frozen=True)
class ScriptedMotion:
    name: str
    description: str
    trajectory: Callable[[float], tuple[Joints, Joints]]
    duration_s: float | None = None  # how long the script runs when no duration is given (None: 10 s)

    def __call__(self, t: float) -> tuple[Joints, Joints]:
        return self.trajectory(max(0.0, t))


def _raised_cosine(t: float, amplitude: float, period: float) -> tuple[float, float]:
    """0 -> amplitude -> 0 smoothly: a(1-cos)/2, and its derivative."""
    w = 2 * math.pi / period
    return amplitude * (1 - math.cos(w * t)) / 2, amplitude * w * math.sin(w * t) / 2


def _sine(t: float, amplitude: float, period: float) -> tuple[float, float]:
    w = 2 * math.pi / period
    return amplitude * math.sin(w * t), amplitude * w * math.cos(w * t)


def _sweep(t: float) -> tuple[Joints, Joints]:
    tp, tv = _raised_cosine(t, 40.0, 8.0)
    rp, rv = _sine(t, 60.0, 10.0)
    bp, bv = _sine(t, 25.0, 5.0)
    return Joints(tp, rp, bp), Joints(tv, rv, bv)


def _hold(_t: float) -> tuple[Joints, Joints]:
    return Joints.ZERO, Joints.ZERO


STEP_PERIOD_S = 0.2
STEP_SIZE = Joints(0.01, 0.0, 0.1)  # small enough to pass the follower's implied-speed check


def _steps(t: float) -> tuple[Joints, Joints]:
    """Alternating small steps every STEP_PERIOD_S (for latency measurement)."""
    k = int(t // STEP_PERIOD_S)
    on = k % 2 == 1
    return (STEP_SIZE if on else Joints.ZERO), Joints.ZERO


INSERT_LENGTH_MM = 115.0  # the catheter's insertion length (paper)
INSERT_DURATION_S = 40.0


def _insert(t: float) -> tuple[Joints, Joints]:
    """Insert the full 115 mm in 15 s (peak 12 mm/s), dwell, retract in 15 s; rotate ±180°, bend ±30°."""
    if t < 20.0:
        tp, tv = _ramp(t, 1.0, 16.0, 0.0, INSERT_LENGTH_MM)
    else:
        tp, tv = _ramp(t, 20.0, 35.0, INSERT_LENGTH_MM, 0.0)
    rp, rv = _sine(t, 180.0, INSERT_DURATION_S)
    bp, bv = _sine(t, 30.0, 10.0)
    return Joints(tp, rp, bp), Joints(tv, rv, bv)


MOTIONS: dict[str, ScriptedMotion] = {
    m.name: m
    for m in (
        ScriptedMotion("sweep", "insert 40 mm and back every 8 s, rotate ±60°, bend ±25°", _sweep),
        ScriptedMotion("hold", "hold the handle still", _hold),
        ScriptedMotion("insert", f"insert {INSERT_LENGTH_MM:g} mm and back in {INSERT_DURATION_S:g} s, rotate ±180°, "
                                 "bend ±30° (the feeder re-grips hand over hand)", _insert, INSERT_DURATION_S),
        ScriptedMotion("steps", f"alternate small steps every {STEP_PERIOD_S * 1e3:g} ms", _steps),
    )
}


def motion_by_name(name: str, what: str = "--operator") -> ScriptedMotion:
    try:
        return MOTIONS[name]
    except KeyError:
        raise UserError(f"{what}: unknown operator script {name!r} (known: {', '.join(MOTIONS)})") from None


def scenario_motion(name_or_path: str, limits=None, repeat: int | None = None) -> ScriptedMotion:
    """A scenario (``sim/scenario.py``: built-in name or TOML file) as a scripted motion, timed
    against the follower's speed limits ``limits`` (default: ``JointLimits()``)."""
    scenario = load_scenario(name_or_path)
    if repeat is not None:
        scenario = scenario.with_repeat(repeat)
    motion = ScenarioMotion(scenario, limits or JointLimits())
    return ScriptedMotion(f"scenario:{scenario.name}", scenario.description, motion, motion.duration_s)
