"""Both sites' shipped cores in one process on one simulated clock: no Zenoh, no OS, deterministic.

:class:`LockstepSites` ticks a :class:`master_site.core.MasterCore` with its device and a
:class:`follower_site.core.FollowerCore` with its device, tick by tick, and carries their commands
and feedback through :class:`transport.impairment.ImpairmentModel` (the delay, jitter, loss and
burst model the transport applies on its receive path). What the two-process runs add is the real
transport, heartbeats and liveliness (the measured round trip is the nominal one here) and OS
scheduling; stalled loops can be modelled with ``Stalls``.

:func:`simulate_contact` is the contact experiment on it (``telecath experiment contact
--lockstep``); the path experiments use it through :mod:`telecath.experiments.paths_lockstep`.
"""

from __future__ import annotations

import heapq
import random
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from follower_site.core import FollowerCore, FollowerCoreConfig, FollowerInbox
from follower_site.device import FollowerDevice
from follower_site.device_io import follower_tick
from follower_site.haptics import COUPLING_PARAMS_FOR, TRACE_FIELDS, ContactFollowerDevice, FollowerHaptics
from follower_site.safety import SafetyConfig
from master_site.core import MasterCore, MasterCoreConfig, MasterInbox
from master_site.device import MasterDevice
from master_site.device_io import read_master
from master_site.haptic_device import HapticMasterDevice
from master_site.haptics import MASTER_TRACE_FIELDS, trace_row
from sim.operator import ContactScript, ImpedanceOperator
from sim.tissue import ContactEnvironment, TissueWall
from transport.impairment import ImpairmentModel, ImpairmentSpec

LOCKSTEP_SESSION_ID = "lockstep"


class Channel:
    """Messages in flight in one direction, released at their delivery times."""

    def __init__(self, spec: ImpairmentSpec, seed: int):
        self.model = ImpairmentModel(spec, seed)
        self._heap: list[tuple[float, int, object]] = []
        self._n = 0

    def send(self, t: float, message) -> None:
        for due in self.model.delivery_times(t):
            self._n += 1
            heapq.heappush(self._heap, (due, self._n, message))

    def receive(self, now: float) -> list[tuple[object, float]]:
        """(message, receive time) of everything due by ``now``, in delivery order."""
        out = []
        while self._heap and self._heap[0][0] <= now:
            out.append((heapq.heappop(self._heap)[2], now))
        return out


@dataclass(frozen=True)
class Stalls:
    """Loop stalls of a busy machine: per tick and site, the chance that the loop skips ``ticks``."""

    probability: float = 0.0
    ticks: int = 5
    sites: tuple[str, ...] = ("master", "follower")


@dataclass
class LockstepSites:
    """The two cores with their devices and the channels between them."""

    master: MasterCore
    master_device: MasterDevice
    follower: FollowerCore
    follower_device: FollowerDevice
    m2f: Channel
    f2m: Channel
    rtt_s: float  # the round trip the cores are told (s): the nominal one
    after_master: Callable[[float], None] | None = None  # called after each master tick (traces)
    after_follower: Callable[[float], None] | None = None  # called after each follower tick (catheter, traces)
    tracker: Callable[[float], Sequence] | None = None  # tracker samples delivered by now (closed loop)

    def master_tick(self, now: float) -> None:
        device = self.master_device
        device.update(now)
        out = self.master.step(now, MasterInbox(self.f2m.receive(now), self.rtt_s), read_master(device))
        self.m2f.send(now, out.command)
        device.servo_jf(out.force)
        if self.after_master is not None:
            self.after_master(now)

    def follower_tick(self, now: float) -> None:
        samples = self.tracker(now) if self.tracker is not None else ()
        out = follower_tick(self.follower, self.follower_device, now,
                            FollowerInbox(self.m2f.receive(now), (), self.rtt_s, samples))
        self.f2m.send(now, out.feedback)
        if self.after_follower is not None:
            self.after_follower(now)

    def run(self, duration_s: float, rate_hz: float, follower_phase: float = 0.5, stalls: Stalls = Stalls(),
            seed: int = 0, on_progress: Callable[[float], None] | None = None) -> None:
        """Tick both sites for ``duration_s`` simulated seconds; the follower ``follower_phase`` of a
        period after the master. ``on_progress(t)`` is called once per simulated second."""
        rng = random.Random(seed)
        dt = 1.0 / rate_hz
        resumes = {"master": 0, "follower": 0}  # the tick at which a stalled loop runs again
        ticks_per_second = int(round(rate_hz))
        for n in range(int(round(duration_s * rate_hz)) + 1):
            if stalls.probability > 0:
                for site in ("master", "follower"):
                    if n >= resumes[site] and rng.random() < stalls.probability and site in stalls.sites:
                        resumes[site] = n + stalls.ticks
            if n >= resumes["master"]:
                self.master_tick(n * dt)
            if n >= resumes["follower"]:
                self.follower_tick((n + follower_phase) * dt)
            if on_progress is not None and n % ticks_per_second == 0:
                on_progress(n * dt)


def nominal_rtt(m2f: ImpairmentSpec, f2m: ImpairmentSpec, rate_hz: float) -> float:
    """What the sites would measure from heartbeat echoes: both delays and a tick."""
    return m2f.delay_s + f2m.delay_s + 1.0 / rate_hz


