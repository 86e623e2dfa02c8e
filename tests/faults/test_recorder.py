"""A recorder (``telecath record``) stopped with SIGSTOP, then killed with kill -9: an observer's
faults never reach the control path (docs/faults.md)."""

from __future__ import annotations

import time

import pytest

from tests.conftest import SiteProcess, site_status
from tests.faults._support import REALTIME_SITE, Watch, recorder, resumed_on_exit, sigcont, sigstop, wait_status
from transport.session import TransportConfig, open_session

pytestmark = pytest.mark.integration

WINDOW_S = 2.0  # each spell measured: quiet, recorder stopped, recorder killed
RATE_FLOOR = 0.8  # a loop keeps at least this fraction of its rate in the quiet spell (a loose bound)


def _loops(z, session: str):
    follower, master = site_status(z, session, "follower"), site_status(z, session, "master")
    assert follower is not None and master is not None, "a site's status did not answer"
    return follower, master


def _rate(before, after) -> float:
    """Ticks per second of one site's loop between two of its status snapshots (its own clock)."""
    return (after.loop.ticks - before.loop.ticks) / (after.t - before.t)


def test_a_stopped_or_killed_recorder_costs_the_control_path_nothing(endpoint, tmp_path):
    """Loop rates are compared with a quiet spell measured just before (a loaded 2-core machine runs
    a Python 1 kHz loop below 1 kHz now and then); HOLDs and mode changes are not allowed at all. Both
    sites run SCHED_FIFO where the test may grant it, as the shipped units do: at normal priority a
    busy box starved the command stream past the follower's 100 ms watchdog (a HOLD the recorder had
    no part in)."""
    session = "recorderfault"
    follower = SiteProcess("follower", "--session", session, "--listen", endpoint, *REALTIME_SITE,
                           summary=tmp_path / "f.json")
    master = rec = z = watch = None
    try:
        follower.wait_ready()
        master = SiteProcess("master", "--session", session, "--connect", endpoint, "--operator", "sweep",
                             *REALTIME_SITE)
        master.wait_ready()
        z = open_session(TransportConfig(connect=(endpoint,)))
        watch = Watch(z, session)
        wait_status(z, session, "master", lambda s: s.mode == "ENGAGED", 15.0, "the first engage")
        rec = recorder(session, endpoint, tmp_path / "run.mcap")
        rec.wait_ready()
        watch.wait(lambda: len(watch.feedback) > 100, 5.0, "feedback reaching the test")

        spells = {}
        t_quiet = time.monotonic()
        start = _loops(z, session)
        time.sleep(WINDOW_S)  # the spells are measurement windows, not synchronization
        spells["quiet"] = (start, _loops(z, session))

        with resumed_on_exit(rec.pid):
            t_fault = sigstop(rec.pid)
            start = _loops(z, session)
            time.sleep(WINDOW_S)
            spells["stopped"] = (start, _loops(z, session))
            sigcont(rec.pid)

        rec.kill()  # kill -9
        start = _loops(z, session)
        time.sleep(WINDOW_S)
        spells["killed"] = (start, _loops(z, session))
        t_end = time.monotonic()
    finally:
        if watch is not None:
            watch.close()
        if z is not None:
            z.close()
        if rec is not None:
            rec.kill()
        if master is not None:
            master.stop()
        follower.stop()

    rates = {name: (_rate(f0, f1), _rate(m0, m1)) for name, ((f0, m0), (f1, m1)) in spells.items()}
    overruns = {name: (f1.loop.overruns - f0.loop.overruns, m1.loop.overruns - m0.loop.overruns)
                for name, ((f0, m0), (f1, m1)) in spells.items()}
    print(f"\nrecorder faults: loop rates (follower, master) Hz {rates}; overruns {overruns}")

    changes = watch.transitions("follower", after=t_quiet, before=t_end) + \
        watch.transitions("master", after=t_quiet, before=t_end)
    assert not changes, f"mode changes while the recorder failed: {watch.describe()}"
    (f_start, _m_start), _ = spells["quiet"]
    _, (f_end, m_end) = spells["killed"]
    assert f_end.mode == "ENGAGED" and m_end.mode == "ENGAGED", (f_end.mode, m_end.mode)
    assert f_end.holds == f_start.holds, (f_start.holds, f_end.holds, f_end.hold_reason)
    assert f_end.engage_epoch == f_start.engage_epoch == m_end.engage_epoch
    quiet_f, quiet_m = rates["quiet"]
    for name in ("stopped", "killed"):
        f_rate, m_rate = rates[name]
        assert f_rate >= RATE_FLOOR * quiet_f and m_rate >= RATE_FLOOR * quiet_m, (name, rates)
    # the commands kept flowing: the follower accepted about one per master tick in every spell
    for name, ((f0, _m0), (f1, _m1)) in spells.items():
        accepted = (f1.accepted - f0.accepted) / (f1.t - f0.t)
        assert accepted >= RATE_FLOOR * rates["quiet"][1], (name, accepted, rates)
    # the feedback kept flowing to the test (an observer beside the recorder) during the stall
    during = watch.samples(after=t_fault, before=t_fault + WINDOW_S)
    assert len(during) > RATE_FLOOR * WINDOW_S * quiet_f, len(during)
