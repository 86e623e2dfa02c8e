"""kill -9 of the follower, seen from the master: it must stay FOLLOWER_LOST while no follower is
there (tests/faults/test_lifecycle.py covers the restarted follower; docs/faults.md)."""

from __future__ import annotations

import time

import pytest

from tests.conftest import SiteProcess
from tests.faults._support import Watch, wait_status
from transport.session import TransportConfig, open_session

pytestmark = pytest.mark.integration

DEAD_WINDOW_S = 0.6  # past the master's 0.25 s feedback timeout and its 0.25 s auto re-engage


def test_a_killed_follower_stays_lost_at_the_master_until_a_follower_is_back(endpoint):
    session = "followergone"
    master = SiteProcess("master", "--session", session, "--listen", endpoint, "--operator", "hold")
    follower = z = watch = None
    try:
        master.wait_ready()
        follower = SiteProcess("follower", "--session", session, "--connect", endpoint)
        follower.wait_ready()
        z = open_session(TransportConfig(connect=(endpoint,)))
        watch = Watch(z, session)
        wait_status(z, session, "master", lambda s: s.mode == "ENGAGED", 15.0, "the first engage")
        watch.wait(lambda: len(watch.feedback) > 50, 5.0, "feedback reaching the test")
        t_kill = time.monotonic()
        follower.kill()  # kill -9
        lost = watch.event("master", "FOLLOWER_LOST", after=t_kill, timeout_s=3.0, what="FOLLOWER_LOST")
        time.sleep(max(0.0, t_kill + DEAD_WINDOW_S - time.monotonic()))  # a window with no follower at all
        status = wait_status(z, session, "master", lambda s: True, 3.0, "the master's status")
        path = [(e.from_mode, e.to_mode, e.reason) for e in watch.transitions("master", after=t_kill)]
    finally:
        if watch is not None:
            watch.close()
        if z is not None:
            z.close()
        if follower is not None:
            follower.kill()
        master.stop()
    print(f"\nfollower kill -9: master {lost.reason} {(lost.t - t_kill) * 1e3:.1f} ms after; then {path}")
    assert lost.reason == "follower_gone" and lost.t - t_kill < 0.25, lost
    assert status.mode == "FOLLOWER_LOST" and status.engage_epoch == lost.engage_epoch, status.mode
    assert path == [("ENGAGED", "FOLLOWER_LOST", "follower_gone")], path
