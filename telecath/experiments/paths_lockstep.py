"""``telecath experiment paths --lockstep``: a scenario played by the shipped cores on one simulated clock.

One run is what :func:`telecath.experiments.paths.run_scenario` does with two site processes over
Zenoh, here in one process through :class:`telecath.experiments.lockstep.LockstepSites`: a
:class:`master_site.core.MasterCore` with the scripted master device playing the scenario, a
:class:`follower_site.core.FollowerCore` with the follower device ``telecath follower`` builds by
default (the homed mechanism, or the lag follower), the simulated catheter stepped after every
follower tick as the follower site steps it, and the motion capture sampling its tip. Commands and
feedback cross :class:`~telecath.experiments.lockstep.Channel` s with the impairment of the
``command`` and ``feedback`` streams (the sites' seeds per stream). The result is the
:class:`~telecath.experiments.paths.RunData` that :func:`~telecath.experiments.paths.analyze_run`
consumes, so metrics, reports and figures are the real-time mode's code. No MCAP is written.

Deterministic: the same job gives the same data. :func:`run_jobs` spreads jobs over worker
processes (``spawn``; the workers never import Zenoh) and reports their simulated progress.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import multiprocessing
import queue
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from follower_site import catheter_sim, mechanism_device
from follower_site.core import FollowerCore, FollowerCoreConfig
from follower_site.device import MechanismReporting
from follower_site.sim_device import LagFollowerDevice
from master_site.core import MasterCore, MasterCoreConfig
from master_site.sim_device import ScriptedMasterDevice
from sim.mocap import MocapConfig, MotionCapture
from sim.tracker import SimulatedTracker
from sim.scenario import Scenario, ScenarioMotion
from sim.scripted import ScriptedMotion
from telecath.core.errors import UserError
from telecath.core.joints import JointLimits
from follower_site.report import follower_status, follower_summary
from telecath.core.status import FollowerSummary
from telecath.experiments.closed_loop import ClosedLoopSettings, feeder_reach_mm, tip_controller, tip_space
from telecath.experiments.lockstep import LOCKSTEP_SESSION_ID, Channel, LockstepSites, gate_config, nominal_rtt
from telecath.experiments.paths import RunData, analyze_run, check_start
from transport.impairment import ImpairmentProfile

M2F, F2M = "master_to_follower", "follower_to_master"
MASTER_TAIL_S = 0.5  # the master runs this long past the script's end, as in the real-time mode
POLL_S = 0.25  # how often the parent collects the workers' progress


@dataclass(frozen=True)
class LockstepJob:
    """One lockstep run: a scenario (repeat applied) under one impairment profile. Picklable.

    ``limits``: the follower's joint limits (speed limits time the scenario); ``seed``: the motion
    capture's (as ``--seed``); ``rate_hz``: both loops; ``watchdog_s``: the follower's watchdog;
    shaft play in mm and deg (docs/catheter.md)."""

    scenario: Scenario
    limits: JointLimits
    profile: ImpairmentProfile
    seed: int
    rate_hz: float
    watchdog_s: float
    follower_device: str = "mechanism"
    shaft_play_t_mm: float = catheter_sim.DEFAULT_SHAFT_PLAY_T_MM
    shaft_play_r_deg: float = catheter_sim.DEFAULT_SHAFT_PLAY_R_DEG
    control: str = "open"  # open | closed (docs/closed_loop.md)
    closed_loop: ClosedLoopSettings = ClosedLoopSettings()  # the tracker and controller model (control closed)

    @property
    def duration_s(self) -> float:
        """Simulated seconds the run takes: the script and the master's tail."""
        return ScenarioMotion(self.scenario, self.limits).duration_s + MASTER_TAIL_S


def _mocap_config(job: LockstepJob) -> MocapConfig:
    try:
        return MocapConfig.from_dict({"seed": int(job.seed), **job.scenario.mocap})
    except (ValueError, TypeError) as exc:
        raise UserError(f"{job.scenario.source}: {exc}") from None


def _follower_args(job: LockstepJob, marker_g: float) -> argparse.Namespace:
    """The flags ``telecath follower`` gets from the real-time experiment (defaults otherwise)."""
    return argparse.Namespace(follower_device=job.follower_device, stroke_mm=None, cart_mm_per_rev=None,
                              tip_rate=str(catheter_sim.DEFAULT_TIP_RATE_HZ), tip_map=None, marker_g=f"{marker_g:g}",
                              shaft_play_t=str(job.shaft_play_t_mm), shaft_play_r=str(job.shaft_play_r_deg))


def build_sites(job: LockstepJob, motion: ScenarioMotion, flags: argparse.Namespace) -> LockstepSites:
    """Both cores and devices as ``telecath master --scenario`` and ``telecath follower`` build them."""
    master_device = ScriptedMasterDevice(ScriptedMotion(f"scenario:{job.scenario.name}", job.scenario.description,
                                                        motion, motion.duration_s))
    follower_device = mechanism_device.device_from_args(flags, job.limits, LagFollowerDevice(limits=job.limits))
    m2f, f2m = job.profile.spec_for(M2F, "command"), job.profile.spec_for(F2M, "feedback")
    closed = job.control == "closed"
    mechanism = isinstance(follower_device, MechanismReporting)
    controller = tip_controller(job.closed_loop, job.limits, job.shaft_play_t_mm, job.shaft_play_r_deg,
                                float(flags.marker_g), feeder_reach_mm=feeder_reach_mm(follower_device)) if closed else None
    follower = FollowerCore(FollowerCoreConfig(safety=gate_config(m2f, job.watchdog_s, limits=job.limits)),
                            mechanism=mechanism, tip_control=controller)
    master = MasterCore(LOCKSTEP_SESSION_ID, MasterCoreConfig(rate_hz=job.rate_hz, control=job.control,
                                                              tip_space=tip_space() if closed else None))
    return LockstepSites(master, master_device, follower, follower_device,
                         Channel(m2f, job.profile.seed_for(M2F, "command")),
                         Channel(f2m, job.profile.seed_for(F2M, "feedback")), nominal_rtt(m2f, f2m, job.rate_hz))


