"""Site lifecycle faults with real processes: kill -9 of either site and what comes back after it."""

from __future__ import annotations

import time

import pytest

from telecath.core.status import MasterSummary, load_summary
from tests.conftest import SiteProcess, site_status
from tests.faults._support import wait_status
from transport.session import TransportConfig, open_session

pytestmark = pytest.mark.integration


def test_a_new_master_takes_over_within_2_s_after_a_kill_9_at_the_followers_position(endpoint, tmp_path):
    session = "takeover"
    follower = SiteProcess("follower", "--session", session, "--listen", endpoint, summary=tmp_path / "f.json")
    first = second = None
    z = None
    try:
        follower.wait_ready()
        first = SiteProcess("master", "--session", session, "--connect", endpoint, "--operator", "sweep")
        first.wait_ready()
        z = open_session(TransportConfig(connect=(endpoint,)))
        engaged = wait_status(z, session, "follower", lambda s: s.mode == "ENGAGED", 15.0, "the first engage")
        first.kill()
        held = wait_status(z, session, "follower", lambda s: s.mode == "HOLD", 5.0, "HOLD after the kill")
        assert held.hold_reason == "master_gone" and held.bound_session_id == engaged.bound_session_id
        second = SiteProcess("master", "--session", session, "--connect", endpoint, "--operator", "hold")
        second.wait_ready()
        started = time.monotonic()
        master = wait_status(z, session, "master", lambda s: s.mode == "ENGAGED", 5.0, "the new master engaged")
        took = time.monotonic() - started
        follower_now = site_status(z, session, "follower")
        assert follower_now.mode == "ENGAGED" and follower_now.bound_session_id == master.session_id
        assert master.session_id != engaged.bound_session_id
        assert took < 2.0, f"the new master engaged {took:.2f} s after it was ready"
        # indexed at the follower's position: the follower did not move from where it held
        assert abs(follower_now.measured.T_mm - held.measured.T_mm) < 0.5
        assert abs(follower_now.measured.R_deg - held.measured.R_deg) < 1.0
    finally:
        if z is not None:
            z.close()
        for master in (second, first):
            if master is not None:
                master.kill()
        follower.stop()


def test_a_restarted_follower_moves_only_on_an_engage_made_after_it_appeared(endpoint, tmp_path):
    session = "restart"
    master = SiteProcess("master", "--session", session, "--listen", endpoint, "--operator", "hold",
                         summary=tmp_path / "m.json")
    first = second = None
    z = None
    try:
        master.wait_ready()
        first = SiteProcess("follower", "--session", session, "--connect", endpoint)
        first.wait_ready()
        z = open_session(TransportConfig(connect=(endpoint,)))
        before = wait_status(z, session, "follower", lambda s: s.mode == "ENGAGED", 15.0, "the first engage")
        first.kill()
        wait_status(z, session, "master", lambda s: s.mode in ("FOLLOWER_LOST", "FOLLOWER_HOLD"), 5.0,
              "the master noticing the follower is gone")
        second = SiteProcess("follower", "--session", session, "--connect", endpoint, summary=tmp_path / "f.json")
        second.wait_ready()
        after = wait_status(z, session, "follower", lambda s: s.mode == "ENGAGED", 10.0, "an engage of the new follower")
        assert after.engage_epoch > before.engage_epoch  # a new engage, not the epoch the old process followed
        wait_status(z, session, "master", lambda s: s.mode == "ENGAGED" and s.engage_epoch == after.engage_epoch, 5.0,
              "the master engaged on the new follower's epoch")  # its status is a 20 Hz snapshot: it may lag
    finally:
        if z is not None:
            z.close()
        for follower in (second, first):
            if follower is not None:
                follower.kill()
        master.stop()
    summary = load_summary(tmp_path / "m.json", MasterSummary)
    assert summary is not None
    reasons = [e.event for e in summary.engage_events]
    assert reasons.count("engage") >= 2 and any(r in ("follower_restarted", "follower_back") for r in reasons), \
        reasons
