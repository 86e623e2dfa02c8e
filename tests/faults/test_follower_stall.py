"""SIGSTOP, then SIGCONT, of the follower (a frozen process: a debugger, a swapped-out page, a host
stall): the master finds it lost, the follower stops following when it wakes, and motion resumes
only on a new engage (docs/faults.md).

While the follower is stopped its (simulated) board runs on: it extrapolates the last target for
5 ms and brakes it to rest, so on waking the follower stands where the board braked it, past its
last setpoint, and stays there until the new engage. Three findings here are fixed: a stall a little
past the watchdog once did not HOLD it at all; after waking it crept back towards its pre-stall
setpoint (0.1 mm) because the device ran the feeder's sequencer before the core decided HOLD; and it
crept 0.4 deg because the board's braked target kept a braking acceleration after it had stopped (a
1e-15 residual velocity), which held the drive short of the target until the host moved it on.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import pytest

from telecath.core.messages import MasterCommand, Transition
from telecath.core.status import FollowerStatus
from tests.conftest import SiteProcess
from tests.faults._support import (
    ENCODER_COUNT,
    LOST_AFTER_S,
    STILL_IN_HOLD,
    FeedbackSample,
    Watch,
    max_move,
    resumed_on_exit,
    sigcont,
    sigstop,
    wait_moving,
    wait_status,
    within,
)
from transport.ports import free_tcp_port
from transport.session import TransportConfig, open_session

pytestmark = pytest.mark.integration

LONG_STALL_S = 1.0  # past the master's 0.25 s FOLLOWER_LOST, short of Zenoh's 10 s lease
SHORT_STALL_S = 0.15  # past the follower's 100 ms watchdog, short of the master's 0.25 s FOLLOWER_LOST
SHORT_STALLS = 3


@dataclass
class Stall:
    t_stop: float
    t_cont: float
    epoch_before: int
    woke: list[Transition]  # the follower's transitions from its wake up to (and with) the next engage
    resumed: Transition | None  # the follower's next ENGAGED on a newer epoch
    awake: list[FeedbackSample]  # its feedback from the wake up to that engage
    first_command: MasterCommand | None  # the master's first command on that epoch
    gap: tuple[float, float, float] | None  # the master's setpoint at the wake minus where the follower stood


@dataclass
class Run:
    stalls: list[Stall]
    watch: Watch
    status: FollowerStatus  # after the last stall


def _run(stall_s: float, count: int, tmp_path) -> Run:
    """Master (sweep) listening, follower connecting; ``count`` stalls of ``stall_s``, each once the
    follower is ENGAGED and moving again."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    session = "followerstall"
    master = SiteProcess("master", "--session", session, "--listen", endpoint, "--operator", "sweep")
    follower = z = watch = None
    stalls = []
    try:
        master.wait_ready()
        follower = SiteProcess("follower", "--session", session, "--connect", endpoint, summary=tmp_path / "f.json")
        follower.wait_ready()
        z = open_session(TransportConfig(connect=(endpoint,)))
        watch = Watch(z, session, commands=True)
        wait_status(z, session, "follower", lambda s: s.mode == "ENGAGED", 15.0, "the first engage")
        for _ in range(count):
            moving = wait_moving(watch, travel_mm=0.5)
            with resumed_on_exit(follower.proc.pid):
                t_stop = sigstop(follower.proc.pid)
                if stall_s > LOST_AFTER_S:
                    watch.event("master", "FOLLOWER_LOST", after=t_stop, timeout_s=3.0, what="FOLLOWER_LOST")
                time.sleep(max(0.0, t_stop + stall_s - time.monotonic()))  # the stall's length, not a sync
                t_cont = sigcont(follower.proc.pid)
            # the follower's first tick after the wake sends the first feedback stamped after t_cont
            wake = watch.wait(lambda t_cont=t_cont: next((s for s in watch.feedback if s.t > t_cont), None), 3.0,
                              "feedback after the wake")
            # a new engage, or (no HOLD: it went on following) a second of feedback after the wake
            def settled(t_cont=t_cont, epoch=moving.epoch, wake=wake):
                return next((e for e in watch.events if e.site == "follower" and e.to_mode == "ENGAGED"
                             and e.t >= t_cont and e.engage_epoch > epoch), None) or \
                    any(s.t > wake.t + 1.0 for s in watch.feedback)
            watch.wait(settled, 5.0, "a new engage or a second of feedback after the wake")
            resumed = next((e for e in watch.transitions("follower", after=t_cont)
                            if e.to_mode == "ENGAGED" and e.engage_epoch > moving.epoch), None)
            end = resumed.t if resumed is not None else wake.t + 1.0
            command = watch.command_at(wake.t)
            gap = tuple(a - b for a, b in zip(command[3], wake.measured)) if command is not None else None
            stalls.append(Stall(t_stop, t_cont, moving.epoch,
                                [e for e in watch.transitions("follower", after=wake.t, before=end)],
                                resumed, watch.samples(after=wake.t, before=end - 1e-6),
                                watch.first_commands.get(resumed.engage_epoch) if resumed is not None else None,
                                gap))
            # the follower must move again before the next stall: ENGAGED with fresh motion
            watch.wait(lambda: watch.feedback and watch.feedback[-1].mode == "ENGAGED", 5.0,
                       "the follower following again")
            watch.forget_feedback()
        status = wait_status(z, session, "follower", lambda s: True, 3.0, "the follower's status")
    finally:
        if watch is not None:
            watch.close()
        if z is not None:
            z.close()
        if follower is not None:
            sigcont(follower.proc.pid)
            follower.stop()
        master.stop()
    return Run(stalls, watch, status)


