"""Master and follower as separate processes over Zenoh on 127.0.0.1 (issue 2, item 9)."""

from __future__ import annotations

import json
import math
import os
import time

import msgspec
import pytest

from telecath.core.joints import Joints
from telecath.core.messages import Heartbeat, MasterCommand, encode
from telecath.core.status import FollowerStatus, MasterStatus
from tests.conftest import SiteProcess, last_json_line, run_cli
from transport.session import TransportConfig, open_session

pytestmark = pytest.mark.integration

# Follower tolerance: a 20 ms first-order lag tracking the sweep (≤ 10 mm/s, ≤ 38 °/s, ≤ 31 °/s).
TRACKING_TOLERANCE = {"T_mm": 0.5, "R_deg": 1.0, "B_deg": 1.0}
# The default follower is the handler + feeder mechanism (issue 4): on HOLD its references brake at
# twice their acceleration limits (2000 mm/s², 3000 °/s², 4000 °/s²), so it may still travel v²/2a after
# HOLD, at most 0.23 mm, 0.27°, 0.8° from the speed limits (30 mm/s, 40 °/s, 80 °/s), and a drive at rest
# may read one encoder count either way (1.6 µm, 0.0064°, 0.013°). It never moves more than that.
MAX_MOVE_IN_HOLD = {"T_mm": 0.25, "R_deg": 0.3, "B_deg": 0.85}
ENCODER_COUNT = {"T_mm": 0.0016, "R_deg": 0.0065, "B_deg": 0.013}


def test_follower_follows_master_within_tolerance():
    result = run_cli("demo", "--duration", "4", "--headless", "--json")
    assert result.returncode == 0, result.stderr
    summary = last_json_line(result.stdout)
    for dof, tolerance in TRACKING_TOLERANCE.items():
        assert summary["tracking_error_rms"][dof] < tolerance, summary["tracking_error_rms"]
    # The follower ends where the master last commanded it. The master's summary "setpoint" is its
    # status snapshot (20 Hz), up to 50 ms older than its last command: 1.5° at the sweep's 30 °/s in R
    # at 4 s (the lag follower's 20 ms lag used to hide that; the mechanism follows more closely).
    for dof in ("T_mm", "R_deg", "B_deg"):
        assert abs(summary["follower_measured"][dof] - summary["master_setpoint"][dof]) < 2.0
    # Behaviour, not timing (loop rates and jitter are benchmarks/loop_jitter.py's): both loops ran
    # the whole time at about their rate. Bounds that hold on a loaded 2-core box, where a site may
    # skip the ticks of a host stall (it counts them as overruns).
    assert summary["commands_accepted"] > 2000
    assert summary["sites"]["master"]["loop_hz"] > 600
    assert summary["sites"]["follower"]["loop_hz"] > 600
    # Nothing is injected; control streams drop on congestion, which a loaded box causes now and then.
    assert summary["link"]["loss"]["master_to_follower"] < 0.05
    assert summary["link"]["loss"]["follower_to_master"] < 0.05


def test_the_demo_passes_its_loop_flags_to_both_sites():
    cpus = sorted(os.sched_getaffinity(0))
    pinned = ["--cpu", f"{cpus[0]},{cpus[1]}"] if len(cpus) >= 2 else []
    result = run_cli("demo", "--duration", "1", "--headless", "--json", "--no-gc-freeze", "--spin-us", "20", *pinned)
    assert result.returncode == 0, result.stderr
    sites = last_json_line(result.stdout)["sites"]
    for index, site in enumerate(("master", "follower")):
        tuning = sites[site]["loop_tuning"]
        assert (tuning["gc"], tuning["spin_us"]) == (False, 20.0), tuning
        assert tuning["cpu"] == (cpus[index] if pinned else None), tuning


@pytest.mark.parametrize("flags, message", [
    (["--cpu", "0"], "--cpu: expected M,F"),
    (["--cpu", "0,0"], "--cpu: the two loops need two CPUs"),
    (["--spin-us", "5000"], "--spin-us: must be 0 or more and below the loop period"),
    (["--rt-io-priority", "3"], "--rt-io-priority: needs --rt-priority N"),
])
def test_bad_demo_loop_flags_are_one_line_errors_before_any_site_starts(flags, message):
    result = run_cli("demo", "--duration", "1", "--headless", *flags)
    assert result.returncode == 2
    assert message in result.stderr and "Traceback" not in result.stderr, result.stderr
    assert len(result.stderr.strip().splitlines()) == 1, result.stderr


