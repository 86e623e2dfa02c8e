"""kill -9, then restart, of the Zenoh router both sites reach in client mode: the follower HOLDs
during the outage, the link comes back by itself, and motion resumes only on a new engage
(docs/faults.md)."""

from __future__ import annotations

import time

import pytest

from telecath.core.status import FollowerSummary, MasterSummary, load_summary
from tests.conftest import SiteProcess
from tests.faults._support import (
    ENCODER_COUNT,
    HOLD_SLACK_S,
    REALTIME_FOLLOWER,
    WATCHDOG_S,
    Watch,
    router,
    stopping_distance,
    wait_moving,
    wait_status,
    within,
)
from transport.session import TransportConfig, open_session

# slow: the outage lasts as long as Zenoh's reconnect backoff (1 s, then 2 s, 4 s apart): 4 s on an idle
# machine, past 10 s when the restarted router is slow to come up on a loaded one
pytestmark = [pytest.mark.integration, pytest.mark.slow]

RECONNECT_S = 15.0  # Zenoh clients retry their router at 1 s, then 2 s, 4 s apart


def test_a_router_killed_and_restarted_holds_the_follower_and_motion_resumes_only_on_a_new_engage(
        endpoint, tmp_path):
    """The outage cannot be watched through the router it takes down: the follower's summary
    (its HOLD entries, time, reason, position, the most it moved in HOLD) tells what it did."""
    session = "routerkill"
    first = router(endpoint)
    second = follower = master = z = watch = None
    try:
        first.wait_ready()
        follower = SiteProcess("follower", "--session", session, "--mode", "client", "--connect", endpoint,
                               *REALTIME_FOLLOWER, summary=tmp_path / "f.json")
        follower.wait_ready()
        master = SiteProcess("master", "--session", session, "--mode", "client", "--connect", endpoint,
                             "--operator", "sweep", summary=tmp_path / "m.json")
        master.wait_ready()
        z = open_session(TransportConfig(mode="client", connect=(endpoint,)))
        watch = Watch(z, session, commands=True)
        engaged = wait_status(z, session, "follower", lambda s: s.mode == "ENGAGED", 15.0, "the first engage")
        wait_moving(watch)
        epoch = engaged.engage_epoch

        t_kill = time.monotonic()
        first.kill()  # kill -9
        second = router(endpoint)
        second.wait_ready()
        t_up = time.monotonic()
        resumed = watch.event("follower", "ENGAGED", after=t_kill, epoch_above=epoch, timeout_s=RECONNECT_S,
                              what="the follower engaged again after the router's restart")
        first_engaged, first_command = watch.first_of_engage(resumed, with_command=False)
        reengage = next((e for e in watch.transitions("master", after=t_kill)
                         if e.to_mode == "ENGAGING" and e.engage_epoch == resumed.engage_epoch), None)
        wait_status(z, session, "master", lambda s: s.mode == "ENGAGED" and s.engage_epoch == resumed.engage_epoch,
                    5.0, "the master engaged on the new epoch")
    finally:
        if watch is not None:
            watch.close()
        if z is not None:
            z.close()
        for site in (follower, master):  # the follower first: its summary's newest HOLD is the outage's
            if site is not None:
                site.stop()
        for r in (second, first):
            if r is not None:
                r.kill()

    f = load_summary(tmp_path / "f.json", FollowerSummary)
    m = load_summary(tmp_path / "m.json", MasterSummary)
    assert f is not None and m is not None
    holds = [h for h in f.hold_events if h.t >= t_kill]
    print(f"\nrouter kill -9: follower HOLD ({holds[0].reason if holds else '-'}) "
          f"{(holds[0].t - t_kill) * 1e3 if holds else float('nan'):.1f} ms after the kill; router up again "
          f"{t_up - t_kill:.2f} s after; re-engaged on epoch {resumed.engage_epoch} {resumed.t - t_kill:.2f} s "
          f"after the kill ({resumed.t - t_up:.2f} s after the restart); moved {f.max_move_in_hold} in HOLD; "
          f"{watch.describe()}; holds {f.hold_events}; kill {t_kill:.3f} up {t_up:.3f}")

    # the outage put the follower in HOLD, once, at once
    assert len(holds) == 1 and f.holds == 1, f.hold_events
    hold = holds[0]
    # its token went with the router's link (master_gone), or the commands stopped (watchdog): whichever first
    assert hold.reason in ("master_gone", "watchdog"), hold.reason
    assert hold.t - t_kill <= WATCHDOG_S + HOLD_SLACK_S, f"HOLD {(hold.t - t_kill) * 1e3:.1f} ms after the kill"
    # it stopped within its braking distance (the HOLD may catch it moving) and stayed stopped
    moved = f.max_move_in_hold  # of the newest HOLD: this one
    assert all(x <= lim for x, lim in zip((moved.T_mm, moved.R_deg, moved.B_deg), stopping_distance())), moved

    # motion resumed on a new engage only, after the router was back, from HOLD, by the master's reengage
    assert resumed.from_mode == "HOLD" and resumed.engage_epoch > epoch and resumed.t > t_up, resumed
    events = [(e.event, e.epoch) for e in m.engage_events]
    assert ("engage", resumed.engage_epoch) in events and events.count(("engage", resumed.engage_epoch)) == 1, events
    assert reengage is not None and reengage.reason == "reengage", \
        f"the test's own session came back after the master re-engaged: {watch.describe()}"
    # no jump: the new epoch starts where the follower is
    assert first_command is not None
    assert within(first_command.setpoint.as_tuple(), first_engaged.measured, ENCODER_COUNT), \
        (first_command.setpoint, first_engaged.measured)
    # where it rests now is where its HOLD brakes took it (hold.at + at most the braking distance)
    at = (hold.at.T_mm, hold.at.R_deg, hold.at.B_deg)
    assert within(first_engaged.measured, at, stopping_distance()), (first_engaged.measured, at)
