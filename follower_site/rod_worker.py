"""The live catheter model in the follower: the BDF-alpha rod stepped in real time against the vessel.

* :class:`RodStepper` - one rod (``sim.catheter.dynamics``, Euler in s by multiple shooting, 20 nodes,
  dt 5 ms: 200 Hz) with the vessel wall solved at its tip (:func:`sim.vessel.step_rod_in_vessel`); input
  the shaft's T, R (after the shaft transmission) and the tip angle (after the knob model),
  output a flat sample (:data:`SAMPLE_FIELDS` + the centerline nodes).
* :class:`RodWorkerProcess` - the stepper in a spawned process (numpy holds the GIL on these
  small arrays, so a thread would take time from the 1 kHz loop), paced to real time. Input and
  output live in shared memory behind a sequence counter: the loop writes the newest joints and
  reads the newest sample, never waiting (a torn read keeps the previous sample).
* :class:`InlineRod` - the same stepper on the caller's clock (lockstep: deterministic).
* :class:`LiveCatheter` - what the follower uses: the tip map (``CatheterSim``) for the knob and
  transmission states and as the **fallback**, the rod when its sample is fresh; the true loads
  on the catheter for the mechanism's sensors; the tip stream's message and the shape source.
  A stale sample (older than :data:`STALE_AFTER_S`) or a failed step hands the loads to the tip
  map, counted in ``status()["fallbacks"]``; the rod takes them back once its samples stay fresh
  (:class:`Handover`: hysteresis, and a cross-fade, so a hand-over never steps the sensed force).
  Between samples the rod's base load is extrapolated along the shaft's motion
  (:class:`RodLoadEstimate`). A step that does not converge (the tip snapping loose from the
  wall's friction within one step) is retried in substeps (:data:`SUBSTEPS`).
"""

from __future__ import annotations

import dataclasses
import math
import multiprocessing as mp
import time

import numpy as np

from follower_site.shape import SOURCE_ROD_MODEL, SOURCE_TIP_MAP, rod_nodes_to_world_cm
from telecath.core.joints import Forces, Joints
from telecath.core.loop import Schedule
from telecath.core.messages import TipState

ROD_DT_S = 0.005
ROD_NODES = 20
INPUT_FIELDS = ("seq", "t", "T_mm", "R_deg", "tip_angle_deg", "T_velocity_mm_s")
SUBSTEPS = (4, 16)  # a step that does not converge at dt is tried again as 4, then 16 shorter steps
SAMPLE_FIELDS = ("seq", "input_t", "sim_time_s", "realtime_factor", "iterations", "step_ms", "error",
                 "substeps", "failures", "tip_x_cm", "tip_y_cm", "tip_z_cm", "dir_x", "dir_y", "dir_z", "wall_fx_n", "wall_fy_n",
                 "wall_fz_n", "base_force_axial_n", "base_torque_axial_mnm", "tip_angle_deg", "T_mm", "R_deg")
_S = {name: i for i, name in enumerate(SAMPLE_FIELDS)}
_I = {name: i for i, name in enumerate(INPUT_FIELDS)}