def gate_config(m2f: ImpairmentSpec, watchdog_s: float = 0.1, **kwargs) -> SafetyConfig:
    """The follower's gate as the experiments set it: commands may age the watchdog plus 6 × the
    jitter, so jitter alone drops nothing."""
    return SafetyConfig(watchdog_s=watchdog_s, max_age_s=watchdog_s + 6.0 * m2f.jitter_s, **kwargs)


# ----------------------------------------------------------------------------- contact
@dataclass(frozen=True)
class ContactRun:
    """One lockstep contact run's settings. Times in s, wall in follower mm, stiffness in N/m."""

    coupling: str = "tdpa"
    m2f: ImpairmentSpec = field(default_factory=ImpairmentSpec)
    f2m: ImpairmentSpec = field(default_factory=ImpairmentSpec)
    seed: int = 1
    wall_mm: float = 10.0
    wall_stiffness: float = 1000.0
    duration_s: float = 12.0
    rate_hz: float = 1000.0
    params: tuple | None = None  # None: the follower device's (follower_site.haptics.COUPLING_PARAMS_FOR)
    follower_phase: float = 0.5  # the follower ticks this fraction of a period after the master
    hiccup_prob: float = 0.0  # per tick and site: the chance that the site's loop stalls (a busy machine)
    hiccup_ticks: int = 5  # how many ticks a stall skips
    hiccup_sites: tuple[str, ...] = ("master", "follower")  # which loops stall
    watchdog_s: float = 0.1
    follower_device: str = "lag"  # lag (the first-order lag) | mechanism (handler + feeder, sensed loads)
    wall: str = "tissue"  # tissue (sim.tissue, on the joint) | vessel (sim.vessel, on the catheter model)
    rod: str = "inline"  # with --wall vessel: inline (the live rod on this clock) | off (the tip map only)


def contact_sites(run: ContactRun) -> LockstepSites:
    """The contact experiment's parts: the impedance hand on the simulated master, the lag follower
    against the tissue wall, both cores as ``telecath master|follower`` build them."""
    master_device = HapticMasterDevice(ImpedanceOperator(ContactScript(wall_mm=run.wall_mm)))
    follower_device = contact_follower_device(run)
    params = run.params
    if params is None:
        params = COUPLING_PARAMS_FOR[run.follower_device]
    master = MasterCore(LOCKSTEP_SESSION_ID, MasterCoreConfig(rate_hz=run.rate_hz, coupling=run.coupling,
                                                              coupling_params=params, rate_limit=True))
    haptics = FollowerHaptics.for_device(run.coupling, follower_device, run.rate_hz, params, record=True)
    follower = FollowerCore(FollowerCoreConfig(safety=gate_config(run.m2f, run.watchdog_s)), haptics=haptics,
                            mechanism=run.follower_device == "mechanism")
    return LockstepSites(master, master_device, follower, follower_device, Channel(run.m2f, run.seed),
                         Channel(run.f2m, run.seed + 1), nominal_rtt(run.m2f, run.f2m, run.rate_hz))


def contact_follower_device(run: ContactRun) -> FollowerDevice:
    """The lag follower against the tissue wall, or the mechanism in the vessel (``follower_device``, ``wall``)."""
    if run.follower_device == "lag" and run.wall == "tissue":
        return ContactFollowerDevice(ContactEnvironment(
            wall=TissueWall(position_mm=run.wall_mm, stiffness_n_per_m=run.wall_stiffness)))
    if run.follower_device == "mechanism" and run.wall == "vessel":
        from follower_site.vessel_device import live_catheter, vessel_environment, vessel_mechanism

        catheter = live_catheter(vessel_environment(run.wall_mm, run.wall_stiffness), rod=run.rod)
        return vessel_mechanism(catheter, seed=run.seed)
    raise ValueError(f"contact: follower {run.follower_device!r} with wall {run.wall!r} is not a combination "
                     "(lag + tissue, mechanism + vessel)")


def simulate_contact(run: ContactRun = ContactRun()) -> tuple[dict, dict]:
    """Run the contact script; returns (master trace, follower trace) as dicts of arrays. With a device
    that knows its true loads (the mechanism) the follower trace adds ``true_T``, ``true_R``, ``true_B``."""
    sites = contact_sites(run)
    master_rows: list[tuple] = []
    sites.after_master = lambda now: master_rows.append(trace_row(now, sites.master_device, sites.master))
    true_jf = getattr(sites.follower_device, "true_jf", None)
    true_rows: list[tuple] = []
    if true_jf is not None:
        sites.after_follower = lambda now: true_rows.append(true_jf().as_tuple())
    sites.run(run.duration_s, run.rate_hz, run.follower_phase,
              Stalls(run.hiccup_prob, run.hiccup_ticks, run.hiccup_sites), seed=run.seed + 2)
    m = np.asarray(master_rows, dtype=float)
    f = np.asarray(sites.follower.haptics.trace, dtype=float)
    follower = {name: f[:, i] for i, name in enumerate(TRACE_FIELDS)}
    if true_rows:
        true = np.asarray(true_rows, dtype=float)
        follower.update({f"true_{d}": true[:, i] for i, d in enumerate("TRB")})
    sites.follower_device.close()
    return ({name: m[:, i] for i, name in enumerate(MASTER_TRACE_FIELDS)}, follower)
