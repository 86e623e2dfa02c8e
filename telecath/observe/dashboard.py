"""Terminal dashboard: a read-only live view of a session (issue 6).

Three parts, kept apart:

* :class:`DashboardModel` ingests status snapshots (from the sites' status queryables)
  with the local time they arrived, keeps short histories and raises timestamped alerts.
  Pure: no clock, no I/O.
* :func:`render` turns a :class:`Snapshot` into rich renderables. Pure function of the
  snapshot and the width it is drawn at; missing or stale data is marked as such.
* :class:`DashboardRunner` polls an :class:`~telecath.observe.observer.Observer` and redraws at
  most 10 times a second on a thread of its own, in a process other than the sites'.

The dashboard publishes nothing: it only queries ``telecath/<session>/*/status``.
"""

from __future__ import annotations

import math
import os
import threading
import time
from collections import deque
from dataclasses import dataclass

from rich.console import Console, Group
from rich.live import Live
from rich.panel import Panel
from rich.table import Table
from rich.text import Text

from telecath.core.errors import UserError
from telecath.core.status import AnyStatus, MasterStatus, NamedForces, NamedJoints, RttStatus

STALE_AFTER_S = 1.0
MAX_REFRESH_HZ = 10.0
HISTORY = 120
SPARK = "▁▂▃▄▅▆▇█"
SITES = ("master", "follower")


def sparkline(values, width: int = 40) -> str:
    """Unicode sparkline of the last ``width`` values (None/NaN drawn as a gap)."""
    data = list(values)[-width:]
    finite = [v for v in data if v is not None and math.isfinite(v)]
    if not finite:
        return ""
    lo, hi = min(finite), max(finite)
    span = hi - lo
    out = []
    for v in data:
        if v is None or not math.isfinite(v):
            out.append(" ")
        elif span <= 0:
            out.append(SPARK[0])
        else:
            out.append(SPARK[min(len(SPARK) - 1, int((v - lo) / span * (len(SPARK) - 1) + 0.5))])
    return "".join(out)


@dataclass
class Alert:
    t: float  # seconds since the dashboard started
    level: str  # "info" | "warn" | "error"
    text: str


@dataclass
class Snapshot:
    """Everything :func:`render` draws. ``age_s[site]`` is None when never heard from."""

    session: str
    elapsed_s: float
    status: dict[str, AnyStatus]
    age_s: dict[str, float | None]
    rtt_history: list[float | None]
    error_history: list[float | None]
    alerts: list[Alert]
    title: str = "telecath dashboard"
    progress: tuple[float, float] | None = None  # (elapsed, duration) for a demo


