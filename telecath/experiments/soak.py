"""A soak run: both sites at their rate over an impaired link with a dashboard and a recorder
attached, for minutes; what grows (resident memory per process) and what drifts (loop p99, first
window against last) is measured, and any HOLD is counted (benchmarks/soak.py, docs/faults.md)."""

from __future__ import annotations

import os
import pty
import subprocess
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import psutil

from telecath.core.loop import histogram_quantile_us
from telecath.core.status import FollowerStatus, FollowerSummary, HoldEvent, MasterStatus, load_summary
from telecath.experiments.supervisor import SITE_COMMAND, SitePair
from telecath.observe.observer import Observer
from transport.ports import free_tcp_port

SITES = ("master", "follower")


@dataclass(frozen=True)
class SoakConfig:
    """duration_s: the whole run after start-up; RSS growth is counted from ``warmup_s``; loop p99 is
    compared between the first and the last ``window_s`` after the warm-up."""

    duration_s: float = 1800.0
    warmup_s: float = 60.0
    window_s: float = 300.0
    sample_s: float = 5.0
    rate_hz: float = 1000.0
    delay: str = "50ms"
    loss: str = "10%"
    burst: str = "4"  # mean loss burst (Gilbert–Elliott)
    watchdog: str = "100ms"  # the follower's
    session: str = "soak"
    site_flags: tuple[str, ...] = ()  # loop flags both sites get, e.g. ("--rt-priority",)

    def __post_init__(self) -> None:
        if not self.warmup_s + 2 * self.window_s <= self.duration_s:
            raise ValueError(f"soak: warm-up {self.warmup_s:g} s + two windows of {self.window_s:g} s "
                             f"do not fit in {self.duration_s:g} s")


