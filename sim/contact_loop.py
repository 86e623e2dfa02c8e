"""The contact experiment in one process, in lockstep: no Zenoh, no clocks, deterministic.

Both sites' haptic parts run tick by tick on one simulated clock: the simulated master
(``HapticMasterDevice`` held by the impedance hand following ``ContactScript``), the mapping
and the master port (:class:`master_site.haptics.MasterHaptics`); the follower port
(:class:`follower_site.haptics.FollowerHaptics`) and the lag servo against the tissue wall
(:class:`follower_site.haptics.ContactFollowerDevice`). Messages between them go through
:class:`transport.impairment.ImpairmentModel` (the same delay, jitter, loss and burst model the
transport applies), so a run takes about a second instead of the experiment's 15 s wall time,
and gives the same traces (``MASTER_TRACE_FIELDS`` and ``follower_site.haptics.TRACE_FIELDS``)
for :func:`telecath.experiment.analyze_traces`.

It leaves out what the two-process experiment adds: the safety gate, OS scheduling jitter and
the real transport. Use it to tune and test the coupling laws; use the experiment to check the
system.
"""

from __future__ import annotations

import heapq
import random
from dataclasses import dataclass, field

import numpy as np

from follower_site.haptics import TRACE_FIELDS, ContactFollowerDevice, FollowerHaptics
from master_site import mapping
from master_site.haptic_device import HapticMasterDevice
from master_site.haptics import MasterHaptics
from master_site.site import MASTER_TRACE_FIELDS, MasterConfig, master_trace_row
from sim.operator import ContactScript, ImpedanceOperator
from sim.tissue import ContactEnvironment, TissueWall
from telecath.coupling import DEFAULT_PARAMS, packet_to_wire
from telecath.joints import Forces, Joints
from telecath.loop import elapsed_tick
from telecath.messages import Mode
from transport.impairment import ImpairmentModel, ImpairmentSpec

FEEDBACK_TIMEOUT_S = MasterConfig().feedback_timeout_s


@dataclass(frozen=True)
class ContactRun:
    """One lockstep run's settings. Times in s, wall in follower mm, stiffness in N/m."""

    coupling: str = "tdpa"
    m2f: ImpairmentSpec = field(default_factory=ImpairmentSpec)
    f2m: ImpairmentSpec = field(default_factory=ImpairmentSpec)
    seed: int = 1
    wall_mm: float = 10.0
    wall_stiffness: float = 1000.0
    duration_s: float = 12.0
    rate_hz: float = 1000.0
    params: tuple = DEFAULT_PARAMS
    follower_phase: float = 0.5  # the follower ticks this fraction of a period after the master
    hiccup_prob: float = 0.0  # per tick and site: the chance that the site's loop stalls (a busy machine)
    hiccup_ticks: int = 5  # how many ticks a stall skips
    hiccup_sites: tuple[str, ...] = ("master", "follower")  # which loops stall


class _Channel:
    """Messages in flight in one direction, released at their delivery times."""

    def __init__(self, spec: ImpairmentSpec, seed: int):
        self.model = ImpairmentModel(spec, seed)
        self._heap: list[tuple[float, int, object]] = []
        self._n = 0

    def send(self, t: float, message) -> None:
        for due in self.model.delivery_times(t):
            self._n += 1
            heapq.heappush(self._heap, (due, self._n, message))

    def receive(self, now: float) -> list:
        out = []
        while self._heap and self._heap[0][0] <= now:
            out.append(heapq.heappop(self._heap)[2])
        return out


def simulate_contact(run: ContactRun = ContactRun()) -> tuple[dict, dict]:
    """Run the contact script; returns (master trace, follower trace) as dicts of arrays."""
    sim = _Lockstep(run)
    rng = random.Random(run.seed + 2)
    dt = 1.0 / run.rate_hz
    master_resumes = follower_resumes = 0  # the tick at which a stalled loop runs again
    for n in range(int(round(run.duration_s * run.rate_hz)) + 1):
        if run.hiccup_prob > 0:
            if n >= master_resumes and rng.random() < run.hiccup_prob and "master" in run.hiccup_sites:
                master_resumes = n + run.hiccup_ticks
            if n >= follower_resumes and rng.random() < run.hiccup_prob and "follower" in run.hiccup_sites:
                follower_resumes = n + run.hiccup_ticks
        if n >= master_resumes:
            sim.master_tick(n * dt)
        if n >= follower_resumes:
            sim.follower_tick((n + run.follower_phase) * dt)
    m = np.asarray(sim.master_rows, dtype=float)
    f = np.asarray(sim.follower.trace, dtype=float)
    return ({name: m[:, i] for i, name in enumerate(MASTER_TRACE_FIELDS)},
            {name: f[:, i] for i, name in enumerate(TRACE_FIELDS)})