class RodStepper:
    """The rod against the wall, one dt per :meth:`step`; pure but for its own state."""

    def __init__(self, wall, dt: float = ROD_DT_S, nodes: int = ROD_NODES, solver: str | None = None):
        # start-up: the rod model (scipy) loads only when a live rod is asked for
        from sim.catheter.dynamics import CatheterDynamics
        from sim.catheter.kinematics import CatheterKinematics

        self.kinematics = CatheterKinematics()
        self.wall = wall
        self.solver = solver  # None: the model's default (multiple shooting; sim.catheter.dynamics.SOLVERS)
        # the first try at dt is multiple shooting alone: single shooting seldom takes a step it cannot
        # (never in the benchmark's snap-through) and its passes cost ~30 ms; the substeps keep it
        self.model = CatheterDynamics(self.kinematics.params, dt=dt, nodes=nodes, solver=solver, fallback_iterations=0)
        self.nodes = nodes
        self._fine: dict[int, CatheterDynamics] = {}  # substep count -> the rod at dt / count (made when first needed)
        self._state = self.model.initial_state(self._loads(0.0, 0.0))
        self._previous_aux = self._state.aux  # at rest: x one step ago = x now
        self._wall_z_m: float | None = None
        self.rest_tip_z_m = float(self._state.tip_position[2])  # the tip touches the wall at T = wall position
        self.sample_size = len(SAMPLE_FIELDS) + 3 * nodes
        self.substeps = 0  # steps that needed the shorter dt
        self.failures = 0  # steps that did not converge even then (the state was kept)

    def _retry(self, before, loads, wall_z: float, wall_v: float):
        """The step from ``before`` in substeps; last, from the rod at rest in its present shape (drops
        the motion a snap left behind). Returns (state, wall force) or raises RuntimeError."""
        from sim.vessel import step_rod_in_vessel, substep_rod_in_vessel

        wall_from = wall_z if self._wall_z_m is None else self._wall_z_m
        resting = dataclasses.replace(before, history=-self.model.c0 * before.aux, previous_nodes=None, earlier_nodes=None)
        attempts = [(before, self._previous_aux, m) for m in SUBSTEPS] + [(resting, before.aux, 1),
                                                                          (resting, before.aux, SUBSTEPS[-1])]
        for start, previous_aux, m in attempts:
            try:
                if m == 1:
                    return step_rod_in_vessel(self.model, start, loads, self.wall, wall_z, wall_v)
                state, force, _ = substep_rod_in_vessel(self.model, self._fine_model(m), start, previous_aux, loads,
                                                        self.wall, wall_from, wall_z, wall_v)
                return state, force
            except RuntimeError:
                continue
        raise RuntimeError("no attempt converged")

    def _fine_model(self, substeps: int):
        if substeps not in self._fine:
            from sim.catheter.dynamics import CatheterDynamics

            self._fine[substeps] = CatheterDynamics(self.model.params, dt=self.model.dt / substeps, nodes=self.nodes,
                                                    solver=self.solver)
        return self._fine[substeps]

    def _loads(self, rotation_deg: float, tip_angle_deg: float):
        from sim.catheter.params import RodLoads

        params, frame = self.kinematics.params, self.kinematics.frame
        return RodLoads(tendon_tension_n=params.tension_for_tip_angle(math.radians(tip_angle_deg)),
                        gravity_m_s2=frame.gravity_in_rod_frame(rotation_deg))

    def step(self, out: np.ndarray, T_mm: float, R_deg: float, tip_angle_deg: float, T_velocity_mm_s: float) -> None:
        """Advance dt with the base at (T, R), write the sample into ``out`` (sample_size,) from
        "substeps" on (the caller fills seq, times, realtime factor, step time and the error flag).

        A step whose shooting does not converge at dt (the tip snapping loose from the wall's
        friction faster than one step) is taken again as :data:`SUBSTEPS` shorter steps; if that
        fails too the state is kept, ``failures`` counts it and RuntimeError says so."""
        from sim.catheter.kinematics import pose_from_rod
        from sim.vessel import step_rod_in_vessel

        wall_z = self.rest_tip_z_m + (self.wall.position_mm - T_mm) * 1e-3
        wall_v = -T_velocity_mm_s * 1e-3
        loads, before = self._loads(R_deg, tip_angle_deg), self._state
        try:
            self._state, f_rod = step_rod_in_vessel(self.model, before, loads, self.wall, wall_z, wall_v)
        except RuntimeError as exc:
            try:
                self._state, f_rod = self._retry(before, loads, wall_z, wall_v)
            except RuntimeError:
                self.failures += 1
                out[_S["failures"]] = self.failures
                raise RuntimeError(f"rod step at T {T_mm:.2f} mm: {exc} (also in {SUBSTEPS[-1]} substeps)") from exc
            self.substeps += 1
        self._previous_aux, self._wall_z_m = before.aux, wall_z
        s, frame = self._state, self.kinematics.frame
        out[_S["substeps"]], out[_S["failures"]] = self.substeps, self.failures
        pose = pose_from_rod(frame, T_mm, R_deg, s.tip_position, s.tip_rotation)
        out[_S["iterations"]] = s.iterations
        out[_S["sim_time_s"]] = s.time_s
        out[_S["tip_x_cm"]:_S["tip_z_cm"] + 1] = pose.position_cm
        out[_S["dir_x"]:_S["dir_z"] + 1] = pose.direction
        out[_S["wall_fx_n"]:_S["wall_fz_n"] + 1] = frame.base_rotation(R_deg) @ f_rod
        out[_S["base_force_axial_n"]] = s.nodes[0, 2, 4]
        out[_S["base_torque_axial_mnm"]] = 1e3 * s.nodes[0, 2, 5]
        out[_S["tip_angle_deg"]], out[_S["T_mm"]], out[_S["R_deg"]] = tip_angle_deg, T_mm, R_deg
        out[len(SAMPLE_FIELDS):] = s.positions.reshape(-1)


