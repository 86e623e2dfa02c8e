"""Closed-loop tip tracking on the real-time sites (issue 16): both sites run ``--control closed`` over
Zenoh on 127.0.0.1, the follower's simulated tracker feeds its tip controller; when the tracker stops
the follower says it runs open loop (fallback), then HOLDs ``tracker_lost``."""

from __future__ import annotations

import math
import signal
import statistics
import sys
import threading
import time

import msgspec
import pytest

from telecath.cli import main
from tests.conftest import SiteProcess, site_status
from transport.session import TransportConfig, open_session

pytestmark = pytest.mark.integration

SESSION = "cl"
TRACKED_STATUSES = 15  # closed-loop statuses (10 Hz polls) seen before the tracker is stopped
# The sweep operator at half scale moves the target at up to 5 mm/s, 19 deg/s and 15 deg/s (at full scale R would
# need all the controller's speed, 0.95 x 40 deg/s, and the 14 deg of shaft play could not be taken up); the plant's
# 6 mm and 14 deg of shaft play are not in the master's design kinematics. Lockstep MEE closed loop is 0.6-2 mm,
# open loop 6-15 mm; the bound is loose for a loaded 2-core box, where the follower's loop may skip ticks.
MEDIAN_TIP_ERROR_CM = 0.5
HOLD_AFTER_S = 1.0  # --tracker-hold-after: the fallback that long HOLDs the follower (default 2 s)


def _poll(z, stop: threading.Event, seen: list) -> None:
    while not stop.is_set():
        status = site_status(z, SESSION, "follower")
        alive = [str(r.ok.key_expr) for r in z.liveliness().get(f"telecath/{SESSION}/tracker/alive/*", timeout=1.0)
                 if r.ok is not None]
        if status is not None:
            seen.append((time.monotonic(), status, alive))
        stop.wait(0.1)