def test_injected_delay_shows_in_rtt():
    result = run_cli("demo", "--duration", "4", "--headless", "--json", "--delay", "50ms")
    assert result.returncode == 0, result.stderr
    rtt = last_json_line(result.stdout)["link"]["rtt_ms"]
    assert rtt["n"] > 100
    assert 85.0 <= rtt["p50"] <= 115.0, rtt


def test_injected_loss_is_measured():
    result = run_cli("demo", "--duration", "4", "--headless", "--json", "--loss", "10%", "--seed", "3")
    assert result.returncode == 0, result.stderr
    loss = last_json_line(result.stdout)["link"]["loss"]
    assert 0.07 <= loss["master_to_follower"] <= 0.13, loss
    assert 0.07 <= loss["follower_to_master"] <= 0.13, loss


def test_killing_the_master_holds_the_follower_and_it_stays_put():
    result = run_cli("demo", "--duration", "4", "--headless", "--json", "--fault", "kill-master@2s")
    assert result.returncode == 0, result.stderr
    summary = last_json_line(result.stdout)
    assert summary["follower_mode"] == "HOLD"
    # One HOLD, the kill's, and liveliness caught it: the killed process's link closes, its token goes at
    # once. A watchdog HOLD here would mean the token was missed (the watchdog only covers a silent master).
    assert [event["reason"] for event in summary["hold_events"]] == ["master_gone"], summary["hold_events"]
    # hold_latency_ms: from the kill to that HOLD. Beating the 100 ms watchdog is what made it master_gone.
    assert summary["hold_latency_ms"] is not None
    assert 0 <= summary["hold_latency_ms"] <= 100 + 50
    assert all(abs(v) <= MAX_MOVE_IN_HOLD[k] for k, v in summary["max_move_in_hold"].items()), \
        summary["max_move_in_hold"]


def test_frozen_master_trips_the_watchdog():
    """SIGSTOP keeps the TCP link and liveliness up: only the watchdog can catch it."""
    result = run_cli("demo", "--duration", "4", "--headless", "--json", "--fault", "freeze-master@2s")
    assert result.returncode == 0, result.stderr
    summary = last_json_line(result.stdout)
    reasons = [event["reason"] for event in summary["hold_events"]]
    assert "watchdog" in reasons, summary["hold_events"]
    # The last command left up to a tick before the signal, so HOLD may come just under 100 ms after it.
    assert 100 - 5 <= summary["hold_latency_ms"] <= 100 + 50
    assert all(abs(v) <= MAX_MOVE_IN_HOLD[k] for k, v in summary["max_move_in_hold"].items())


def _follower_status(session, name: str) -> dict:
    replies = list(session.get(f"telecath/{name}/follower/status", timeout=2.0))
    assert replies and replies[0].ok is not None
    return json.loads(replies[0].ok.payload.to_bytes())


def _wait_for(predicate, session, name, timeout=10.0):
    deadline = time.monotonic() + timeout
    status = _follower_status(session, name)
    while not predicate(status):
        assert time.monotonic() < deadline, f"condition not met; last status {status}"
        status = _follower_status(session, name)
    return status