class DashboardModel:
    """Ingests site statuses; produces snapshots and alerts. Times: the dashboard's clock (s)."""

    def __init__(self, session: str, started_at: float, title: str = "telecath dashboard"):
        self.session = session
        self.title = title
        self._t0 = started_at
        self.status: dict[str, AnyStatus] = {}
        self.received_at: dict[str, float] = {}
        self.rtt_history: deque[float | None] = deque(maxlen=HISTORY)
        self.error_history: deque[float | None] = deque(maxlen=HISTORY)
        self.alerts: deque[Alert] = deque(maxlen=50)
        self._stale: dict[str, bool] = {}
        self.progress: tuple[float, float] | None = None

    def _alert(self, now: float, level: str, text: str) -> None:
        self.alerts.append(Alert(round(now - self._t0, 1), level, text))

    def ingest(self, site: str, status: AnyStatus, now: float) -> None:
        previous = self.status.get(site)
        if previous is None or previous.mode != status.mode:
            level = "error" if status.mode in ("HOLD", "FAULT", "FOLLOWER_LOST") else "info"
            why = f" ({status.mode_reason})" if status.mode_reason and level == "error" else ""
            self._alert(now, level, f"{site}: {previous.mode if previous else '—'} → {status.mode}{why}")
        if previous is not None:
            old_drops = _drops(previous)
            for reason, count in _drops(status).items():
                if count > old_drops.get(reason, 0):
                    self._alert(now, "warn", f"{site}: dropped {count - old_drops.get(reason, 0)} × {reason}")
        old_faults = set(getattr(previous, "faults", ()) or ())
        for fault in sorted(set(getattr(status, "faults", ()) or ()) - old_faults):
            self._alert(now, "error", f"{site}: fault {fault}")
        old_control, new_control = _control_state(previous), _control_state(status)
        if previous is not None and new_control != old_control and new_control is not None:
            level = "error" if new_control in ("fallback", "lost") else "info"
            self._alert(now, level, f"{site}: tip control {old_control or '—'} → {new_control}"
                                    f"{' (open loop: no fresh tracker sample)' if new_control == 'fallback' else ''}")
        old_alarms = set(getattr(previous, "alarms", ()) or ())
        for alarm in sorted(set(getattr(status, "alarms", ()) or ()) - old_alarms):
            self._alert(now, "error", f"{site}: ALARM {alarm}")
        if self._stale.get(site):
            self._alert(now, "info", f"{site}: data again")
            self._stale[site] = False
        self.status[site] = status
        self.received_at[site] = now

    def sample(self, now: float) -> None:
        """Append one point to the histories and check staleness (call at the refresh rate)."""
        master = self.status.get("master")
        self.rtt_history.append(master.rtt_ms.p50 if master is not None and self._fresh("master", now) else None)
        follower = self.status.get("follower")
        err = None
        if follower is not None and self._fresh("follower", now):
            err = abs(follower.commanded.T_mm - follower.measured.T_mm)
        self.error_history.append(err)
        for site in SITES:
            if site in self.received_at and not self._fresh(site, now) and not self._stale.get(site):
                self._stale[site] = True
                self._alert(now, "warn", f"{site}: no data for {now - self.received_at[site]:.1f} s")

    def _fresh(self, site: str, now: float) -> bool:
        at = self.received_at.get(site)
        return at is not None and now - at <= STALE_AFTER_S

    def snapshot(self, now: float) -> Snapshot:
        return Snapshot(
            session=self.session,
            elapsed_s=now - self._t0,
            status=dict(self.status),
            age_s={site: (now - self.received_at[site]) if site in self.received_at else None for site in SITES},
            rtt_history=list(self.rtt_history),
            error_history=list(self.error_history),
            alerts=list(self.alerts),
            title=self.title,
            progress=self.progress,
        )


def _drops(status: AnyStatus) -> dict[str, int]:
    """Command drops (the follower's gate) and link drops of one site, by reason."""
    return {**getattr(status, "dropped", {}), **status.link_dropped}


# ----------------------------------------------------------------------------- rendering

def _fmt(value, unit: str = "", digits: int = 2) -> str:
    if value is None:
        return "—"
    if isinstance(value, float):
        return f"{value:.{digits}f}{unit}"
    return f"{value}{unit}"


def _joints(q: NamedJoints | None) -> str:
    if q is None:
        return "—"
    return f"T {q.T_mm:7.2f} mm  R {q.R_deg:7.1f}°  B {q.B_deg:6.1f}°"


def _forces(f: NamedForces | None) -> str:
    if f is None:
        return "—"
    return f"T {f.T_n:6.3f} N  R {f.R_mnm:6.2f} mN·m  B {f.B_mnm:6.2f} mN·m"


MODE_STYLE = {"ENGAGED": "bold green", "ENGAGING": "green", "CLUTCH": "yellow", "IDLE": "cyan", "HOLD": "bold red",
              "FOLLOWER_HOLD": "bold red", "FOLLOWER_LOST": "bold red", "FAULT": "bold white on red"}