class _Lockstep:
    """Both sites' haptic parts; each tick method does what that site's loop does in one tick."""

    def __init__(self, run: ContactRun):
        self.run = run
        self.dt = 1.0 / run.rate_hz
        self.master_dev = HapticMasterDevice(ImpedanceOperator(ContactScript(wall_mm=run.wall_mm)))
        self.follower_dev = ContactFollowerDevice(ContactEnvironment(
            wall=TissueWall(position_mm=run.wall_mm, stiffness_n_per_m=run.wall_stiffness)))
        self.master = MasterHaptics(run.coupling, run.params)
        self.follower = FollowerHaptics(run.coupling, rate_hz=run.rate_hz, params=run.params, record=True,
                                        servo_response=self.follower_dev.step_fraction)
        self.m2f = _Channel(run.m2f, run.seed)
        self.f2m = _Channel(run.f2m, run.seed + 1)
        self.map_cfg = mapping.MappingConfig(max_speed=mapping.FOLLOWER_SPEED)
        self.map_state = mapping.initial_state(self.map_cfg)
        self.engaged = False
        self.setpoint = Joints()
        self.feedback = None  # (seq, force, measured, packet, t_received) of the newest
        self.follower_engaged = False
        self.last_cmd_seq = 0
        self.cmd_seq = 0
        self.fb_seq = 0
        self.master_last: float | None = None
        self.master_rows: list[tuple] = []
        # what the sites measure from heartbeat echoes: here, the nominal round trip
        self.rtt_s = run.m2f.delay_s + run.f2m.delay_s + self.dt

    def master_tick(self, now: float) -> None:
        dev = self.master_dev
        dt = elapsed_tick(self.master_last, now, self.dt)
        self.master_last = now
        dev.update(now)
        handle = dev.measured_js()
        for msg in self.f2m.receive(now):
            if self.feedback is None or msg[0] > self.feedback[0]:
                self.feedback = (*msg, now)
        fb = self.feedback
        if not self.engaged and fb is not None:
            self.map_state = mapping.engage(self.map_cfg, self.map_state, handle, fb[2])
            self.engaged = True
        port_velocity = Joints()
        if self.engaged:
            self.map_state, self.setpoint, _, port_velocity = mapping.step(
                self.map_cfg, self.map_state, handle, dev.measured_jv(), True, self.dt)  # as MasterSite
        self.cmd_seq += 1
        self.m2f.send(now, (self.cmd_seq, self.setpoint, self.engaged,
                            packet_to_wire(self.master.coupling.kind, self.master.coupling.packets)))
        fresh = fb is not None and now - fb[4] <= FEEDBACK_TIMEOUT_S
        force = Forces()
        if self.engaged:
            force = self.master.render(fb[0] if fresh else None, fb[1] if fresh else None, fb[3] if fresh else None,
                                       port_velocity, dt, self.map_state.scale.as_tuple(), self.map_state.clutched,
                                       self.rtt_s)
        dev.servo_jf(force)
        self.master_rows.append(master_trace_row(now, handle.T_mm, dev.true_js().T_mm, self.setpoint.T_mm,
                                                 dev.last_force, self.master.coupling.states, self.engaged))

    def follower_tick(self, now: float) -> None:
        dev = self.follower_dev
        dev.update(now)
        measured = dev.measured_js()
        cmd = None
        for msg in self.m2f.receive(now):
            if msg[0] > self.last_cmd_seq:  # stale_seq: older commands are dropped
                self.last_cmd_seq = msg[0]
                cmd = msg
        if cmd is not None and cmd[2]:
            self.follower_engaged = True
        mode = Mode.ENGAGED if self.follower_engaged else Mode.IDLE
        target = self.follower.step(now, mode, "lockstep", 1, cmd[1] if cmd is not None else None,
                                    cmd[3] if cmd is not None else None, measured, dev.measured_jf(), self.rtt_s)
        if target is not None:
            dev.servo_jp(target)
        self.fb_seq += 1
        self.f2m.send(now, (self.fb_seq, dev.measured_jf(), measured, self.follower.packet()))
