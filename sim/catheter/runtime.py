"""Catheter model at the follower's pace: a precomputed tip map and a background worker.

The follower's 1 kHz loop must never wait for the rod model. Two ways to use it:

* :class:`TipMap` - generated once from the rod statics (with gravity sag) on a grid
  of tip bending angle x roll; a query is a knob-model step plus a bilinear
  interpolation (tens of microseconds, no solver in the loop).
* :class:`CatheterWorker` - a thread that steps the BDF-alpha dynamics at its own
  rate; ``set_actuation`` only stores the latest command, ``latest_tip`` returns the
  last computed pose. Both are lock-protected and never block on the solver.

This is the only module of ``sim.catheter`` that uses clocks and threads.
"""

from __future__ import annotations

import math
import threading
import time
import tomllib
from dataclasses import dataclass
from importlib import resources

import numpy as np

from sim.catheter.dynamics import CatheterDynamics
from sim.catheter.kinematics import CatheterKinematics, TipPose, pose_from_rod, rod_solution
from sim.catheter.knob import KnobParams, knob_params_from_mapping, knob_step
from sim.catheter.params import CatheterParameterError, RodLoads

DEFAULT_MAP_MAX_TIP_DEG = 180.0
DEFAULT_MAP_TIP_STEP_DEG = 2.5
DEFAULT_MAP_ROLL_STEP_DEG = 10.0