class _Sample:
    """A copy of one output sample with named access."""

    __slots__ = ("data", "nodes")

    def __init__(self, data: np.ndarray, nodes: int):
        self.data = data
        self.nodes = nodes

    def __getitem__(self, name: str) -> float:
        return float(self.data[_S[name]])

    def vector(self, first: str) -> np.ndarray:
        i = _S[first]
        return self.data[i:i + 3]

    def nodes_m(self) -> np.ndarray:
        return self.data[len(SAMPLE_FIELDS):].reshape(self.nodes, 3)


class InlineRod:
    """The stepper on the caller's clock: :meth:`advance` steps every dt of ``now`` (lockstep)."""

    def __init__(self, wall, dt: float = ROD_DT_S, nodes: int = ROD_NODES):
        self.stepper = RodStepper(wall, dt, nodes)
        self.dt = dt
        self.nodes = nodes
        self._input: tuple | None = None
        self._next: float | None = None
        self._out = np.zeros(self.stepper.sample_size)
        self._latest: _Sample | None = None
        self.error: str | None = None
        self.steps = 0

    def put(self, now: float, T_mm: float, R_deg: float, tip_angle_deg: float, T_velocity_mm_s: float) -> None:
        self._input = (now, T_mm, R_deg, tip_angle_deg, T_velocity_mm_s)
        self.advance(now)

    def advance(self, now: float) -> None:
        if self._input is None:
            return
        if self._next is None:
            self._next = now
        while self._next <= now:
            t, T, R, angle, v = self._input
            self._next += self.dt
            try:
                self.stepper.step(self._out, T, R, angle, v)
            except RuntimeError as exc:  # not even in substeps: the tip map stands in until a step converges
                self.error = str(exc)
                continue
            self.error = None
            self.steps += 1
            self._out[_S["seq"]] = self.steps
            self._out[_S["input_t"]] = t
            self._out[_S["realtime_factor"]] = math.nan  # simulated clock
            self._latest = _Sample(self._out.copy(), self.nodes)

    def latest(self) -> _Sample | None:
        return self._latest

    def close(self) -> None:
        pass


def _worker_main(wall, dt: float, nodes: int, inputs, outputs, stop, ready) -> None:
    """The worker process: step in real time on the newest input, publish each sample."""
    import os

    try:
        os.nice(5)  # the control loop keeps priority on a busy machine
    except OSError:
        pass
    stepper = RodStepper(wall, dt, nodes)
    out = np.zeros(stepper.sample_size)
    shared = np.frombuffer(outputs, dtype=np.float64)
    inp = np.frombuffer(inputs, dtype=np.float64)
    ready.set()
    start = None
    steps = 0
    while not stop.is_set():
        for _ in range(3):  # a consistent input snapshot (the loop may be writing)
            s1 = inp[0]
            snapshot = inp.copy()
            if s1 == inp[0] and int(s1) % 2 == 0:
                break
        if snapshot[0] == 0:  # no input yet
            stop.wait(dt)
            continue
        if start is None:
            start = time.perf_counter()
        t0 = time.perf_counter()
        try:
            stepper.step(out, snapshot[_I["T_mm"]], snapshot[_I["R_deg"]], snapshot[_I["tip_angle_deg"]],
                         snapshot[_I["T_velocity_mm_s"]])
            out[_S["error"]] = 0.0
        except RuntimeError:  # the state was kept; the next input may converge again
            out[_S["error"]] = 1.0
        steps += 1
        now = time.perf_counter()
        out[_S["input_t"]] = snapshot[_I["t"]]
        out[_S["step_ms"]] = (now - t0) * 1e3
        out[_S["realtime_factor"]] = steps * dt / max(now - start, 1e-9)
        seq = shared[0] + 1.0  # odd while writing
        shared[0] = seq
        shared[1:] = out[1:]
        shared[0] = seq + 1.0
        ahead = start + steps * dt - time.perf_counter()
        if ahead > 0:
            stop.wait(ahead)


