"""The dashboard's model and renderer, against a fixed-size capture console."""

import pytest
from rich.console import Console

import msgspec

from telecath.core.errors import UserError
from telecath.core.status import FollowerStatus, MasterStatus, decode_status
from telecath.observe.dashboard import DashboardModel, DashboardRunner, render, sparkline

FOLLOWER_JSON = {
    "site": "follower", "session": "lab1", "t": 10.0, "mode": "ENGAGED", "measured": {"T_mm": 12.5, "R_deg": 30.0, "B_deg": -4.0},
    "commanded": {"T_mm": 12.75, "R_deg": 30.5, "B_deg": -4.0},
    "force": {"T_n": 0.125, "R_mnm": 0.0, "B_mnm": 1.5},
    "tracking_error_rms": {"T_mm": 0.2, "R_deg": 0.4, "B_deg": 0.3},
    "loop": {"loop_hz": 999.9, "period_jitter_p99_us": 85.0, "overruns": 0},
    "rtt_ms": {"p50": 0.41, "p95": 0.7, "max": 2.0, "n": 100},
    "link": {"master/command": {"rate_hz": 1000.0, "loss": 0.02, "jitter_ms": 0.05, "duplicates": 3,
                                "reordered": 1, "impairment": "delay 50ms"}},
    "dropped": {"stale_seq": 2}, "link_dropped": {},
    "feeder": {"phase": "DRIVE", "cart_gripper": "CLOSED", "forward_gripper": "OPEN", "cart_mm": 40.0,
               "feeder_R_deg": 30.0},
}
MASTER_JSON = {
    "site": "master", "session": "lab1", "t": 10.0, "mode": "ENGAGED", "handle": {"T_mm": 4.0, "R_deg": 30.5, "B_deg": -4.0},
    "setpoint": {"T_mm": 12.75, "R_deg": 30.5, "B_deg": -4.0}, "force": {"T_n": 0.1, "R_mnm": 0.0, "B_mnm": 1.0},
    "feedback_age_s": 0.001, "loop": {"loop_hz": 1000.0, "period_jitter_p99_us": 70.0, "overruns": 1},
    "rtt_ms": {"p50": 100.4, "p95": 101.2, "max": 103.0, "n": 300},
    "link": {"follower/feedback": {"rate_hz": 998.0, "loss": 0.1, "jitter_ms": 0.2, "duplicates": 0,
                                   "reordered": 0, "impairment": "loss 10% (bernoulli)"}},
}
# What the status queryables answer, decoded as the observer decodes it.
FOLLOWER = decode_status(msgspec.json.encode(FOLLOWER_JSON))
MASTER = decode_status(msgspec.json.encode(MASTER_JSON))
replace = msgspec.structs.replace


def test_status_json_decodes_to_the_sites_types():
    assert isinstance(FOLLOWER, FollowerStatus) and isinstance(MASTER, MasterStatus)
    assert FOLLOWER.measured.T_mm == 12.5 and FOLLOWER.link["master/command"].loss == 0.02
    assert MASTER.rtt_ms.p50 == 100.4 and MASTER.force.B_mnm == 1.0
    with pytest.raises(msgspec.ValidationError):
        decode_status(msgspec.json.encode({**FOLLOWER_JSON, "measured": {"T_mm": "far"}}))


def capture(renderable, width=120, height=60) -> str:
    console = Console(width=width, height=height, record=True, color_system=None, legacy_windows=False)
    console.print(renderable)
    return console.export_text()


def model_with_data(now=10.0) -> DashboardModel:
    model = DashboardModel("lab1", started_at=0.0)
    model.ingest("master", MASTER, now)
    model.ingest("follower", FOLLOWER, now)
    model.sample(now)
    return model


def test_render_shows_every_section_with_values():
    text = capture(render(model_with_data().snapshot(10.2), 120))
    for expected in ("session lab1", "master", "follower", "ENGAGED", "12.75", "12.50", "30.5°",
                     "0.125 N", "1.50 mN·m", "999.9 Hz", "p50 100.40 ms", "p95 101.20 ms", "2.0%", "10.0%",
                     "delay 50ms", "follower:stale_seq 2", "phase DRIVE", "cart_gripper CLOSED",
                     "cart 40.0 mm", "alerts", "master: — → ENGAGED"):
        assert expected in text, expected


def test_stale_data_is_marked_not_shown_as_current():
    model = model_with_data(now=10.0)
    model.ingest("master", MASTER, 12.0)  # master keeps answering, the follower went silent at t=10
    model.sample(12.3)
    text = capture(render(model.snapshot(12.3), 120))
    assert "no data for 2.3 s" in text
    assert any("follower: no data for" in a.text for a in model.alerts)
    model.ingest("follower", FOLLOWER, 12.5)
    assert model.alerts[-1].text == "follower: data again"


def test_never_heard_from_says_so():
    model = DashboardModel("lab1", started_at=0.0)
    model.ingest("master", MASTER, 1.0)
    text = capture(render(model.snapshot(1.0), 120))
    assert "no data yet" in text


def test_mode_changes_drops_and_faults_raise_alerts():
    model = model_with_data(now=1.0)
    held = replace(FOLLOWER, mode="HOLD", mode_reason="watchdog", hold_reason="watchdog", dropped={"stale_seq": 7},
                   faults=["limit_switch"])
    model.ingest("follower", held, 2.0)
    texts = [(a.level, a.text) for a in model.alerts]
    assert ("error", "follower: ENGAGED → HOLD (watchdog)") in texts
    assert ("warn", "follower: dropped 5 × stale_seq") in texts
    assert ("error", "follower: fault limit_switch") in texts
    assert all(a.t == 2.0 for a in model.alerts if "follower: ENGAGED" in a.text)


@pytest.mark.parametrize("width", [60, 80, 100, 160])
def test_layout_fits_any_width(width):
    text = capture(render(model_with_data().snapshot(10.0), width), width=width)
    assert all(len(line) <= width for line in text.splitlines())
    assert "ENGAGED" in text and "RTT" in text


def test_histories_feed_sparklines():
    model = DashboardModel("lab1", started_at=0.0)
    for k in range(20):
        model.ingest("master", replace(MASTER, rtt_ms=msgspec.structs.replace(MASTER.rtt_ms, p50=float(k))), float(k))
        model.sample(float(k))
    assert model.rtt_history[-1] == 19.0
    assert sparkline(model.rtt_history, 20) == sparkline(list(range(20)), 20)


def test_sparkline():
    assert sparkline([]) == ""
    assert sparkline([1, 1, 1]) == "▁▁▁"
    assert sparkline([0, None, 7]) == "▁ █"
    assert len(sparkline(range(100), 30)) == 30


def test_refresh_is_capped_at_10_hz():
    with pytest.raises(UserError, match="--refresh"):
        DashboardRunner(observer=None, model=DashboardModel("s", 0.0), refresh_hz=30)


def test_a_master_alarm_is_an_error_alert_and_shown_in_its_panel():
    model = model_with_data(now=1.0)
    model.ingest("master", replace(MASTER, alarms=["foreign_commands"]), 2.0)
    assert ("error", "master: ALARM foreign_commands") in [(a.level, a.text) for a in model.alerts]
    assert "ALARM" in capture(render(model.snapshot(2.0), 120)) and "foreign_commands" in capture(
        render(model.snapshot(2.0), 120))
