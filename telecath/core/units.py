"""Parsing of human quantities given on the command line or in profiles.

Durations: ``50ms``, ``0.2s``, ``250us``, ``2`` (bare number = seconds).
Fractions: ``2%``, ``0.02``.
"""

from __future__ import annotations

import math
import re

from telecath.core.errors import UserError

_DURATION = re.compile(r"^\s*([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)\s*(us|µs|ms|s|min)?\s*$")
_SCALE = {None: 1.0, "s": 1.0, "ms": 1e-3, "us": 1e-6, "µs": 1e-6, "min": 60.0}


def parse_duration(text: str | float | int, what: str) -> float:
    """Return seconds from ``50ms`` / ``0.2s`` / ``250us`` / a bare number of seconds.

    ``what`` names the flag or field for the error message.
    """
    if isinstance(text, (int, float)) and not isinstance(text, bool):
        value = float(text)
    else:
        match = _DURATION.match(str(text))
        if not match:
            raise UserError(f"{what}: expected a duration like 50ms, 0.2s or 250us, got {text!r}")
        value = float(match.group(1)) * _SCALE[match.group(2)]
    if not math.isfinite(value) or value < 0:
        raise UserError(f"{what}: duration must be finite and >= 0, got {text!r}")
    return value


def parse_fraction(text: str | float | int, what: str) -> float:
    """Return a probability in [0, 1] from ``2%`` or ``0.02``."""
    raw = str(text).strip()
    try:
        value = float(raw[:-1]) / 100.0 if raw.endswith("%") else float(raw)
    except ValueError:
        raise UserError(f"{what}: expected a percentage like 2% or a fraction like 0.02, got {text!r}") from None
    if not math.isfinite(value) or not 0.0 <= value <= 1.0:
        raise UserError(f"{what}: must be between 0% and 100%, got {text!r}")
    return value


def parse_positive_float(text: str | float, what: str, minimum: float = 0.0, strict: bool = True) -> float:
    try:
        value = float(text)
    except (TypeError, ValueError):
        raise UserError(f"{what}: expected a number, got {text!r}") from None
    ok = value > minimum if strict else value >= minimum
    if not math.isfinite(value) or not ok:
        rel = ">" if strict else ">="
        raise UserError(f"{what}: must be a finite number {rel} {minimum:g}, got {text!r}")
    return value


def parse_float(text: str | float, what: str, lo: float = -math.inf, hi: float = math.inf, unit: str = "") -> float:
    """A finite number within [lo, hi]; ``what`` names the flag or field, ``unit`` the unit in the message."""
    try:
        value = float(text)
    except (TypeError, ValueError):
        raise UserError(f"{what}: expected a number{' of ' + unit if unit else ''}, got {text!r}") from None
    if not math.isfinite(value):
        raise UserError(f"{what}: must be finite, got {text!r}")
    if not lo <= value <= hi:
        suffix = f" {unit}" if unit else ""
        raise UserError(f"{what}: must be within {lo:g} to {hi:g}{suffix}, got {value:g}")
    return value