class RodWorkerProcess:
    """The stepper in a spawned process; :meth:`put` and :meth:`latest` never wait for it."""

    def __init__(self, wall, dt: float = ROD_DT_S, nodes: int = ROD_NODES, start_timeout_s: float = 60.0):
        ctx = mp.get_context("spawn")  # fork after zenoh is loaded can hang (DESIGN.md)
        self.dt, self.nodes = dt, nodes
        self._inputs = ctx.RawArray("d", len(INPUT_FIELDS))
        self._outputs = ctx.RawArray("d", len(SAMPLE_FIELDS) + 3 * nodes)
        self._in = np.frombuffer(self._inputs, dtype=np.float64)
        self._out = np.frombuffer(self._outputs, dtype=np.float64)
        self._stop = ctx.Event()
        ready = ctx.Event()
        self._process = ctx.Process(target=_worker_main, name="telecath-rod-worker", daemon=True,
                                    args=(wall, dt, nodes, self._inputs, self._outputs, self._stop, ready))
        self._process.start()
        if not ready.wait(start_timeout_s):
            self.close()
            raise RuntimeError(f"rod worker did not start within {start_timeout_s:g} s")
        self._latest: _Sample | None = None
        self._seq = 0.0
        self.steps = 0

    @property
    def error(self) -> str | None:
        if self._latest is not None and self._latest["error"]:
            return "shooting did not converge"
        if not self._process.is_alive():
            return f"worker exited ({self._process.exitcode})"
        return None

    def put(self, now: float, T_mm: float, R_deg: float, tip_angle_deg: float, T_velocity_mm_s: float) -> None:
        self._seq += 2.0
        self._in[0] = self._seq - 1.0  # odd: writing
        self._in[1:] = (now, T_mm, R_deg, tip_angle_deg, T_velocity_mm_s)
        self._in[0] = self._seq

    def latest(self) -> _Sample | None:
        s1 = self._out[0]
        if s1 > 0 and int(s1) % 2 == 0 and (self._latest is None or s1 != self._latest.data[0]):
            copy = self._out.copy()
            if copy[0] == s1 == self._out[0]:
                self._latest = _Sample(copy, self.nodes)
                self.steps = int(s1) // 2
        return self._latest

    def close(self) -> None:
        self._stop.set()
        self._process.join(2.0)
        if self._process.is_alive():
            self._process.terminate()
            self._process.join(2.0)


STALE_AFTER_S = 8 * ROD_DT_S  # 40 ms: a rod sample this old (or a failed step) hands the loads to the tip map
FRESH_BELOW_S = 4 * ROD_DT_S  # 20 ms: ... and the rod takes them back once its samples stay this fresh
RETURN_AFTER_S = 0.1  # ... for this long (hysteresis: a busy host does not flip between the two)
# The loads cross-fade between rod and tip map over this time. In contact the two disagree (a bent rod
# against the rigid map: 0.2 N against 1 N at 1 mm), and a fast cross-fade moves the hold like a step:
# in lockstep with an 80 ms stall of the rod every second, 10 ms and 250 ms fades left the hold
# unstable (1.0 and 0.65 mm late oscillation), 1 s kept it stable (0.07 mm; 0.99 felt/sensed unstalled).
BLEND_S = 1.0


