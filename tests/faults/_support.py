"""Shared pieces of the fault tests (tests/faults/test_*.py; docs/faults.md).

* :class:`Watch`: subscribes to a session's mode transitions (both sites' ``event`` streams) and
  the follower's ``feedback`` (1 kHz: mode, epoch and measured position every tick) and waits on
  conditions over them (a condition variable, never a sleep).
* :class:`ToolProcess`: ``telecath router`` or ``telecath record`` as a child, ready when it says so.
* :func:`wait_status`: poll a site's typed status until a predicate holds (bounded).
* :func:`stopped`: SIGSTOP a process for a while, SIGCONT it even when the test fails.

Clocks: every site stamps its status, transitions and messages with its own ``time.monotonic()``;
on one machine that is the same CLOCK_MONOTONIC as the test's, so the test compares them directly.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import msgspec
import pytest

from follower_site.drives import FollowerDrives
from telecath.core.messages import Feedback, MasterCommand, Mode, Transition, decoder_for
from tests.conftest import REPO, site_status

WATCHDOG_S = 0.100  # the follower's default --watchdog
HOLD_SLACK_S = 0.050  # the spec: HOLD within the watchdog plus this
LOST_AFTER_S = 0.25  # the master's FOLLOWER_LOST timeout (master_site.core.MasterCoreConfig.lost_after_s)
_DRIVES = FollowerDrives()
# one encoder count (the handler's stepper microstep for T, its N20 encoders for R and B)
ENCODER_COUNT = (_DRIVES.handler_T.resolution, _DRIVES.handler_R.resolution, _DRIVES.handler_B.resolution)
STILL_IN_HOLD = (0.05, 0.05, 0.05)  # "does not move in HOLD": mm, deg, deg
POLL_S = 0.01  # between status queries: each one costs the site a JSON encode on its Zenoh thread


def _fifo_permitted() -> bool:
    """Whether this process may put a thread on SCHED_FIFO (root or CAP_SYS_NICE); probed on a
    throwaway thread, so nothing here changes."""
    permitted: list[bool] = []

    def probe() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
            permitted.append(True)
        except (AttributeError, OSError):
            permitted.append(False)

    thread = threading.Thread(target=probe)
    thread.start()
    thread.join()
    return permitted[0]


# The spec's HOLD bound (watchdog + 50 ms) belongs to a follower the scheduler runs on time, as the
# shipped units run it (deploy/README.md); at normal priority a busy 2-core box delays a tick by
# tens of ms now and then (measured: HOLD 158 ms after a cut beside two busy loops).
REALTIME_SITE = ("--rt-priority", "20") if _fifo_permitted() else ()
REALTIME_FOLLOWER = REALTIME_SITE


def stopping_distance() -> tuple[float, float, float]:
    """How far the follower may travel after a HOLD that catches it moving, per DOF (mm, deg, deg).

    The handler trails its reference by about ``speed · tau`` (its drives' velocity lag) and the
    sequencer's HOLD brakes the reference at ``hold_decel_factor · max_accel``; at the highest speed
    the command gate lets through (``JointLimits.max_speed``) that is ``v·tau + v² / (2·a)``, plus
    a count of encoder hunting."""
    from follower_site.mechanism_device import MechanismConfig

    cfg = MechanismConfig.consistent()
    seq = cfg.sequencer_config()
    speeds, accels = seq.limits.max_speed.as_tuple(), seq.max_accel.as_tuple()
    taus = (_DRIVES.handler_T.tau_s, _DRIVES.handler_R.tau_s, _DRIVES.handler_B.tau_s)
    return tuple(v * tau + v * v / (2 * seq.hold_decel_factor * a) + count
                 for v, a, tau, count in zip(speeds, accels, taus, ENCODER_COUNT))


def wait_status(z, session: str, site: str, predicate: Callable, timeout_s: float, what: str):
    """Poll ``site``'s status until ``predicate(status)``; the status, or fail naming ``what``."""
    deadline = time.monotonic() + timeout_s
    status = None
    while time.monotonic() < deadline:
        status = site_status(z, session, site)
        if status is not None and predicate(status):
            return status
        time.sleep(POLL_S)  # a poll interval; the condition above is what the test waits on
    pytest.fail(f"{what} within {timeout_s:g} s; last {site} status: {status}")


@dataclass(frozen=True)
class FeedbackSample:
    t: float  # the follower's clock when it sent it (its tick)
    mode: str
    epoch: int
    session_id: str
    measured: tuple[float, float, float]


class Watch:
    """A session's transitions and follower feedback as they arrive (read-only, like any observer)."""

    def __init__(self, z, session: str, commands: bool = False):
        self.events: list[Transition] = []
        self.feedback: list[FeedbackSample] = []
        self.first_commands: dict[int, MasterCommand] = {}  # engage epoch -> first engaged command seen on it
        # (t_send, epoch, engaged, setpoint) of every master command (when ``commands``)
        self.commands: list[tuple[float, int, bool, tuple[float, float, float]]] = []
        self._cond = threading.Condition()
        ev, fb, cmd = decoder_for("event"), decoder_for("feedback"), decoder_for("command")

        def on_event(sample):
            try:
                event: Transition = ev.decode(sample.payload.to_bytes())
            except msgspec.DecodeError:  # a ValidationError too
                return
            with self._cond:
                self.events.append(event)
                self._cond.notify_all()

        def on_feedback(sample):
            try:
                f: Feedback = fb.decode(sample.payload.to_bytes())
            except msgspec.DecodeError:  # a ValidationError too
                return
            item = FeedbackSample(f.t_send, f.mode.value, f.engage_epoch, f.session_id, f.measured.as_tuple())
            with self._cond:
                self.feedback.append(item)
                self._cond.notify_all()

        def on_command(sample):
            try:
                c: MasterCommand = cmd.decode(sample.payload.to_bytes())
            except msgspec.DecodeError:  # a ValidationError too
                return
            with self._cond:
                self.commands.append((c.t_send, c.engage_epoch, c.engaged, c.setpoint.as_tuple()))
                if c.engaged and c.engage_epoch not in self.first_commands:
                    self.first_commands[c.engage_epoch] = c
                self._cond.notify_all()

        self._subs = [z.declare_subscriber(f"telecath/{session}/*/event", on_event),
                      z.declare_subscriber(f"telecath/{session}/follower/feedback", on_feedback)]
        if commands:
            self._subs.append(z.declare_subscriber(f"telecath/{session}/master/command", on_command))

    def close(self) -> None:
        for sub in self._subs:
            with contextlib.suppress(Exception):
                sub.undeclare()
        self._subs = []

    def wait(self, predicate: Callable[[], object], timeout_s: float, what: str):
        """Wait until ``predicate()`` (called under the lock) returns something truthy; return it."""
        with self._cond:
            result = self._cond.wait_for(predicate, timeout_s)
        if not result:
            pytest.fail(f"{what} within {timeout_s:g} s; transitions seen: {self.describe()}")
        return result

    def event(self, site: str, to_mode: str, after: float = float("-inf"), epoch_above: int | None = None,
              timeout_s: float = 5.0, what: str = "") -> Transition:
        """The first transition of ``site`` into ``to_mode`` at or after ``after`` (site clock)."""
        def find():
            for e in self.events:
                if e.site == site and e.to_mode == to_mode and e.t >= after and (
                        epoch_above is None or e.engage_epoch > epoch_above):
                    return e
            return None
        return self.wait(find, timeout_s, what or f"{site} -> {to_mode}")

    def transitions(self, site: str, after: float = float("-inf"), before: float = float("inf")) -> list[Transition]:
        with self._cond:
            return sorted((e for e in self.events if e.site == site and after <= e.t <= before), key=lambda e: e.seq)

    def samples(self, after: float = float("-inf"), before: float = float("inf")) -> list[FeedbackSample]:
        with self._cond:
            return [s for s in self.feedback if after <= s.t <= before]

    def forget_feedback(self) -> None:
        with self._cond:
            self.feedback.clear()
            self.commands.clear()

    def command_at(self, t: float):
        """The master's first command sent at or after ``t`` (its clock): (t_send, epoch, engaged, setpoint)."""
        with self._cond:
            return next((c for c in self.commands if c[0] >= t), None)

    def first_of_engage(self, engaged: Transition, with_command: bool = True):
        """(the first feedback sample of the engage ``engaged``, the first command of its epoch or None)."""
        sample = self.wait(lambda: next((s for s in self.feedback if s.t >= engaged.t), None), 2.0,
                           "feedback of the new engage")
        if not with_command:
            return sample, self.first_commands.get(engaged.engage_epoch)
        return sample, self.wait(lambda: self.first_commands.get(engaged.engage_epoch), 2.0,
                                 "the first command of the new epoch")

    def describe(self) -> str:
        return "; ".join(f"{e.site} {e.from_mode}->{e.to_mode} ({e.reason}, epoch {e.engage_epoch}) at {e.t:.3f}"
                         for e in sorted(self.events, key=lambda e: (e.t, e.site)))


def wait_moving(watch: Watch, travel_mm: float = 1.0, timeout_s: float = 10.0) -> FeedbackSample:
    """Wait until the follower, ENGAGED, has translated ``travel_mm`` since its first ENGAGED feedback the
    watch saw (the sweep operator is then moving every DOF): a fault then catches it in motion."""
    def moved():
        engaged = [s for s in watch.feedback if s.mode == Mode.ENGAGED.value]
        if engaged and abs(engaged[-1].measured[0] - engaged[0].measured[0]) >= travel_mm:
            return engaged[-1]
        return None
    return watch.wait(moved, timeout_s, f"the follower translating {travel_mm:g} mm")


def max_move(samples: list[FeedbackSample], origin: tuple[float, float, float]) -> tuple[float, float, float]:
    """The largest |measured - origin| per DOF over ``samples``."""
    moved = [0.0, 0.0, 0.0]
    for s in samples:
        for i in range(3):
            moved[i] = max(moved[i], abs(s.measured[i] - origin[i]))
    return tuple(moved)


def within(a, b, tolerance) -> bool:
    return all(abs(x - y) <= tol * 1.001 + 1e-9 for x, y, tol in zip(a, b, tolerance))


class ToolProcess:
    """``telecath router|record ARGS`` as a child; ready once it prints ``ready_text`` on stderr."""

    def __init__(self, *args: str, ready_text: str):
        self.args = args
        self.proc = subprocess.Popen([sys.executable, "-m", "telecath.cli", *args], stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True, cwd=REPO,
                                     env=dict(os.environ, PYTHONUNBUFFERED="1"))
        self.stderr: list[str] = []
        self._ready = threading.Event()
        self._ready_text = ready_text
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()
        self._out = threading.Thread(target=self.proc.stdout.read, daemon=True)  # never let a pipe fill
        self._out.start()

    def _read(self) -> None:
        for line in self.proc.stderr:
            self.stderr.append(line)
            if self._ready_text in line:
                self._ready.set()
        self._ready.set()

    @property
    def pid(self) -> int:
        return self.proc.pid

    def wait_ready(self, timeout: float = 20.0) -> None:
        assert self._ready.wait(timeout), f"{self.args[0]} did not become ready"
        assert self.proc.poll() is None, f"{self.args[0]} exited: {''.join(self.stderr)}"

    def stop(self) -> int | None:
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.proc.pid, signal.SIGCONT)  # a stopped process cannot act on SIGTERM
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        self._thread.join(timeout=5)
        return self.proc.returncode

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)


def router(endpoint: str) -> ToolProcess:
    return ToolProcess("router", "--listen", endpoint, ready_text="listening on")


def recorder(session: str, endpoint: str, out: Path) -> ToolProcess:
    return ToolProcess("record", "--session", session, "--connect", endpoint, "--out", str(out), "--force",
                       ready_text="recording telecath/")


def sigstop(pid: int) -> float:
    """SIGSTOP ``pid``; the time just before the signal (the test's clock = the sites' clock)."""
    t = time.monotonic()
    os.kill(pid, signal.SIGSTOP)
    return t


def sigcont(pid: int) -> float:
    t = time.monotonic()
    with contextlib.suppress(ProcessLookupError):
        os.kill(pid, signal.SIGCONT)
    return t


@contextlib.contextmanager
def resumed_on_exit(pid: int):
    """SIGCONT ``pid`` when the block leaves, however it leaves (a stopped child would hang the cleanup)."""
    try:
        yield
    finally:
        sigcont(pid)