@dataclass
class ProcessMemory:
    name: str
    pid: int
    samples: list[tuple[float, int]] = field(default_factory=list)  # (s since start, RSS bytes)

    def growth_mb(self, after_s: float) -> float | None:
        """RSS at the end minus RSS at the first sample from ``after_s`` on (MB)."""
        late = [rss for t, rss in self.samples if t >= after_s]
        return round((late[-1] - late[0]) / 1e6, 2) if len(late) >= 2 else None

    def series_mb(self, points: int = 30) -> list[tuple[float, float]]:
        """(s, RSS MB) at about ``points`` evenly spaced samples and the last one: a steady climb is a
        leak, a step that stays is a high-water mark (a backlog once drained)."""
        stride = max(1, len(self.samples) // points)
        picked = self.samples[::stride]
        if picked and picked[-1] is not self.samples[-1]:
            picked.append(self.samples[-1])
        return [(round(t, 1), round(rss / 1e6, 1)) for t, rss in picked]


@dataclass
class LoopWindows:
    """A site's loop-period p99 (µs) over the first and the last window after the warm-up."""

    first_p99_us: float | None
    last_p99_us: float | None

    @property
    def ratio(self) -> float | None:
        if not self.first_p99_us or self.last_p99_us is None:
            return None
        return round(self.last_p99_us / self.first_p99_us, 3)


@dataclass
class SoakReport:
    config: SoakConfig
    memory: dict[str, ProcessMemory]
    loops: dict[str, LoopWindows]
    holds: int  # the follower's HOLDs after it first engaged
    not_engaged_samples: dict[str, int]  # status samples after the warm-up that were not ENGAGED, per site
    final: dict[str, MasterStatus | FollowerStatus]
    t_end: float = 0.0  # time.monotonic() when the sampling ended (s)
    hold_events: list[HoldEvent] = field(default_factory=list)  # the follower's until t_end, from its summary
    feeder_faults: list[dict] = field(default_factory=list)  # {t, fault, phase}: the feeder's, from its summary

    def to_dict(self) -> dict:
        warm = self.config.warmup_s
        return {
            "duration_s": self.config.duration_s, "warmup_s": warm, "window_s": self.config.window_s,
            "impairment": {"delay": self.config.delay, "loss": self.config.loss, "burst": self.config.burst},
            "site_flags": list(self.config.site_flags),
            "rss_growth_mb": {name: m.growth_mb(warm) for name, m in self.memory.items()},
            "rss_mb_end": {name: round(m.samples[-1][1] / 1e6, 1) if m.samples else None
                           for name, m in self.memory.items()},
            "rss_mb_series": {name: m.series_mb() for name, m in self.memory.items()},
            "loop_p99_us": {site: {"first": w.first_p99_us, "last": w.last_p99_us, "ratio": w.ratio}
                            for site, w in self.loops.items()},
            "holds": self.holds,
            "hold_reasons": [e.reason for e in self.hold_events],
            "feeder_faults": self.feeder_faults,
            "not_engaged_samples": self.not_engaged_samples,
            "link_loss": {site: {k: v.loss for k, v in s.link.items()} for site, s in self.final.items()},
            "overruns": {site: s.loop.overruns for site, s in self.final.items()},
        }


def run_soak(config: SoakConfig, work_dir: Path, on_progress: Callable[[float], None] | None = None) -> SoakReport:
    """Run the soak; ``work_dir`` keeps the sites' logs and the recording."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    shared = ["--session", config.session, "--rate", f"{config.rate_hz:g}", "--delay", config.delay,
              "--loss", config.loss, "--burst", config.burst, *config.site_flags]
    observers: list[subprocess.Popen] = []
    with SitePair(work_dir, shared, endpoint) as sites:
        observer = None
        try:
            sites.start_follower("--watchdog", config.watchdog, "--summary", str(work_dir / "follower.json"))
            sites.start_master("--operator", "sweep", "--duration", f"{config.duration_s + 60:g}",
                               "--summary", str(work_dir / "master.json"))
            observers = [_start_recorder(config, endpoint, work_dir), _start_dashboard(config, endpoint)]
            observer = Observer(config.session, endpoint, query_timeout_s=1.0)
            processes = {"master": sites.master.proc.pid, "follower": sites.follower.proc.pid,
                         "recorder": observers[0].pid, "dashboard": observers[1].pid}
            report = _sample(config, sites, observer, processes, on_progress)
        finally:
            for proc in observers:
                _stop(proc)
            if observer is not None:
                observer.close()
    summary = load_summary(work_dir / "follower.json", FollowerSummary)
    if summary is not None:
        # the sites' clock is this one (CLOCK_MONOTONIC); the master_gone HOLD of the shutdown is not the soak's
        report.hold_events = [e for e in summary.hold_events if e.t <= report.t_end]
        report.feeder_faults = list(summary.feeder_totals.faults) if summary.feeder_totals is not None else []
    return report


def _sample(config: SoakConfig, sites: SitePair, observer: Observer, pids: dict[str, int],
            on_progress: Callable[[float], None] | None) -> SoakReport:
    memory = {name: ProcessMemory(name, pid) for name, pid in pids.items()}
    handles = {name: psutil.Process(pid) for name, pid in pids.items()}
    histograms: dict[str, list[tuple[float, list]]] = {site: [] for site in SITES}
    not_engaged = {site: 0 for site in SITES}
    holds_at_start: int | None = None
    latest: dict = {}
    start = time.monotonic()
    while (elapsed := time.monotonic() - start) < config.duration_s:
        sites.check_running()
        for name, process in handles.items():
            memory[name].samples.append((elapsed, process.memory_info().rss))
        latest = dict(observer.poll())
        for site in SITES:
            status = latest.get(site)
            if status is None:
                continue
            histograms[site].append((elapsed, status.loop.period_jitter_histogram))
            if elapsed >= config.warmup_s and status.mode != "ENGAGED":
                not_engaged[site] += 1
        follower = latest.get("follower")
        if holds_at_start is None and follower is not None and follower.mode == "ENGAGED":
            holds_at_start = follower.holds
        if on_progress is not None:
            on_progress(elapsed)
        observer.wait_next(max(0.0, config.sample_s - (time.monotonic() - start - elapsed)))
    follower = latest.get("follower")
    holds = follower.holds - (holds_at_start or 0) if follower is not None else -1
    loops = {site: _windows(histograms[site], config) for site in SITES}
    return SoakReport(config, memory, loops, holds, not_engaged, latest, t_end=time.monotonic())


def _windows(snapshots: list[tuple[float, list]], config: SoakConfig) -> LoopWindows:
    """p99 of the loop periods in [warm-up, warm-up + window] and in the last window."""
    def at(t: float) -> list:
        before = [h for s, h in snapshots if s <= t]
        return before[-1] if before else []

    end = snapshots[-1][0] if snapshots else 0.0
    first = histogram_quantile_us(at(config.warmup_s + config.window_s), at(config.warmup_s), 0.99)
    last = histogram_quantile_us(at(end), at(end - config.window_s), 0.99)
    return LoopWindows(first, last)


def _start_recorder(config: SoakConfig, endpoint: str, work_dir: Path) -> subprocess.Popen:
    return subprocess.Popen([*SITE_COMMAND, "record", "--session", config.session, "--connect", endpoint,
                             "--out", str(work_dir / "soak.mcap"), "--force"],
                            stdout=subprocess.DEVNULL, stderr=open(work_dir / "recorder.stderr", "w"))


def _start_dashboard(config: SoakConfig, endpoint: str) -> subprocess.Popen:
    """The dashboard on a pseudo-terminal, as a person would watch it; its output is read and dropped."""
    controller, terminal = pty.openpty()
    proc = subprocess.Popen([*SITE_COMMAND, "dashboard", "--session", config.session, "--connect", endpoint],
                            stdin=terminal, stdout=terminal, stderr=terminal,
                            env=dict(os.environ, COLUMNS="120", LINES="40"))
    os.close(terminal)
    threading.Thread(target=_drain, args=(controller,), daemon=True).start()
    return proc


def _drain(fd: int) -> None:
    try:
        while os.read(fd, 65536):
            pass
    except OSError:
        pass
    finally:
        os.close(fd)


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