class Handover:
    """Which model the loads come from, rod or tip map: hysteretic on the age of the rod's newest
    sample, and cross-faded. Pure: call :meth:`update` once per tick with the loop's time."""

    def __init__(self, stale_after_s: float = STALE_AFTER_S, fresh_below_s: float = FRESH_BELOW_S,
                 return_after_s: float = RETURN_AFTER_S, blend_s: float = BLEND_S):
        if not 0 <= fresh_below_s <= stale_after_s:
            raise ValueError(f"handover: need 0 <= fresh_below_s <= stale_after_s, got {fresh_below_s}, {stale_after_s}")
        self.stale_after_s, self.fresh_below_s = stale_after_s, fresh_below_s
        self.return_after_s, self.blend_s = return_after_s, blend_s
        self.live = False  # the rod is the model in use (the weight heads to 1)
        self.weight = 0.0  # of the rod in the loads, in [0, 1]
        self.fallbacks = 0  # rod -> tip map
        self._fresh_since: float | None = None
        self._last: float | None = None

    def update(self, now: float, age_s: float | None) -> float:
        """``age_s``: the rod's newest sample's age (s), None without a usable one (none yet, or its
        step failed). Returns the rod's weight now."""
        if self.live and (age_s is None or age_s > self.stale_after_s):
            self.live, self._fresh_since = False, None
            self.fallbacks += 1
        elif not self.live:
            if age_s is None or age_s > self.fresh_below_s:
                self._fresh_since = None
            elif self._fresh_since is None:
                self._fresh_since = now
            if self._fresh_since is not None and now - self._fresh_since >= self.return_after_s:
                self.live = True
        elapsed = 0.0 if self._last is None else max(0.0, now - self._last)
        self._last = now
        target = 1.0 if self.live else 0.0
        step = 1.0 if self.blend_s <= 0 else elapsed / self.blend_s
        self.weight = min(target, self.weight + step) if target > self.weight else max(target, self.weight - step)
        return self.weight


class RodLoadEstimate:
    """The rod's base loads now from its samples: each sample extrapolated from the shaft's T it was
    computed at to the shaft's T now (along the contact's stiffness, estimated from the samples and
    bounded by the wall's), and the last two such estimates joined over one rod step after a new
    sample arrives: continuous, and about a sample's age behind the motion rather than a step more."""

    def __init__(self, max_stiffness_n_per_mm: float, period_s: float = ROD_DT_S):
        self.max_stiffness = max_stiffness_n_per_mm
        self.period_s = period_s
        self.slope = 0.0  # d(base axial force)/d(shaft T), N/mm, <= 0
        self._new: tuple | None = None  # (sample, arrived at, slope)
        self._old: tuple | None = None

    def add(self, sample: _Sample, now: float) -> None:
        if self._new is not None:
            prev = self._new[0]
            dT = sample["T_mm"] - prev["T_mm"]
            if abs(dT) > 1e-3:  # a held shaft says nothing about the stiffness: keep the estimate
                secant = (sample["base_force_axial_n"] - prev["base_force_axial_n"]) / dT
                self.slope += 0.5 * (min(0.0, max(-self.max_stiffness, secant)) - self.slope)
        self._old, self._new = self._new, (sample, now, self.slope)

    @staticmethod
    def _at(entry: tuple, shaft_T_mm: float) -> tuple[float, float]:
        sample, _arrived, slope = entry
        force = sample["base_force_axial_n"]
        # extrapolated, the wall may push less but never pull (a shaft drawn back leaves the wall)
        return min(force + slope * (shaft_T_mm - sample["T_mm"]), max(force, 0.0)), sample["base_torque_axial_mnm"]

    def loads(self, now: float, shaft_T_mm: float) -> tuple[float, float]:
        """(axial force N, axial torque mN·m) at the rod's base now; (0, 0) before any sample."""
        if self._new is None:
            return 0.0, 0.0
        new = self._at(self._new, shaft_T_mm)
        if self._old is None:
            return new
        w = min(1.0, max(0.0, (now - self._new[1]) / self.period_s))
        old = self._at(self._old, shaft_T_mm)
        return old[0] + w * (new[0] - old[0]), old[1] + w * (new[1] - old[1])