def _site_panel(site: str, status: AnyStatus | None, age: float | None, narrow: bool):
    if status is None or age is None:
        return Panel(Text("no data yet", style="dim italic"), title=site, border_style="dim")
    table = Table.grid(padding=(0, 1))
    table.add_column(style="dim", no_wrap=True)
    table.add_column(overflow="fold")
    stale = age > STALE_AFTER_S
    mode_text = Text(status.mode, style=MODE_STYLE.get(status.mode, ""))
    if stale:
        mode_text = Text(f"{status.mode} (no data for {age:.1f} s)", style="bold yellow")
    table.add_row("mode", mode_text)
    for label, text in _site_rows(status):
        table.add_row(label, text)
    loop = status.loop
    table.add_row("loop", f"{_fmt(loop.loop_hz, ' Hz', 1)}  jitter p99 {_fmt(loop.period_jitter_p99_us, ' µs', 0)}"
                          f"  overruns {_fmt(loop.overruns)}")
    style = "yellow" if stale else ("red" if status.mode in ("HOLD", "FAULT", "FOLLOWER_LOST") else "blue")
    return Panel(table, title=f"{site}", border_style=style)


def _site_rows(status: AnyStatus) -> list[tuple[str, str]]:
    if isinstance(status, MasterStatus):
        rows = [("handle", _joints(status.handle)), ("setpoint", _joints(status.setpoint)),
                ("feedback", _forces(status.force)), ("fb age", _fmt(status.feedback_age_s, " s", 3)),
                ("control", status.control)]
        if status.alarms:
            rows.append(("ALARM", ", ".join(status.alarms)))
        return rows
    rows = [("commanded", _joints(status.commanded)), ("measured", _joints(status.measured)),
            ("force", _forces(status.force)),
            ("track rms", "  ".join(f"{k} {_fmt(v, '', 3)}" for k, v in status.tracking_error_rms.items()) or "—")]
    if status.feeder is not None:
        f = status.feeder
        rows.append(("feeder", f"phase {f.phase}  cart_gripper {f.cart_gripper}  forward_gripper {f.forward_gripper}"
                               f"  cart {_fmt(f.cart_mm, ' mm', 1)}"))
    rows += _control_rows(status)
    return rows


def _control_state(status: AnyStatus | None) -> str | None:
    """The follower's closed-loop state (closed, fallback, lost, waiting, open), None without one."""
    tip_control = getattr(status, "tip_control", None)
    return tip_control.state if tip_control is not None else None


def _control_rows(status) -> list[tuple[str, str]]:
    """--control and, closed loop, the controller's state and the tracker's health."""
    if status.tip_control is None or status.tracker is None:
        return [("control", status.control)]
    c, t = status.tip_control, status.tracker
    return [("control", f"{status.control} ({c.state})  fallbacks {c.fallbacks}  tracker_lost {c.tracker_lost}"
                        f"  |target−tracked| {_fmt(c.error_cm, ' cm', 2)}"),
            ("tracker", f"{'alive' if t.alive else 'SILENT'}  {_fmt(t.measured_rate_hz, ' Hz', 0)}  age "
                        f"{_fmt(t.age_ms, ' ms', 0)}  lost {t.dropped}/{t.samples}  {t.source}")]