@dataclass(frozen=True)
class TipMap:
    """Tip offset and direction on a regular (tip angle, roll) grid, world frame.

    tip_angles_deg (a,) increasing; rolls_deg (r,) covering [0, 360] inclusive;
    offset_cm (a, r, 3): tip position minus the base origin at T = 0 (cm);
    direction (a, r, 3): unit tip tangent. Translation is added at query time
    (the base moves rigidly with T).
    """

    kinematics: CatheterKinematics
    tip_angles_deg: np.ndarray
    rolls_deg: np.ndarray
    table: np.ndarray  # (a, r, 6): offset_cm, direction

    @classmethod
    def generate(
        cls,
        kinematics: CatheterKinematics | None = None,
        max_tip_deg: float = DEFAULT_MAP_MAX_TIP_DEG,
        tip_step_deg: float = DEFAULT_MAP_TIP_STEP_DEG,
        roll_step_deg: float = DEFAULT_MAP_ROLL_STEP_DEG,
        gravity: bool = True,
        tip_force_world_n=(0.0, 0.0, 0.0),
    ) -> TipMap:
        """Solve the rod statics on the grid (warm-started along each roll column).

        ``tip_force_world_n`` (3,): a constant world-frame tip load, e.g. a tracking marker's weight.
        """
        kin = kinematics or CatheterKinematics()
        if not (tip_step_deg > 0 and roll_step_deg > 0 and max_tip_deg > 0):
            raise CatheterParameterError("tip map: steps and range must be > 0")
        n_angles = int(math.ceil(max_tip_deg / tip_step_deg))
        angles = np.linspace(-n_angles * tip_step_deg, n_angles * tip_step_deg, 2 * n_angles + 1)
        n_rolls = int(math.ceil(360.0 / roll_step_deg))
        rolls = np.linspace(0.0, 360.0, n_rolls + 1)
        table = np.empty((angles.size, rolls.size, 6))
        origin = kin.frame.base_origin_cm(0.0)
        center = n_angles
        for j, roll in enumerate(rolls[:-1]):
            for order in (range(center, angles.size), range(center, -1, -1)):
                guess = None
                for i in order:
                    sol = rod_solution(kin.params, kin.frame, float(roll), float(angles[i]), gravity,
                                       tip_force_world_n=tip_force_world_n, guess=guess)
                    guess = sol.base_wrench
                    pose = pose_from_rod(kin.frame, 0.0, float(roll), sol.tip_position, sol.tip_rotation)
                    table[i, j, 0:3] = pose.position_cm - origin
                    table[i, j, 3:6] = pose.direction
        table[:, -1] = table[:, 0]
        return cls(kinematics=kin, tip_angles_deg=angles, rolls_deg=rolls, table=table)

    def tip_at(self, translation_mm: float, rotation_deg: float, tip_angle_deg: float) -> tuple[np.ndarray, np.ndarray]:
        """(position cm (3,), unit direction (3,)) for a tip bending angle and roll, by bilinear interpolation."""
        angles, rolls = self.tip_angles_deg, self.rolls_deg
        a = min(max(tip_angle_deg, angles[0]), angles[-1])
        step_a = angles[1] - angles[0]
        ia = min(int((a - angles[0]) / step_a), angles.size - 2)
        fa = (a - angles[ia]) / step_a
        roll = rotation_deg % 360.0
        step_r = rolls[1] - rolls[0]
        ir = min(int(roll / step_r), rolls.size - 2)
        fr = (roll - rolls[ir]) / step_r
        t = self.table
        value = (1 - fa) * ((1 - fr) * t[ia, ir] + fr * t[ia, ir + 1]) + fa * (
            (1 - fr) * t[ia + 1, ir] + fr * t[ia + 1, ir + 1]
        )
        position = value[0:3] + self.kinematics.frame.base_origin_cm(translation_mm)
        direction = value[3:6]
        return position, direction / np.linalg.norm(direction)

    def query(
        self, translation_mm: float, rotation_deg: float, knob_deg: float, knob_state: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Actuation -> (tip position cm (3,), direction (3,), new knob state) through the knob model."""
        tip_angle, state = knob_step(self.kinematics.knob, knob_state, knob_deg)
        position, direction = self.tip_at(translation_mm, rotation_deg, tip_angle)
        return position, direction, state

    def save(self, path) -> None:
        """Store the grid as ``.npz`` (the kinematics parameters are not stored)."""
        np.savez(path, tip_angles_deg=self.tip_angles_deg, rolls_deg=self.rolls_deg, table=self.table)

    @classmethod
    def load(cls, path, kinematics: CatheterKinematics | None = None) -> TipMap:
        with np.load(path) as data:
            return cls(
                kinematics=kinematics or CatheterKinematics(),
                tip_angles_deg=data["tip_angles_deg"],
                rolls_deg=data["rolls_deg"],
                table=data["table"],
            )


@dataclass(frozen=True)
class WorkerSample:
    """What the worker last computed: the pose, the simulated time (s) and the real-time factor."""

    pose: TipPose
    sim_time_s: float
    realtime_factor: float
    tip_angle_deg: float


class CatheterWorker:
    """Steps the rod dynamics on its own thread; the control loop only sets and reads.

    ``set_actuation(T_mm, R_deg, B_deg)`` stores the command and ``set_tip_force(F_world_n)``
    an external tip force (both non-blocking);
    ``latest_tip()`` returns the last :class:`WorkerSample` (or None before the first step).
    The worker paces itself to real time (dt per step) and runs slower than real time,
    never blocking the caller, when a step takes longer than dt.
    """

    def __init__(self, kinematics: CatheterKinematics | None = None, dt: float = 0.005, nodes: int = 40):
        self.kinematics = kinematics or CatheterKinematics()
        self.model = CatheterDynamics(self.kinematics.params, dt=dt, nodes=nodes)
        self._lock = threading.Lock()
        self._command = (0.0, 0.0, 0.0)
        self._tip_force_world_n = np.zeros(3)
        self._latest: WorkerSample | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None

    def set_actuation(self, translation_mm: float, rotation_deg: float, knob_deg: float) -> None:
        for name, value in (("T_mm", translation_mm), ("R_deg", rotation_deg), ("B_deg", knob_deg)):
            if not math.isfinite(value):
                raise CatheterParameterError(f"{name}: must be finite, got {value!r}")
        with self._lock:
            self._command = (float(translation_mm), float(rotation_deg), float(knob_deg))

    def set_tip_force(self, force_world_n) -> None:
        """Set the external tip force (3,) N in the world frame, e.g. from a contact model (non-blocking)."""
        force = np.asarray(force_world_n, dtype=float).reshape(-1)
        if force.shape != (3,) or not np.all(np.isfinite(force)):
            raise CatheterParameterError(f"force_world_n: expected 3 finite numbers, got {force_world_n!r}")
        with self._lock:
            self._tip_force_world_n = force

    def latest_tip(self) -> WorkerSample | None:
        with self._lock:
            return self._latest

    @property
    def error(self) -> BaseException | None:
        """The exception that stopped the worker thread, if any."""
        return self._error

    def start(self) -> CatheterWorker:
        if self._thread is not None:
            raise RuntimeError("CatheterWorker already started")
        self._thread = threading.Thread(target=self._run, name="catheter-worker", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 2.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)

    def __enter__(self) -> CatheterWorker:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def _loads(self, rotation_deg: float, tip_angle_deg: float, tip_force_world_n=(0.0, 0.0, 0.0)) -> RodLoads:
        params, frame = self.kinematics.params, self.kinematics.frame
        return RodLoads(
            tendon_tension_n=params.tension_for_tip_angle(math.radians(tip_angle_deg)),
            tip_force_n=frame.base_rotation(rotation_deg).T @ tip_force_world_n,
            gravity_m_s2=frame.gravity_in_rod_frame(rotation_deg),
        )

    def _run(self) -> None:
        try:
            knob_state = self.kinematics.knob.initial_state()
            with self._lock:
                translation, rotation, knob = self._command
            tip_angle, knob_state = knob_step(self.kinematics.knob, knob_state, knob)
            state = self.model.initial_state(self._loads(rotation, tip_angle))
            start = time.perf_counter()
            while not self._stop.is_set():
                with self._lock:
                    translation, rotation, knob = self._command
                    tip_force = self._tip_force_world_n
                tip_angle, knob_state = knob_step(self.kinematics.knob, knob_state, knob)
                state = self.model.step(state, self._loads(rotation, tip_angle, tip_force))
                pose = pose_from_rod(self.kinematics.frame, translation, rotation, state.tip_position, state.tip_rotation)
                elapsed = time.perf_counter() - start
                sample = WorkerSample(
                    pose=pose,
                    sim_time_s=state.time_s,
                    realtime_factor=state.time_s / elapsed if elapsed > 0 else math.inf,
                    tip_angle_deg=tip_angle,
                )
                with self._lock:
                    self._latest = sample
                ahead = state.time_s - (time.perf_counter() - start)
                if ahead > 0:
                    self._stop.wait(ahead)
        except BaseException as exc:  # surfaced through .error; the control loop keeps running
            self._error = exc


KNOB_PARAMS_FILE = "knob_params.toml"


def load_knob_params(path=None) -> KnobParams:
    """Knob parameters from a TOML file's ``[knob]`` table (default: the shipped ``sim/data/knob_params.toml``)."""
    if path is None:
        text = resources.files("sim").joinpath("data", KNOB_PARAMS_FILE).read_text(encoding="utf-8")
    else:
        with open(path, encoding="utf-8") as handle:
            text = handle.read()
    try:
        document = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise CatheterParameterError(f"{path or KNOB_PARAMS_FILE}: invalid TOML ({exc})") from None
    if "knob" not in document:
        raise CatheterParameterError(f"{path or KNOB_PARAMS_FILE}: missing [knob] table")
    return knob_params_from_mapping(document["knob"])