class LiveCatheter:
    """The follower's catheter: the tip map for knob and transmission (and as the fallback), the
    live rod when it keeps up, the loads on the catheter for the sensors, the tip stream and shape.

    ``rod``: an :class:`InlineRod` or :class:`RodWorkerProcess` (None: the tip map only);
    ``environment``: :class:`sim.vessel.VesselEnvironment`; ``tip_map_sim``: a
    ``follower_site.catheter_sim.CatheterSim``; ``handover``: when the rod or the map is used
    (:class:`Handover`; its defaults tolerate a busy host)."""

    def __init__(self, tip_map_sim, environment, rod=None, handover: Handover | None = None):
        self.map = tip_map_sim
        self.environment = environment
        self.rod = rod
        self.handover = handover or Handover()
        self.rate_hz = tip_map_sim.rate_hz
        self.period_s = tip_map_sim.period_s
        kin = tip_map_sim.tip_map.kinematics
        self._frame = kin.frame
        self._axis = np.asarray(kin.frame.insertion_axis, dtype=float)
        self._axis /= np.linalg.norm(self._axis)
        self._rest_axial_cm: float | None = None
        self._tip_schedule = Schedule(self.period_s)  # tip samples for the site
        self._sample: _Sample | None = None  # the newest usable rod sample
        self._estimate = RodLoadEstimate(environment.wall.stiffness_n_per_m * 1e-3)
        self._map_schedule = Schedule(self.period_s)  # the knob, transmission and tip map
        self._shaft_offset_mm = 0.0
        self._shaft = Forces.ZERO  # lumen + knob at the tip rate, plus the introducer (below)
        self._shaft_introducer = (0.0, 0.0)
        self.fallback_ticks = 0
        self.rod_ticks = 0
        self.true_force = Forces.ZERO
        self.tip_force_n = (0.0, 0.0, 0.0)
        self.tip_force_peak_n = 0.0  # the largest |wall force on the tip| so far (N)
        self.joints = Joints.ZERO
        self.steps = 0
        self.node_count = rod.nodes if rod is not None else 0

    @property
    def source(self) -> str:
        return SOURCE_ROD_MODEL if self.handover.live else SOURCE_TIP_MAP

    @property
    def fallbacks(self) -> int:
        """rod -> tip map switches"""
        return self.handover.fallbacks

    # ---------------------------------------------------------------- the loop's side (every tick)
    def loads(self, now: float, q: Joints, qd: Joints) -> Forces:
        """Feed the rod the shaft's joints, return the true loads on the catheter now.

        The knob and transmission states (and the tip map) advance at the tip rate, as in
        ``CatheterSim``; between their steps the shaft follows the handler's T rigidly. The tip's
        load is the rod's (:class:`RodLoadEstimate`) and the rigid tip map's, weighted by the
        :class:`Handover`, so a hand-over ramps the sensed force instead of stepping it."""
        sim = self.map
        if self._map_schedule.due(now):
            sim.step(q)
            self._shaft_offset_mm = sim.shaft_T_mm - q.T_mm
            self._shaft = self.environment.shaft_forces(q, qd)
            self._shaft_introducer = self.environment.introducer.forces(qd)
        shaft_T = q.T_mm + self._shaft_offset_mm
        if self._rest_axial_cm is None:
            self._rest_axial_cm = float((sim.position_cm - self._frame.base_origin_cm(sim.shaft_T_mm)) @ self._axis)
        self.joints = q
        weight = self.handover.update(now, self._rod_sample_age(now, shaft_T, sim, qd))
        t_int, r_int = self.environment.introducer.forces(qd)  # velocity-dependent: every tick
        shaft = Forces(self._shaft.T_n - self._shaft_introducer[0] + t_int,
                       self._shaft.R_mnm - self._shaft_introducer[1] + r_int, self._shaft.B_mnm)
        if self.handover.live:
            self.rod_ticks += 1
        else:
            self.fallback_ticks += 1
        tip_axial_mm = shaft_T + 10.0 * (float((sim.position_cm - self._frame.base_origin_cm(
            sim.shaft_T_mm)) @ self._axis) - self._rest_axial_cm)
        map_t = self.environment.quasi_static_tip_force_n(tip_axial_mm, qd.T_mm)
        tip_t, tip_r, tip_vector = map_t, 0.0, map_t * self._axis
        if weight > 0.0 and self._sample is not None:
            rod_t, rod_r = self._estimate.loads(now, shaft_T)
            tip_t, tip_r = weight * rod_t + (1.0 - weight) * map_t, weight * rod_r
            tip_vector = weight * self._sample.vector("wall_fx_n") + (1.0 - weight) * tip_vector
        self.tip_force_n = tuple(float(v) for v in tip_vector)
        self.true_force = Forces(shaft.T_n + tip_t, shaft.R_mnm + tip_r, shaft.B_mnm)
        self.tip_force_peak_n = max(self.tip_force_peak_n, math.sqrt(sum(v * v for v in self.tip_force_n)))
        return self.true_force

    def _rod_sample_age(self, now: float, shaft_T: float, sim, qd: Joints) -> float | None:
        """Hand the rod this tick's shaft joints, take its newest sample; its age (s), None when the
        rod has no usable sample (none yet, a failed step, a dead worker)."""
        if self.rod is None:
            return None
        self.rod.put(now, shaft_T, sim.shaft_R_deg, sim.tip_angle_deg, qd.T_mm)
        sample = self.rod.latest()
        if sample is None or sample["error"] or self.rod.error is not None:
            return None
        if self._sample is None or sample.data[0] != self._sample.data[0]:
            self._sample = sample
            self._estimate.add(sample, now)
        return now - sample["input_t"]

    def friction_jump(self) -> tuple[float, float, float]:
        """Force steps a velocity reversal makes (port units: N, N·m): twice the introducer's and the
        lumen's Coulomb friction (its full inserted length), and the wall's friction at a 2 N push."""
        env = self.environment
        t = 2.0 * (env.introducer.coulomb_n + env.lumen.coulomb_n_per_m * 0.2)
        r = 2.0 * (env.introducer.rotation_coulomb_mnm + env.lumen.rotation_coulomb_mnm_per_m * 0.2) * 1e-3
        return t + 2.0 * env.wall.friction_coefficient * 2.0, r, 0.0

    # ---------------------------------------------------------------- the site's side (tip stream, status)
    def maybe_step(self, now: float, measured: Joints) -> bool:
        """True when a tip sample is due (the state was advanced by :meth:`loads` this tick)."""
        if not self._tip_schedule.due(now):
            return False
        self.steps += 1
        return True

    def tip(self) -> tuple[np.ndarray, np.ndarray, float]:
        if self.source == SOURCE_ROD_MODEL and self._sample is not None:
            s = self._sample
            return s.vector("tip_x_cm"), s.vector("dir_x"), s["tip_angle_deg"]
        return self.map.position_cm, self.map.direction, self.map.tip_angle_deg

    def message(self, session_id: str, seq: int, now: float, command_seq: int) -> TipState:
        p, d, angle = self.tip()
        return TipState(session_id=session_id, seq=seq, t_send=now, position_cm=tuple(float(v) for v in p),
                        direction=tuple(float(v) for v in d), tip_angle_deg=float(angle), measured=self.joints,
                        command_seq=command_seq, contact_force_n=self.tip_force_n, source=self.source)

    def centerline_cm(self) -> np.ndarray | None:
        """The rod's solved nodes in the world frame (cm), None while the tip map stands in."""
        if self.source != SOURCE_ROD_MODEL or self._sample is None:
            return None
        s = self._sample
        return rod_nodes_to_world_cm(self._frame, s["T_mm"], s["R_deg"], s.nodes_m())

    def status(self) -> dict:
        p, _d, angle = self.tip()
        s = self._sample
        return {"position_cm": [round(float(v), 4) for v in p], "tip_angle_deg": round(float(angle), 3),
                "rate_hz": self.rate_hz, "source": self.source, "fallbacks": self.fallbacks,
                "fallback_ticks": self.fallback_ticks, "rod_ticks": self.rod_ticks,
                "contact_force_n": [round(v, 4) for v in self.tip_force_n],
                "rod_realtime_factor": None if s is None or not math.isfinite(s["realtime_factor"])
                else round(s["realtime_factor"], 3),
                "rod_error": None if self.rod is None else self.rod.error,
                "rod_weight": round(self.handover.weight, 3),
                "rod_substeps": 0 if s is None else int(s["substeps"]),
                "rod_failures": 0 if s is None else int(s["failures"])}

    def summary(self) -> dict:
        return {**self.map.summary(), **self.status(), "rod_steps": 0 if self.rod is None else self.rod.steps,
                "contact_force_peak_n": round(self.tip_force_peak_n, 4)}

    def close(self) -> None:
        if self.rod is not None:
            self.rod.close()


class RodShape:
    """Shape source: the rod's nodes while it is live, else the tip map's curve (follower_site.shape)."""

    def __init__(self, catheter: LiveCatheter, fallback):
        self.catheter = catheter
        self.fallback = fallback
        self.node_count = catheter.node_count or fallback.node_count

    @property
    def source(self) -> str:
        return self.catheter.source

    def centerline_cm(self) -> np.ndarray | None:
        points = self.catheter.centerline_cm()
        return points if points is not None else self.fallback.centerline_cm()
