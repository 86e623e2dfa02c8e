"""The simulated catheter inside the follower: measured joints -> tip pose, at its own rate.

The follower's loop calls :meth:`CatheterSim.maybe_step` every tick; every ``1/rate_hz``
(250 Hz by default, the paper's motion-capture rate) it advances the knob model's
hysteresis state with the *measured* knob angle and looks the tip up in a precomputed
:class:`~sim.catheter.runtime.TipMap` (rod statics with gravity sag; about 20 µs), so no
solver ever runs in the control loop. The map is the shipped one
(:mod:`sim.tip_map_data`, loaded in milliseconds) unless another file is given.

The knob model is rate-independent (dead zone + Prandtl-Ishlinskii play), so sampling it
at 250 Hz instead of every tick loses nothing while the knob moves less than the smallest
play threshold (1 deg) per sample: 250 deg/s, three times the follower's knob speed limit.

Before the map query the measured handler T and R pass through the shaft transmission
(:mod:`sim.catheter.transmission`: translational play in the grippers under the feeder
wiring's load, torsional wind-up of the shaft), also rate-independent; ``--shaft-play-t`` and
``--shaft-play-r`` set it (defaults 6 mm and 14 deg; 0 0 makes the shaft rigid).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from telecath.core.errors import UserError
from telecath.core.joints import Joints
from telecath.core.loop import Schedule
from telecath.core.messages import TipState
from telecath.core.units import parse_positive_float

DEFAULT_TIP_RATE_HZ = 250.0
# = sim.catheter.transmission.DEFAULT_*_PLAY (tested equal; not imported here to keep --help light)
DEFAULT_SHAFT_PLAY_T_MM = 6.0
DEFAULT_SHAFT_PLAY_R_DEG = 14.0


class CatheterSim:
    """Tip pose from measured joints through a :class:`TipMap`; the knob state lives here."""

    def __init__(self, tip_map, rate_hz: float = DEFAULT_TIP_RATE_HZ, map_info: dict | None = None,
                 transmission=None):
        if not rate_hz > 0:
            raise ValueError(f"tip rate must be > 0 Hz, got {rate_hz!r}")
        # start-up: the catheter model (scipy) loads with a CatheterSim, not for `telecath follower --help`
        from sim.catheter import transmission as tr
        from sim.catheter.knob import knob_step

        self._knob_step = knob_step
        self._tr = tr
        self.transmission = transmission if transmission is not None else tr.TransmissionParams.of(0.0, 0.0)
        self.transmission_state = None  # centred on the first measured pose
        self.shaft_T_mm = 0.0
        self.shaft_R_deg = 0.0
        self.tip_map = tip_map
        self.period_s = 1.0 / rate_hz
        self.rate_hz = rate_hz
        self.map_info = dict(map_info or {})
        self.knob_state = tip_map.kinematics.knob.initial_state()
        self._schedule = Schedule(self.period_s)
        self.position_cm = np.zeros(3)
        self.direction = np.array([1.0, 0.0, 0.0])
        self.tip_angle_deg = 0.0
        self.joints = Joints.ZERO
        self.steps = 0
        self.step_s_max = 0.0

    def step(self, measured: Joints) -> None:
        """Advance the transmission and knob states and look up the tip for ``measured`` joints."""
        start = time.perf_counter()
        if self.transmission_state is None:
            self.transmission_state = self._tr.initial_state(self.transmission, measured.T_mm, measured.R_deg)
        self.shaft_T_mm, self.shaft_R_deg, self.transmission_state = self._tr.transmission_step(
            self.transmission, self.transmission_state, measured.T_mm, measured.R_deg)
        tip_angle, self.knob_state = self._knob_step(self.tip_map.kinematics.knob, self.knob_state, measured.B_deg)
        self.position_cm, self.direction = self.tip_map.tip_at(self.shaft_T_mm, self.shaft_R_deg, tip_angle)
        self.tip_angle_deg = float(tip_angle)
        self.joints = measured
        self.steps += 1
        self.step_s_max = max(self.step_s_max, time.perf_counter() - start)

    def maybe_step(self, now: float, measured: Joints) -> bool:
        """Step if a sample is due at ``now`` (absolute schedule, no drift); True if it stepped."""
        if not self._schedule.due(now):
            return False
        self.step(measured)
        return True

    def message(self, session_id: str, seq: int, now: float, command_seq: int) -> TipState:
        p, d = self.position_cm, self.direction
        return TipState(session_id=session_id, seq=seq, t_send=now,
                        position_cm=(float(p[0]), float(p[1]), float(p[2])),
                        direction=(float(d[0]), float(d[1]), float(d[2])), tip_angle_deg=self.tip_angle_deg,
                        measured=self.joints, command_seq=command_seq)

    def status(self) -> dict:
        return {"position_cm": [round(float(v), 4) for v in self.position_cm],
                "tip_angle_deg": round(self.tip_angle_deg, 3), "rate_hz": self.rate_hz}

    def summary(self) -> dict:
        return {**self.status(), "map": self.map_info, "steps": self.steps,
                "transmission": {"translation_play_mm": self.transmission.translation.full_play,
                                 "rotation_play_deg": self.transmission.rotation.full_play,
                                 "shaft_T_mm": round(self.shaft_T_mm, 4), "shaft_R_deg": round(self.shaft_R_deg, 4)},
                "step_us_max": round(self.step_s_max * 1e6, 1)}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("simulated catheter (tip stream)")
    g.add_argument("--tip-rate", default=str(DEFAULT_TIP_RATE_HZ), metavar="HZ",
                   help="publish the simulated catheter tip on telecath/<s>/follower/tip at this rate "
                        "(default 250; 0: no catheter model)")
    g.add_argument("--tip-map", metavar="FILE.npz",
                   help="tip map to use (default: the shipped map, see `python -m sim.tip_map_data`)")
    g.add_argument("--marker-g", default="0", metavar="GRAMS",
                   help="a tracking marker of this mass on the tip (its weight bends the catheter; 2 g, the paper's "
                        "marker, has a shipped map; other masses take ~10 s to solve at start; default 0)")
    add_shaft_play_arguments(g)


def add_shaft_play_arguments(parser) -> None:
    """``--shaft-play-t/-r``: the shaft transmission's play (docs/catheter.md), for a follower or an experiment."""
    parser.add_argument("--shaft-play-t", metavar="MM",
                        help="translational play between the feeder's grippers and the tip (the shaft slips under "
                             f"the feeder wiring's load; backlash, full width; default {DEFAULT_SHAFT_PLAY_T_MM:g}; "
                             "0: rigid)")
    parser.add_argument("--shaft-play-r", metavar="DEG",
                        help="torsional play (wind-up) of the shaft between the rotator and the tip (backlash, full "
                             f"width; default {DEFAULT_SHAFT_PLAY_R_DEG:g}; 0: rigid)")


