"""A network partition and its heal: the router both sites reach in client mode is frozen with
SIGSTOP (its TCP connections stay open and carry nothing, as through a cut cable that TCP has not
noticed yet), then resumed. The follower HOLDs on its watchdog, what the router queued meanwhile
arrives stale and is refused, and motion resumes only on a new engage (docs/faults.md).

A network-namespace partition (a veth pair cut with ``ip link set down``) would need root and
``ip netns``; the frozen router needs neither and runs everywhere."""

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
    resumed_on_exit,
    router,
    sigcont,
    sigstop,
    wait_moving,
    wait_status,
    within,
)
from transport.session import TransportConfig, open_session

pytestmark = pytest.mark.integration

PARTITION_S = 1.0  # short of Zenoh's 10 s lease: the links survive, nothing is re-established


def test_a_partition_holds_the_follower_within_the_watchdog_and_after_the_heal_it_moves_only_on_a_new_engage(
        endpoint, tmp_path):
    """HOLD within watchdog (100 ms) + 50 ms of the cut: the spec's bound (measured 100.2-100.9 ms).
    The test's own session goes through the frozen router too, so the follower's summary (HOLD time,
    reason, position, the most it moved in HOLD) tells what it did during the partition."""
    session = "partition"
    relay = router(endpoint)
    follower = master = z = watch = None
    try:
        relay.wait_ready()
        follower = SiteProcess("follower", "--session", session, "--mode", "client", "--connect", endpoint,
                               *REALTIME_FOLLOWER, summary=tmp_path / "f.json")
        follower.wait_ready()
        master = SiteProcess("master", "--session", session, "--mode", "client", "--connect", endpoint,
                             "--operator", "sweep")
        master.wait_ready()
        z = open_session(TransportConfig(mode="client", connect=(endpoint,)))
        watch = Watch(z, session, commands=True)
        engaged = wait_status(z, session, "follower", lambda s: s.mode == "ENGAGED", 15.0, "the first engage")
        wait_moving(watch)
        epoch = engaged.engage_epoch

        with resumed_on_exit(relay.pid):
            t_cut = sigstop(relay.pid)
            time.sleep(PARTITION_S)  # the partition's length: nothing can be watched through it
            t_heal = sigcont(relay.pid)
        resumed = watch.event("follower", "ENGAGED", after=t_cut, epoch_above=epoch, timeout_s=5.0,
                              what="the follower engaged again after the heal")
        healed = wait_status(z, session, "follower", lambda s: s.mode == "ENGAGED", 3.0, "ENGAGED in the status")
    finally:
        if watch is not None:
            watch.close()
        if z is not None:
            z.close()
        for site in (follower, master):  # the follower first: its summary's newest HOLD is the partition's
            if site is not None:
                site.stop()
        relay.stop()

    f = load_summary(tmp_path / "f.json", FollowerSummary)
    assert f is not None
    holds = [h for h in f.hold_events if h.t >= t_cut]
    print(f"\npartition (router SIGSTOP): follower HOLD ({holds[0].reason if holds else '-'}) "
          f"{(holds[0].t - t_cut) * 1e3 if holds else float('nan'):.1f} ms after the cut; re-engaged on epoch "
          f"{resumed.engage_epoch} {(resumed.t - t_heal) * 1e3:.0f} ms after the heal; moved {f.max_move_in_hold} "
          f"in HOLD; dropped {healed.dropped}; {watch.describe()}; engages {f.engages}; first commands seen "
          f"{watch.first_commands}")

    assert len(holds) == 1 and f.holds == 1, f.hold_events
    hold = holds[0]
    # the links stayed up (the router is frozen, not gone): the commands stopped, the tokens did not go
    assert hold.reason == "watchdog", hold.reason
    assert 0.0 < hold.t - t_cut <= WATCHDOG_S + HOLD_SLACK_S, f"HOLD {(hold.t - t_cut) * 1e3:.1f} ms after the cut"
    assert hold.t < t_heal
    # the last command was 100 ms old: the follower was at rest, and stayed there
    moved = f.max_move_in_hold
    assert all(x <= lim for x, lim in zip((moved.T_mm, moved.R_deg, moved.B_deg), STILL_IN_HOLD)), moved

    # after the heal: a new engage, from HOLD, where the follower held, never an old epoch
    assert resumed.from_mode == "HOLD" and resumed.engage_epoch > epoch and resumed.t > t_heal, resumed
    # (from the follower's own record: an observer on a loaded box can miss the engage's first samples)
    at = (hold.at.T_mm, hold.at.R_deg, hold.at.B_deg)
    engage = next(e for e in f.engages if e.epoch == resumed.engage_epoch)
    measured, setpoint = (engage.measured.T_mm, engage.measured.R_deg, engage.measured.B_deg), \
        (engage.setpoint.T_mm, engage.setpoint.R_deg, engage.setpoint.B_deg)
    assert within(measured, at, ENCODER_COUNT), (engage, at)  # it stood still in HOLD
    # no jump on resume: the engage servoed exactly where the follower stood, so within a count of where it
    # held. (A congested router can drop the first engaging commands; the first one through is then as far
    # on as the hand moved meanwhile, 0.3-0.4 mm seen beside two busy loops: the follower keeps that as the
    # epoch's engage offset and the master re-indexes by it, docs/protocol.md "An engage never steps".)
    assert setpoint == measured and within(setpoint, at, ENCODER_COUNT), (engage, at)
    assert healed.bound_session_id == engaged.bound_session_id and healed.engage_epoch == resumed.engage_epoch
    # what the router held back arrived after the heal, and was refused as stale
    assert healed.dropped.get("stale", 0) > 0, healed.dropped