def _link_panel(snapshot: Snapshot, width: int):
    wide = width >= 110
    columns = ["direction", "stream", "rate Hz", "loss", "jitter ms"] + (["dups", "reord", "impairment"] if wide else [])
    table = Table(expand=True, show_edge=False, pad_edge=False)
    for col in columns:
        table.add_column(col, no_wrap=col != "impairment", overflow="ellipsis")
    for receiver, direction in (("follower", "m→f" if not wide else "master→follower"),
                                ("master", "f→m" if not wide else "follower→master")):
        status = snapshot.status.get(receiver)
        if status is None:
            table.add_row(direction, "—", "no data", *[""] * (len(columns) - 3))
            continue
        for name, s in status.link.items():
            row = [direction, name.split("/")[-1], _fmt(s.rate_hz, "", 0), f"{100 * s.loss:.1f}%",
                   _fmt(s.jitter_ms, "", 3)]
            if wide:
                row += [_fmt(s.duplicates), _fmt(s.reordered), s.impairment]
            table.add_row(*row)
    rows = Table.grid(padding=(0, 1))
    rows.add_column(style="dim", no_wrap=True)
    rows.add_column()
    none = RttStatus()
    m_rtt = snapshot.status["master"].rtt_ms if "master" in snapshot.status else none
    f_rtt = snapshot.status["follower"].rtt_ms if "follower" in snapshot.status else none
    rows.add_row("RTT (master)", f"p50 {_fmt(m_rtt.p50, ' ms', 2)}  p95 {_fmt(m_rtt.p95, ' ms', 2)}"
                                 f"  max {_fmt(m_rtt.max, ' ms', 2)}")
    rows.add_row("RTT (follower)", f"p50 {_fmt(f_rtt.p50, ' ms', 2)}  p95 {_fmt(f_rtt.p95, ' ms', 2)}")
    spark_width = max(10, min(60, width - 30))
    rows.add_row("RTT p50", sparkline(snapshot.rtt_history, spark_width) or "no data")
    rows.add_row("track |ΔT|", sparkline(snapshot.error_history, spark_width) or "no data")
    drops = {f"{site}:{reason}": n for site, s in snapshot.status.items() for reason, n in _drops(s).items()}
    rows.add_row("drops", "  ".join(f"{k} {v}" for k, v in sorted(drops.items())) or "none")
    return Panel(Group(table, rows), title="link", border_style="blue")


def _ratio(felt: float | None, sensed: float | None) -> str:
    """felt / sensed, '—' where either is missing or the sensed force is too small to divide by."""
    if felt is None or sensed is None or abs(sensed) < 1e-3:
        return "—"
    return f"{felt / sensed:.2f}"


def force_rows(follower, master) -> list[tuple[str, str]]:
    """Felt (the master's rendered force) against sensed (the follower's load cell and torque
    estimates) per DOF, and the wall's force on the catheter tip with the model it came from."""
    sensed = follower.force
    felt = master.force if master is not None else None
    rows = []
    for label, name, unit, digits in (("feeder T", "T_n", "N", 3), ("handler R", "R_mnm", "mN·m", 2),
                                      ("knob B", "B_mnm", "mN·m", 2)):
        s, f = getattr(sensed, name), None if felt is None else getattr(felt, name)
        rows.append((label, f"sensed {_fmt(s, ' ' + unit, digits)}  felt {_fmt(f, ' ' + unit, digits)}"
                            f"  felt/sensed {_ratio(f, s)}"))
    tip = follower.tip
    if tip is None or tip.contact_force_n is None:
        rows.append(("tip", "no contact model"))
        return rows
    wall = math.sqrt(sum(v * v for v in tip.contact_force_n))
    rows.append(("tip wall", f"|F| {wall:.3f} N  felt/|F| {_ratio(None if felt is None else abs(felt.T_n), wall)}"
                             f"  ({', '.join(f'{v:.2f}' for v in tip.contact_force_n)}) N"))
    model = f"{tip.source} (rod weight {tip.rod_weight:.2f})  fallbacks {tip.fallbacks}  substeps {tip.rod_substeps}"
    if tip.rod_realtime_factor is not None:
        model += f"  rod {tip.rod_realtime_factor:.2f}× real time"
    if tip.rod_error:
        model += f"  error: {tip.rod_error}"
    rows.append(("tip model", model))
    return rows


def _force_panel(snapshot: Snapshot):
    rows = Table.grid(padding=(0, 1))
    rows.add_column(style="dim", no_wrap=True)
    rows.add_column(overflow="fold")
    for label, text in force_rows(snapshot.status["follower"], snapshot.status.get("master")):
        rows.add_row(label, text)
    return Panel(rows, title="force: felt (master) vs sensed (follower)", border_style="blue")


