"""A flood on the follower's command key: oversized payloads and garbage at a high rate."""

from __future__ import annotations

import time

import pytest

from tests.conftest import SiteProcess, site_status
from tests.faults._support import wait_status
from transport.session import TransportConfig, open_session

pytestmark = [pytest.mark.integration, pytest.mark.slow]


def test_ten_8_mib_payloads_and_garbage_hold_nothing_and_every_drop_is_counted(endpoint, tmp_path):
    """Ten 8 MiB payloads once cost 655 loop overruns in 1.8 s and tripped the follower's own watchdog.

    Overruns depend on the machine's load (a loaded 2-core box overruns a Python 1 kHz loop now and
    then): the bound compares the flood with a quiet spell of the same length measured just before."""
    session = "flood"
    follower = SiteProcess("follower", "--session", session, "--listen", endpoint, summary=tmp_path / "f.json")
    master = None
    z = None
    try:
        follower.wait_ready()
        master = SiteProcess("master", "--session", session, "--connect", endpoint, "--operator", "hold")
        master.wait_ready()
        z = open_session(TransportConfig(connect=(endpoint,)))
        before = wait_status(z, session, "follower", lambda s: s.mode == "ENGAGED", 15.0, "the first engage")
        time.sleep(2.0)  # the quiet spell to compare with: a measurement window, not a synchronization
        quiet = site_status(z, session, "follower")
        pub = z.declare_publisher(f"telecath/{session}/master/command")
        big, garbage = b"\x00" * (8 << 20), b"\xc1 not msgpack"
        for _ in range(10):
            pub.put(big)
        sent = 0
        flood_end = time.monotonic() + 2.0
        while time.monotonic() < flood_end:
            for _ in range(100):
                pub.put(garbage)
            sent += 100
            time.sleep(0.01)  # about 10,000 a second
        after = site_status(z, session, "follower")
        pub.undeclare()
    finally:
        if z is not None:
            z.close()
        if master is not None:
            master.stop()
        follower.stop()
    assert after.mode == "ENGAGED" and after.holds == before.holds == 0, (after.mode, after.hold_reason)
    quiet_overruns = quiet.loop.overruns - before.loop.overruns
    flood_overruns = after.loop.overruns - quiet.loop.overruns
    assert flood_overruns <= 2 * quiet_overruns + 20, (quiet_overruns, flood_overruns)
    dropped = after.link_dropped
    assert dropped.get("command:oversize", 0) >= 1  # the publisher's own queue may drop some of the ten
    assert dropped.get("command:decode", 0) > 0.5 * sent, (dropped, sent)