def test_garbage_from_a_foreign_session_is_dropped_counted_and_moves_nothing(endpoint, tmp_path):
    name = "garbage"
    follower = SiteProcess("follower", "--session", name, "--listen", endpoint, summary=tmp_path / "f.json")
    master = None
    foreign = None
    try:
        follower.wait_ready()
        master = SiteProcess("master", "--session", name, "--connect", endpoint, "--operator", "hold")
        master.wait_ready()
        foreign = open_session(TransportConfig(connect=(endpoint,)))
        status = _wait_for(lambda s: s.get("mode") == "ENGAGED", foreign, name)
        session_id = status["bound_session_id"]
        key = f"telecath/{name}/master/command"
        pub = foreign.declare_publisher(key)

        def command(**overrides) -> bytes:
            fields = dict(session_id=session_id, seq=10**9, t_send=time.monotonic(),
                          setpoint=Joints(5.0, 0.0, 0.0), engaged=True, engage_epoch=1)
            fields.update(overrides)
            return encode(MasterCommand(**fields))

        garbage = {
            "command:decode": [b"\x00\xff garbage", bytes(range(7)), encode(Heartbeat(
                site="master", session_id=session_id, seq=1, t_send=0.0)), msgspec.msgpack.encode({"x": 1})],
            "not_finite": [command(setpoint=Joints(math.nan, 0.0, 0.0)), command(velocity=Joints(0.0, math.inf, 0.0))],
            "out_of_range": [command(setpoint=Joints(0.0, 0.0, 500.0)), command(setpoint=Joints(-50.0, 0.0, 0.0))],
            "wrong_session": [command(session_id="0123456789abcdef")],
            "stale_seq": [command(seq=1), command(seq=2)],
        }
        for payloads in garbage.values():
            for payload in payloads:
                pub.put(payload)
        expected = {reason: len(payloads) for reason, payloads in garbage.items()}

        def all_counted(s):
            counts = {**s.get("dropped", {}), **s.get("link_dropped", {})}
            return all(counts.get(reason, 0) >= n for reason, n in expected.items())

        status = _wait_for(all_counted, foreign, name)
        assert status["mode"] == "ENGAGED"
        for dof, value in status["measured"].items():
            assert abs(value) <= ENCODER_COUNT[dof], f"{dof} moved to {value}"
        pub.undeclare()
    finally:
        if foreign is not None:
            foreign.close()
        if master is not None:
            master.stop()
        summary = follower.stop()
    assert summary is not None
    for reason in ("not_finite", "out_of_range", "wrong_session", "stale_seq"):
        assert summary["dropped"].get(reason, 0) >= 1
    assert summary["link_dropped"].get("command:decode", 0) >= 4


def test_sites_through_a_router_in_client_mode(endpoint, tmp_path):
    router = None
    follower = None
    try:
        import subprocess
        import sys

        router = subprocess.Popen([sys.executable, "-m", "telecath.cli", "router", "--listen", endpoint],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        assert "listening" in router.stderr.readline()
        follower = SiteProcess("follower", "--session", "routed", "--mode", "client", "--connect", endpoint,
                               summary=tmp_path / "f.json")
        follower.wait_ready()
        result = run_cli("master", "--session", "routed", "--mode", "client", "--connect", endpoint,
                         "--duration", "2", "--json")
        assert result.returncode == 0, result.stderr
        master = last_json_line(result.stdout)
        assert master["rtt_ms"]["n"] > 50
        assert master["link"]["follower/feedback"]["received"] > 1000
    finally:
        summary = follower.stop() if follower else None
        if router is not None:
            router.terminate()
            router.wait(timeout=10)
    assert summary["accepted"] > 1000


def test_demo_with_live_view_renders_and_exits_cleanly():
    result = run_cli("demo", "--duration", "2")
    assert result.returncode == 0, result.stderr
    assert "telecath demo" in result.stderr and "follower" in result.stderr
    assert "RTT" in result.stdout


def test_one_wildcard_status_query_answers_for_both_sites(endpoint):
    """Each site replies on its own status key, so a wildcard query keeps both replies."""
    from telecath.observe.observer import Observer

    follower = SiteProcess("follower", "--session", "both", "--listen", endpoint)
    master = None
    observer = None
    try:
        follower.wait_ready()
        master = SiteProcess("master", "--session", "both", "--connect", endpoint, "--operator", "hold")
        master.wait_ready()
        observer = Observer("both", endpoint)
        deadline = time.monotonic() + 15.0  # the master is found through the follower: a few polls, more when busy
        latest = observer.poll()
        while set(latest) != {"master", "follower"} and time.monotonic() < deadline:
            latest = observer.poll()
        assert set(latest) == {"master", "follower"}
        for _ in range(10):  # now every single query must carry both replies
            observer.latest = {}
            assert set(observer.poll()) == {"master", "follower"}
        assert isinstance(latest["master"], MasterStatus) and isinstance(latest["follower"], FollowerStatus)
    finally:
        if observer is not None:
            observer.close()
        if master is not None:
            master.stop()
        follower.stop()