def _alerts_panel(snapshot: Snapshot, lines: int):
    text = Text()
    style = {"info": "cyan", "warn": "yellow", "error": "bold red"}
    for alert in snapshot.alerts[-lines:]:
        text.append(f"{alert.t:7.1f}s ", style="dim")
        text.append(alert.text + "\n", style=style.get(alert.level, ""))
    if not snapshot.alerts:
        text.append("none", style="dim")
    return Panel(text, title="alerts", border_style="magenta")


def render(snapshot: Snapshot, width: int = 120):
    """The whole dashboard as a rich renderable, laid out for ``width`` columns."""
    header = Text()
    header.append(f"{snapshot.title}", style="bold")
    header.append(f"  session {snapshot.session}", style="cyan")
    if snapshot.progress is not None:
        elapsed, duration = snapshot.progress
        header.append(f"  {elapsed:5.1f}/{duration:g} s")
    else:
        header.append(f"  {snapshot.elapsed_s:6.1f} s")
    narrow = width < 100
    panels = [_site_panel(site, snapshot.status.get(site), snapshot.age_s.get(site), narrow) for site in SITES]
    if narrow:
        sites = Group(*panels)
    else:
        sites = Table.grid(expand=True)
        sites.add_column(ratio=1)
        sites.add_column(ratio=1)
        sites.add_row(*panels)
    force = [_force_panel(snapshot)] if "follower" in snapshot.status else []
    return Group(header, sites, *force, _link_panel(snapshot, width), _alerts_panel(snapshot, 4 if narrow else 6))


# ----------------------------------------------------------------------------- running

DASHBOARD_NICENESS = 10


def _lower_priority() -> None:
    """Yield the CPU to control loops sharing this machine (drawing is never urgent)."""
    try:
        if os.nice(0) < DASHBOARD_NICENESS:
            os.nice(DASHBOARD_NICENESS - os.nice(0))
    except OSError:
        pass  # not permitted here: the view still works, only without the courtesy


class DashboardRunner:
    """Polls status and redraws at ``refresh_hz`` (≤ 10) on its own thread."""

    def __init__(self, observer, model: DashboardModel, console=None, refresh_hz: float = 4.0,
                 screen: bool = False, clock=time.monotonic):
        if not 0 < refresh_hz <= MAX_REFRESH_HZ:
            raise UserError(f"--refresh: must be in (0, {MAX_REFRESH_HZ:g}] Hz, got {refresh_hz:g}")
        self.observer = observer
        self.model = model
        self.console = console or Console(stderr=True)
        self.period = 1.0 / refresh_hz
        self.screen = screen
        self._clock = clock
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="telecath-dashboard", daemon=True)
        self.frames = 0
        self.lock = threading.Lock()

    def start(self) -> "DashboardRunner":
        _lower_priority()
        self._thread.start()
        return self

    def _poll_once(self) -> None:
        latest = self.observer.poll()
        now = self._clock()
        with self.lock:
            for site, status in latest.items():
                if status is not self.model.status.get(site):
                    self.model.ingest(site, status, now)
            self.model.sample(now)

    def _renderable(self):
        with self.lock:
            snapshot = self.model.snapshot(self._clock())
        return render(snapshot, self.console.size.width)

    def _run(self) -> None:
        with Live(self._renderable(), console=self.console, screen=self.screen, auto_refresh=False,
                  transient=False) as live:
            while not self._stop.is_set():
                started = self._clock()
                try:
                    self._poll_once()
                except Exception as exc:  # a failed query is shown, never fatal to the view
                    with self.lock:
                        self.model._alert(self._clock(), "warn", f"query failed: {exc}")
                live.update(self._renderable(), refresh=True)
                self.frames += 1
                self._stop.wait(max(0.0, self.period - (self._clock() - started)))

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)


__all__ = ["DashboardModel", "DashboardRunner", "Snapshot", "render", "sparkline"]
