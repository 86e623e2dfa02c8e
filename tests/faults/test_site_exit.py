"""A site that ends its run on purpose (``--duration``, SIGTERM) leaves the session before it writes
its summary and trace, so its peer learns it at once from the liveliness token, not from a
watchdog that happens to expire first while the leaving site is still busy (docs/faults.md)."""

from __future__ import annotations

import os
import threading
import time

import pytest

from tests.conftest import SiteProcess
from tests.faults._support import Watch, wait_status
from transport.session import TransportConfig, open_session

pytestmark = pytest.mark.integration


def _drain(path) -> threading.Thread:
    """Read the named pipe to its end on a thread (the writer's open and writes block until then)."""
    def read() -> None:
        with open(path, "rb") as fh:
            while fh.read(65536):
                pass

    thread = threading.Thread(target=read, daemon=True)
    thread.start()
    return thread


def test_a_master_ending_its_run_is_gone_for_the_follower_at_once_however_long_it_takes_to_exit(endpoint, tmp_path):
    """The master's trace goes to a named pipe that the test opens only after the follower has held: the
    master's exit takes as long as the test wants. Before the fix the token stayed declared meanwhile
    and the follower HOLDed on its 100 ms watchdog (seen in `experiment contact` runs on a busy box,
    where the trace writer's import of numpy alone took longer than the watchdog)."""
    session = "masterexit"
    trace = tmp_path / "master-trace.npz"
    os.mkfifo(trace)
    follower = SiteProcess("follower", "--session", session, "--listen", endpoint)
    master = z = watch = reader = None
    try:
        follower.wait_ready()
        z = open_session(TransportConfig(connect=(endpoint,)))
        watch = Watch(z, session)
        master = SiteProcess("master", "--session", session, "--connect", endpoint, "--operator", "hold",
                             "--duration", "3", "--trace", str(trace))
        master.wait_ready()
        wait_status(z, session, "master", lambda s: s.mode == "ENGAGED", 15.0, "the first engage")
        t_engaged = time.monotonic()
        hold = watch.event("follower", "HOLD", after=t_engaged, timeout_s=15.0, what="the HOLD at the master's end")
        assert master.proc.poll() is None, "the master exited before its trace was read"
        reader = _drain(trace)
        master.proc.wait(timeout=15)
    finally:
        if reader is None and master is not None and master.proc.poll() is None:
            reader = _drain(trace)  # unblock the master so it can be stopped
        if watch is not None:
            watch.close()
        if z is not None:
            z.close()
        if master is not None:
            master.stop()
        follower.stop()
    assert hold.reason == "master_gone", hold
    assert master.proc.returncode == 0