def shaft_play(args: argparse.Namespace) -> tuple[float, float]:
    """``--shaft-play-t/-r`` (mm, deg), their defaults where not given (``--wall vessel`` needs to know
    whether they were: follower_site.vessel_device.check_rigid_shaft)."""
    raw_t, raw_r = getattr(args, "shaft_play_t", None), getattr(args, "shaft_play_r", None)
    play_t = DEFAULT_SHAFT_PLAY_T_MM if raw_t is None else parse_positive_float(raw_t, "--shaft-play-t", strict=False)
    play_r = DEFAULT_SHAFT_PLAY_R_DEG if raw_r is None else parse_positive_float(raw_r, "--shaft-play-r", strict=False)
    if play_t > 50 or play_r > 90:
        raise UserError(f"--shaft-play-t/-r: at most 50 mm and 90 deg (a slack shaft, not a play), "
                        f"got {play_t:g} mm, {play_r:g} deg")
    return play_t, play_r


def from_args(args: argparse.Namespace) -> CatheterSim | None:
    rate = parse_positive_float(getattr(args, "tip_rate", DEFAULT_TIP_RATE_HZ), "--tip-rate", strict=False)
    if rate == 0:
        return None
    path = getattr(args, "tip_map", None)
    if path is not None:
        if not Path(path).is_file():
            raise UserError(f"--tip-map: file not found: {path}")
    marker_g = parse_positive_float(getattr(args, "marker_g", "0"), "--marker-g", strict=False)
    if marker_g > 50:
        raise UserError(f"--marker-g: {marker_g:g} g would fold the 0.4 g active section; at most 50 g")
    play_t, play_r = shaft_play(args)
    # start-up: the catheter model (scipy) loads only when the tip is simulated (not with --tip-rate 0)
    from sim.catheter.transmission import TransmissionParams
    from sim.tip_map_data import load_default_tip_map

    tip_map, info = load_default_tip_map(path=path, marker_g=marker_g)
    return CatheterSim(tip_map, rate_hz=rate, map_info=info, transmission=TransmissionParams.of(play_t, play_r))


class TipPublisher:
    """The follower's ``tip`` stream (QoS ``EVENTS`` in transport/link.py: reliable, never blocks the
    loop), an observer stream at 250 Hz that the experiments' motion capture samples."""

    def __init__(self, link):
        self._pub = link.publisher("tip")
        self.key = self._pub.key
        self.seq = 0

    def put(self, sim: CatheterSim, session_id: str, now: float, command_seq: int) -> None:
        self.seq += 1
        self._pub.put(sim.message(session_id, self.seq, now, command_seq))

    def close(self) -> None:
        """Nothing to do: the site link undeclares its publishers when it closes."""