@pytest.fixture(scope="module")
def long_stall(tmp_path_factory) -> Run:
    return _run(LONG_STALL_S, 1, tmp_path_factory.mktemp("long_stall"))


def test_a_follower_stalled_past_the_masters_timeout_is_lost_and_moves_again_only_on_a_new_engage(long_stall):
    run = long_stall
    stall = run.stalls[0]
    watch = run.watch
    lost = next(e for e in watch.transitions("master", after=stall.t_stop) if e.to_mode == "FOLLOWER_LOST")
    print(f"\nfollower SIGSTOP {LONG_STALL_S:g} s: master FOLLOWER_LOST ({lost.reason}) "
          f"{(lost.t - stall.t_stop) * 1e3:.0f} ms after the signal; on waking the follower went "
          f"{[(e.to_mode, e.reason) for e in stall.woke]}; re-engaged "
          f"{(stall.resumed.t - stall.t_cont) * 1e3:.0f} ms after SIGCONT; moved "
          f"{max_move(stall.awake, stall.awake[0].measured)} before it; dropped {run.status.dropped}; "
          f"{watch.describe()}")

    # the master: lost after its 0.25 s feedback timeout (the token stays: the process lives)
    assert lost.reason == "feedback_timeout", lost
    assert LOST_AFTER_S - 0.02 <= lost.t - stall.t_stop <= LOST_AFTER_S + 0.05, lost.t - stall.t_stop

    # the follower, on waking, stops following: HOLD on its watchdog, or CLUTCH when the first command it
    # takes is the lost master's (pedal-up) one; it never goes on with the old epoch
    assert stall.woke, f"no transition after the wake: {watch.describe()}"
    first = stall.woke[0]
    assert first.from_mode == "ENGAGED" and (first.to_mode, first.reason) in (("HOLD", "watchdog"),
                                                                             ("CLUTCH", "pedal_released")), first
    assert {s.mode for s in stall.awake} == {first.to_mode}, {s.mode for s in stall.awake}
    # what the master sent during the stall came out of the socket late and was refused
    assert run.status.dropped.get("stale", 0) > 0, run.status.dropped

    # motion resumed on a new epoch only, on the master's deliberate re-engage
    resumed = stall.resumed
    assert resumed is not None and resumed.engage_epoch > stall.epoch_before and resumed.t > stall.t_cont
    assert [e.to_mode for e in stall.woke] == [first.to_mode, "ENGAGED"], watch.describe()
    master_after = [(e.to_mode, e.reason) for e in watch.transitions("master", after=stall.t_cont)]
    assert ("FOLLOWER_HOLD", "follower_back") in master_after and ("ENGAGING", "reengage") in master_after, \
        master_after
    # no jump: the new epoch's first setpoint is where the follower stood
    assert stall.first_command is not None
    assert within(stall.first_command.setpoint.as_tuple(), stall.awake[-1].measured, ENCODER_COUNT), \
        (stall.first_command.setpoint, stall.awake[-1].measured)


def test_a_follower_that_wakes_from_a_stall_stays_where_it_stands_until_the_new_engage(long_stall):
    stall = long_stall.stalls[0]
    moved = max_move(stall.awake, stall.awake[0].measured)
    assert all(m <= lim for m, lim in zip(moved, STILL_IN_HOLD)), \
        f"moved {moved} between its wake and the new engage (it stood at {stall.awake[0].measured})"


def test_a_follower_stalled_past_its_watchdog_holds_on_waking(tmp_path):
    run = _run(SHORT_STALL_S, SHORT_STALLS, tmp_path)
    print(f"\nfollower SIGSTOP {SHORT_STALL_S * 1e3:.0f} ms x{SHORT_STALLS}: "
          + "; ".join(f"stopped {(s.t_cont - s.t_stop) * 1e3:.0f} ms, woke {[(e.to_mode, e.reason) for e in s.woke]}, "
                      f"the master's setpoint "
                      f"{tuple(round(g, 2) for g in s.gap) if s.gap else None} away" for s in run.stalls))
    for stall in run.stalls:
        assert stall.woke and (stall.woke[0].to_mode, stall.woke[0].reason) == ("HOLD", "watchdog"), \
            f"no HOLD after a {SHORT_STALL_S * 1e3:.0f} ms stall: {run.watch.describe()}"