def _wait(predicate, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    event = threading.Event()
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        event.wait(0.1)


def test_both_sites_closed_the_tip_tracks_and_a_stopped_tracker_falls_back_then_holds(endpoint, tmp_path):
    follower = SiteProcess("follower", "--session", SESSION, "--listen", endpoint, "--rate", "500",
                           "--watchdog", "300ms", "--control", "closed", "--tracker-hold-after", f"{HOLD_AFTER_S:g}s",
                           summary=tmp_path / "follower.json")
    master = z = None
    seen: list = []
    stop = threading.Event()
    poller = None
    try:
        follower.wait_ready(40.0)
        master = SiteProcess("master", "--session", SESSION, "--connect", endpoint, "--rate", "500",
                             "--control", "closed", "--operator", "sweep", "--scale", "0.5,0.5,0.5", "--duration", "30")
        master.wait_ready(40.0)
        z = open_session(TransportConfig(connect=(endpoint,)))
        poller = threading.Thread(target=_poll, args=(z, stop, seen), daemon=True)
        poller.start()
        _wait(lambda: sum(1 for _, s, _ in seen if s.mode == "ENGAGED" and s.tip_control.state == "closed")
              >= TRACKED_STATUSES, 40.0, "the follower to track in closed loop")
        follower.proc.send_signal(signal.SIGUSR1)  # the tracker goes silent (demo --fault stop-tracker)
        _wait(lambda: any(s.mode == "HOLD" and s.mode_reason == "tracker_lost" for _, s, _ in seen), 40.0,
              "the follower to HOLD tracker_lost after the tracker stopped")
    finally:
        stop.set()
        if poller is not None:
            poller.join(timeout=10)
        if z is not None:
            z.close()
        if master is not None:
            master.stop()
        summary = follower.stop()

    statuses = [s for _, s, _ in seen]
    assert all(s.control == "closed" for s in statuses)
    tracking = [(s, alive) for _, s, alive in seen
                if s.mode == "ENGAGED" and s.tip_control.state == "closed" and s.tip_control.tip_target_cm]
    assert len(tracking) >= TRACKED_STATUSES
    errors = [math.dist(s.tip.position_cm, s.tip_control.tip_target_cm) for s, _ in tracking]
    print(f"tip error, closed loop: median {statistics.median(errors):.3f} cm, max {max(errors):.3f} cm "
          f"over {len(errors)} statuses")
    assert statistics.median(errors) < MEDIAN_TIP_ERROR_CM, sorted(errors)
    # the tracker's health while it runs: about its 40 Hz, fresh, its liveliness token seen by an observer
    assert statistics.median(s.tracker.measured_rate_hz for s, _ in tracking) > 20
    assert all(s.tracker.alive and s.tracker.age_ms is not None for s, _ in tracking)
    assert sum(1 for _, alive in tracking if alive) >= len(tracking) // 2
    # the tracker stops: open loop on the model first, said so, then HOLD tracker_lost and the token is gone
    states = [s.tip_control.state for s in statuses]
    first_fallback = states.index("fallback") if "fallback" in states else None
    assert first_fallback is not None, states
    lost = next(i for i, s in enumerate(statuses) if s.mode == "HOLD" and s.mode_reason == "tracker_lost")
    assert first_fallback < lost
    assert statuses[lost].tip_control.state == "lost" and statuses[lost].tip_control.tracker_lost == 1
    # --tracker-hold-after: the HOLD came after that long in fallback, by the follower's own clock
    assert statuses[lost].tip_control.fallback_s >= HOLD_AFTER_S, statuses[lost].tip_control
    assert not statuses[lost].tracker.alive and seen[lost][2] == []
    assert statuses[lost].tip_control.fallbacks >= 1
    # the simulated operator re-engages after a HOLD: without a tracker each engage falls back and HOLDs again
    held = [e for e in summary["hold_events"] if e["reason"] == "tracker_lost"]
    assert len(held) >= 1 and summary["tip_control"]["tracker_lost"] == len(held), summary["hold_events"]
    assert summary["control"] == "closed" and summary["tip_control"]["state"] in ("fallback", "lost")
    assert summary["tracker"]["delivered"] > 0 and summary["tracker"]["dropped"] > 0  # what came after the stop


@pytest.fixture
def switch_interval():
    """The site command sets the interpreter's switch interval for its loop; give pytest its own back."""
    before = sys.getswitchinterval()
    yield
    sys.setswitchinterval(before)


@pytest.mark.parametrize("site, flags, message", [
    ("follower", ["--control", "shut"], "--control: expected open or closed, got 'shut'"),
    ("follower", ["--tracker-rate", "100"], "--tracker-rate: needs --control closed"),
    ("follower", ["--control", "closed", "--tracker-rate", "1000"], "--tracker-rate: must be 40 to 250 Hz"),
    ("follower", ["--control", "closed", "--tracker-latency", "1.5s"], "--tracker-latency: must be below 1 s"),
    ("follower", ["--control", "closed", "--tracker-dropout", "1"], "--tracker-dropout: must be below 100%"),
    ("follower", ["--control", "closed", "--tracker-outage", "4s,2s"], "--tracker-outage: END must be after START"),
    ("follower", ["--control", "closed", "--tip-rate", "0"], "--control closed: the simulated tracker needs"),
    ("follower", ["--tracker-hold-after", "1s"], "--tracker-hold-after: needs --control closed"),
    ("follower", ["--control", "closed", "--tracker-hold-after", "0.1s"], "--tracker-hold-after: must be 0.2 to 60 s"),
    ("demo", ["--control", "closed", "--tracker-hold-after", "soon"], "--tracker-hold-after"),
    ("master", ["--control", "tip"], "--control: expected open or closed"),
    ("demo", ["--control", "closed", "--tracker-noise", "-1"], "--tracker-noise: must be a finite number >= 0"),
    ("demo", ["--tracker-outage", "3s"], "--tracker-outage: needs --control closed"),
    ("demo", ["--fault", "stop-tracker@0.5s"], "--fault stop-tracker: needs --control closed"),
])
def test_bad_control_and_tracker_flags_are_one_line_errors_before_anything_starts(site, flags, message, capsys,
                                                                                  switch_interval):
    extra = ["--headless"] if site == "demo" else []
    assert main([site, "--duration", "1", *extra, *flags]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err, err
    assert len(err.strip().splitlines()) == 1, err


def test_the_dashboard_shows_the_control_mode_and_the_trackers_health_and_alerts_on_fallback():
    from rich.console import Console

    from telecath.core.status import FollowerStatus, MasterStatus, TipControlStatus, TrackerStatus
    from telecath.observe.dashboard import DashboardModel, render

    tracker = TrackerStatus(source="sim:aurora", rate_hz=40.0, samples=400, delivered=396, dropped=4,
                            measured_rate_hz=40.0, age_ms=31.0, alive=True)
    closed = FollowerStatus(session="cl", t=1.0, mode="ENGAGED", control="closed", tracker=tracker,
                            tip_control=TipControlStatus(state="closed", error_cm=0.08))
    model = DashboardModel("cl", started_at=0.0)
    model.ingest("follower", closed, 1.0)
    model.ingest("follower", msgspec.structs.replace(
        closed, t=2.0, tracker=msgspec.structs.replace(tracker, alive=False, age_ms=400.0),
        tip_control=TipControlStatus(state="fallback", fallbacks=1)), 2.0)
    console = Console(width=120, height=60, record=True, color_system=None)
    console.print(render(model.snapshot(2.0), width=120))
    text = console.export_text()
    assert "closed (fallback)" in text and "fallbacks 1" in text
    assert "SILENT" in text and "lost 4/400" in text and "age 400 ms" in text
    assert any(a.level == "error" and "closed → fallback" in a.text for a in model.alerts)
    open_loop = FollowerStatus(session="cl", t=1.0, mode="ENGAGED")
    model.ingest("follower", open_loop, 3.0)
    console = Console(width=120, height=60, record=True, color_system=None)
    console.print(render(model.snapshot(3.0), width=120))
    assert "control" in console.export_text() and "tracker " not in console.export_text()
    # the master's panel says its --control too
    model.ingest("master", MasterStatus(session="cl", t=3.0, mode="ENGAGED", control="closed"), 3.0)
    console = Console(width=120, height=60, record=True, color_system=None)
    console.print(render(model.snapshot(3.0), width=120))
    master_panel = console.export_text().split("master")[1]
    assert "control" in master_panel and "closed" in master_panel
