"""SIGSTOP, then SIGCONT, of the master: the follower HOLDs on its watchdog, stays put, and after the
master wakes moves again only on a new engage, from where it held (docs/faults.md)."""

from __future__ import annotations

import time

import pytest

from telecath.core.status import FollowerSummary, load_summary
from tests.conftest import SiteProcess
from tests.faults._support import (
    ENCODER_COUNT,
    HOLD_SLACK_S,
    REALTIME_FOLLOWER,
    STILL_IN_HOLD,
    WATCHDOG_S,
    Watch,
    max_move,
    resumed_on_exit,
    sigcont,
    sigstop,
    wait_moving,
    wait_status,
    within,
)
from transport.session import TransportConfig, open_session

pytestmark = pytest.mark.integration

STALL_S = 1.0  # long enough for the master to find its feedback stale on waking, short of Zenoh's 10 s lease


def test_a_stalled_master_holds_the_follower_within_the_watchdog_and_it_resumes_only_on_a_new_engage(
        endpoint, tmp_path):
    """HOLD within watchdog (100 ms) + 50 ms of the SIGSTOP: the spec's bound, unloosened. The
    follower's watchdog runs on its own loop, so only a follower loop stalled by a loaded machine
    could miss it; measured 100.1-100.6 ms with other test runs loading the 2-core machine (load
    average 3-7; docs/faults.md)."""
    session = "masterstall"
    follower = SiteProcess("follower", "--session", session, "--listen", endpoint, *REALTIME_FOLLOWER,
                           summary=tmp_path / "f.json")
    master = z = watch = None
    try:
        follower.wait_ready()
        # sweep: the handle keeps moving while the master is stopped (its script runs on the clock), so a
        # resume that did not re-index would jump
        master = SiteProcess("master", "--session", session, "--connect", endpoint, "--operator", "sweep")
        master.wait_ready()
        z = open_session(TransportConfig(connect=(endpoint,)))
        watch = Watch(z, session, commands=True)
        engaged = wait_status(z, session, "follower", lambda s: s.mode == "ENGAGED", 15.0, "the first engage")
        wait_moving(watch)
        epoch = engaged.engage_epoch

        with resumed_on_exit(master.proc.pid):
            t_stop = sigstop(master.proc.pid)
            hold = watch.event("follower", "HOLD", after=t_stop, timeout_s=3.0, what="the follower's HOLD")
            held = wait_status(z, session, "follower", lambda s: s.mode == "HOLD", 3.0, "HOLD in the status")
            # the window in which the follower must not move: a measurement window, not a synchronization
            time.sleep(max(0.0, t_stop + STALL_S - time.monotonic()))
            t_cont = sigcont(master.proc.pid)

        resumed = watch.event("follower", "ENGAGED", after=hold.t, timeout_s=5.0,
                              what="the follower engaged again after SIGCONT")
        in_hold = watch.samples(after=hold.t, before=resumed.t - 1e-6)
        first_engaged, first_command = watch.first_of_engage(resumed)
        after = wait_status(z, session, "follower", lambda s: s.mode == "ENGAGED", 3.0, "ENGAGED in the status")
    finally:
        if watch is not None:
            watch.close()
        if z is not None:
            z.close()
        if master is not None:
            sigcont(master.proc.pid)
            master.stop()
        follower.stop()

    hold_latency = held.hold_since - t_stop
    reengage_s = resumed.t - t_cont
    print(f"\nmaster SIGSTOP: follower HOLD {hold_latency * 1e3:.1f} ms after the signal ({hold.reason}); "
          f"re-engaged {reengage_s * 1e3:.0f} ms after SIGCONT on epoch {resumed.engage_epoch} (was {epoch}); "
          f"dropped {after.dropped}; {watch.describe()}")
    assert hold.reason == "watchdog" and held.hold_reason == "watchdog", (hold.reason, held.hold_reason)
    assert abs(held.hold_since - hold.t) < 1e-6  # the status and the event tell the same entry
    assert 0.0 < hold_latency <= WATCHDOG_S + HOLD_SLACK_S, \
        f"HOLD {hold_latency * 1e3:.1f} ms after SIGSTOP (spec: watchdog 100 ms + 50 ms)"

    # in HOLD, it stays where it held
    assert len(in_hold) > 0.5 * (resumed.t - hold.t) * 1000, f"only {len(in_hold)} feedback samples in HOLD"
    hold_at = in_hold[0].measured
    moved = max_move(in_hold, hold_at)
    assert all(m <= lim for m, lim in zip(moved, STILL_IN_HOLD)), f"moved {moved} in HOLD"
    assert all(s.mode == "HOLD" for s in in_hold), {s.mode for s in in_hold}

    # it left HOLD only on a new engage, and nothing but that engage moved it out of HOLD
    from_hold = [e for e in watch.transitions("follower", after=hold.t, before=resumed.t) if e.seq > hold.seq]
    assert [(e.from_mode, e.to_mode) for e in from_hold] == [("HOLD", "ENGAGED")], watch.describe()
    assert resumed.engage_epoch > epoch and resumed.reason == f"engage:epoch {resumed.engage_epoch}"
    assert resumed.t > t_cont  # not before the master was back
    master_path = [(e.to_mode, e.reason) for e in watch.transitions("master", after=t_cont)]
    assert ("ENGAGING", "reengage") in master_path, master_path

    # no jump: the new epoch starts exactly where the follower held (the master indexed on it)
    assert within(first_engaged.measured, hold_at, ENCODER_COUNT), (first_engaged.measured, hold_at)
    assert within(first_command.setpoint.as_tuple(), hold_at, ENCODER_COUNT), (first_command.setpoint, hold_at)
    assert after.engage_epoch == resumed.engage_epoch and after.bound_session_id == engaged.bound_session_id

    summary = load_summary(tmp_path / "f.json", FollowerSummary)
    assert summary is not None and summary.holds >= 1
    assert summary.hold_events[0].reason == "watchdog"