class _Observer:
    """What the real-time experiment observes: the engaged commands sent and the capture of the tip."""

    def __init__(self, sites: LockstepSites, catheter, mocap: MotionCapture, tracker: SimulatedTracker | None = None):
        self.sites, self.catheter, self.mocap, self.tracker = sites, catheter, mocap, tracker
        self.commands: list[tuple[int, float, float, float, float]] = []
        self.first_measured: tuple[float, float, float] | None = None

    def after_master(self, now: float) -> None:
        master = self.sites.master
        if master.sending:
            sp = master.setpoint
            self.commands.append((master.seq, now, sp.T_mm, sp.R_deg, sp.B_deg))

    def after_follower(self, now: float) -> None:
        measured = self.sites.follower_device.measured_js()
        if self.catheter.maybe_step(now, measured):
            if self.first_measured is None:
                self.first_measured = measured.as_tuple()
            self.mocap.on_tip(now, self.catheter.position_cm, self.sites.follower.applied_seq)
            if self.tracker is not None:
                self.tracker.observe(now, self.catheter.position_cm)


def run_lockstep(job: LockstepJob, on_progress: Callable[[float], None] | None = None) -> RunData:
    """Play ``job``'s scenario on both cores; ``on_progress(t)`` once per simulated second."""
    wall_start = time.perf_counter()
    scenario = job.scenario
    motion = ScenarioMotion(scenario, job.limits)
    mocap_config = _mocap_config(job)
    flags = _follower_args(job, mocap_config.marker_g)
    sites = build_sites(job, motion, flags)
    tracker = SimulatedTracker(job.closed_loop.tracker, LOCKSTEP_SESSION_ID) if job.control == "closed" else None
    observer = _Observer(sites, catheter_sim.from_args(flags), MotionCapture(mocap_config), tracker)
    sites.after_master, sites.after_follower = observer.after_master, observer.after_follower
    if tracker is not None:
        sites.tracker = tracker.poll
    sites.run(motion.duration_s + MASTER_TAIL_S, job.rate_hz, on_progress=on_progress)
    if observer.first_measured is None or not observer.commands:
        raise UserError(f"{scenario.name}: the master never engaged in the lockstep run")
    check_start(scenario, observer.first_measured)
    return RunData(scenario=scenario, motion=motion, frames=observer.mocap.frames(), t0=0.0,
                   commands=np.asarray(observer.commands, dtype=float), start_joints=observer.first_measured,
                   follower=_follower_summary(sites, observer.catheter, motion.duration_s + MASTER_TAIL_S),
                   wall_s=time.perf_counter() - wall_start)


def _follower_summary(sites: LockstepSites, catheter, now: float) -> FollowerSummary:
    """The follower's summary as the site writes it, without what a simulated clock has not got: link
    and loop figures, and the catheter model's wall-clock step times (deterministic per seed)."""
    core, device = sites.follower, sites.follower_device
    return follower_summary(follower_status(LOCKSTEP_SESSION_ID, now, core, device, catheter), core, device)


# ----------------------------------------------------------------------------- worker processes
_progress: multiprocessing.Queue | None = None


def _init_worker(progress: multiprocessing.Queue) -> None:
    global _progress
    _progress = progress


def _run_job(index: int, job: LockstepJob) -> dict:
    """A worker's job: run and analyse; progress goes to the parent as (index, simulated s)."""
    report = None if _progress is None else (lambda t: _progress.put((index, t)))
    return analyze_run(run_lockstep(job, on_progress=report))


def run_jobs(jobs: Sequence[LockstepJob], workers: int, on_progress: Callable[[int, float], None]) -> list[dict]:
    """``analyze_run`` of every job, in order; ``on_progress(index, simulated s)`` as they advance.

    One worker runs the jobs here; more spread them over that many ``spawn`` processes, the longest
    jobs first (so a long one does not start last)."""
    workers = min(workers, len(jobs))
    if workers <= 1:
        return [analyze_run(run_lockstep(job, on_progress=lambda t, i=i: on_progress(i, t)))
                for i, job in enumerate(jobs)]
    ctx = multiprocessing.get_context("spawn")
    progress = ctx.Queue()
    with concurrent.futures.ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_worker,
                                                initargs=(progress,)) as pool:
        longest_first = sorted(range(len(jobs)), key=lambda i: -jobs[i].duration_s)
        submitted = {i: pool.submit(_run_job, i, jobs[i]) for i in longest_first}
        futures = [submitted[i] for i in range(len(jobs))]
        pending = set(futures)
        while pending:
            done, pending = concurrent.futures.wait(pending, timeout=POLL_S,
                                                    return_when=concurrent.futures.FIRST_EXCEPTION)
            _drain(progress, on_progress)
            for failed in (f for f in done if f.exception() is not None):
                for f in pending:
                    f.cancel()
                failed.result()
        return [f.result() for f in futures]


def _drain(progress: multiprocessing.Queue, on_progress: Callable[[int, float], None]) -> None:
    while True:
        try:
            index, t = progress.get_nowait()
        except queue.Empty:
            return
        on_progress(index, t)


__all__ = ["LockstepJob", "run_lockstep", "run_jobs", "build_sites"]
