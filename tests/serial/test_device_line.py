"""``telecath board-emulator --port DEV`` on an existing serial device: the emulated board at one end of a
null-modem cable, the shipped driver at the other. The cable is two pseudo-terminals joined by a relay
thread (what ``socat pty,raw pty,raw`` or two USB-serial adapters and a crossed cable do): the board
serves on one pty's path, the driver opens the other's."""

from __future__ import annotations

import json
import os
import select
import subprocess
import sys
import threading
import time
import tty

import pytest

from master_site.board_emulator import MasterBoard
from master_site.serial_device import EXPECTED_COUNT_SIZE, device_from_spec
from telecath.core.errors import UserError
from telecath.core.joints import Joints
from tests.conftest import REPO
from tests.serial._support import wait_until
from tests.serial.test_master_driver import HandHeldHandle
from transport.serial.messages import BoardKind, MasterState, MasterTorque, encode_message
from transport.serial.port import PortSpec, SerialLink
from transport.serial.pty_board import BoardRuntime, DeviceLine, PtyLine, line_for


class NullModemCable:
    """Two ptys whose master sides a thread cross-connects: ``board_end`` and ``host_end`` are paths."""

    def __init__(self):
        self._fds = []
        ends = []
        for _ in range(2):
            master, slave = os.openpty()
            tty.setraw(slave)
            self._fds += [master, slave]
            ends.append((master, os.ttyname(slave)))
        (self._a, self.board_end), (self._b, self.host_end) = ends
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._relay, daemon=True)
        self._thread.start()

    def _relay(self) -> None:
        peer = {self._a: self._b, self._b: self._a}
        while not self._stop.is_set():
            readable, _, _ = select.select(list(peer), [], [], 0.05)
            for fd in readable:
                try:
                    os.write(peer[fd], os.read(fd, 4096))
                except OSError:  # an end with nobody on it: the bytes fall on the floor, as on a cable
                    pass

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        for fd in self._fds:
            os.close(fd)


@pytest.fixture
def cable():
    c = NullModemCable()
    yield c
    c.close()


def test_port_picks_a_new_pty_for_a_free_path_and_the_device_for_a_device(tmp_path, cable):
    assert type(line_for(None, new_pty=False)) is PtyLine
    assert type(line_for(str(tmp_path / "follower.tty"), new_pty=False)) is PtyLine
    os.symlink("/dev/pts/999999", tmp_path / "stale")  # left by a killed emulator
    assert type(line_for(str(tmp_path / "stale"), new_pty=False)) is PtyLine
    os.symlink(cable.board_end, tmp_path / "by-id")  # /dev/serial/by-id/... are symlinks to the device
    line = line_for(str(tmp_path / "by-id"), new_pty=False, baud=115200)
    assert isinstance(line, DeviceLine) and line.baud == 115200


def test_the_driver_reads_the_emulated_handle_across_the_cable_and_a_power_cycle(cable):
    hand = HandHeldHandle()
    board = MasterBoard(lambda: hand)
    events: list[str] = []
    runtime = BoardRuntime(board, DeviceLine(cable.board_end), on_event=lambda name, **_: events.append(name))
    stop = threading.Event()
    thread = threading.Thread(target=runtime.run, args=(stop,), daemon=True)
    thread.start()
    device = None
    try:
        assert wait_until(lambda: "ready" in events, 10.0)
        device = device_from_spec(f"serial:{cable.host_end}")
        step = lambda: device.update(time.monotonic())  # noqa: E731
        hand.q = Joints(12.0, 20.0, -5.0)
        assert wait_until(lambda: abs(device.measured_js().T_mm - 12.0) < EXPECTED_COUNT_SIZE[0], 10.0, step)
        assert abs(device.measured_js().R_deg - 20.0) <= EXPECTED_COUNT_SIZE[1]
        runtime.unplug(0.5)  # on a device: the board powers off, the line stays
        assert wait_until(lambda: "replugged" in events, 10.0, step)
        assert board.power_cycles == 1
        assert wait_until(lambda: device.link.connection >= 2, 20.0, step)  # the driver found it again
        assert wait_until(lambda: device.link_status(time.monotonic()).state_age_ms is not None, 5.0, step)
        assert abs(device.measured_js().T_mm - 12.0) < EXPECTED_COUNT_SIZE[0]
    finally:
        if device is not None:
            device.close()
        stop.set()
        thread.join(timeout=10)


def test_board_emulator_cli_serves_on_an_existing_pty_path(cable):
    proc = subprocess.Popen([sys.executable, "-m", "telecath.cli", "board-emulator", "--board", "master",
                             "--port", cable.board_end, "--duration", "60"], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    device = None
    try:
        ready = json.loads(proc.stdout.readline())
        assert ready == {"event": "ready", "board": "master", "path": cable.board_end, "port": cable.board_end}
        device = device_from_spec(f"serial:{cable.host_end}")
        assert wait_until(lambda: device.link_status(time.monotonic()).state_age_ms is not None, 10.0,
                          lambda: device.update(time.monotonic()))
    finally:
        if device is not None:
            device.close()
        proc.terminate()
        proc.wait(timeout=20)


@pytest.mark.parametrize("make, flags, message", [
    (lambda p: p.write_text("x"), [], "exists and is not a serial device or pty"),
    (lambda p: None, ["--port", "/dev/null"], "--port /dev/null: not a serial device or pty"),
    (lambda p: None, ["--pty", "--port", "/dev/null"], "--port /dev/null: is a device; --pty makes a new"),
    (lambda p: None, ["--port", "/dev/null", "--baud", "fast"], "--baud: expected a positive whole number"),
    (lambda p: None, ["--rt-priority", "0"], "--rt-priority: must be 1-99"),
])
def test_board_emulator_port_mistakes_are_one_line(tmp_path, make, flags, message):
    path = tmp_path / "file"
    make(path)
    done = subprocess.run([sys.executable, "-m", "telecath.cli", "board-emulator", "--board", "master",
                           *(flags or ["--port", str(path)]), "--duration", "1"], cwd=REPO, capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 2 and message in done.stderr, done.stderr
    assert len(done.stderr.strip().splitlines()) == 1


def test_board_emulator_runs_its_board_loop_at_a_real_time_priority():
    done = subprocess.run([sys.executable, "-m", "telecath.cli", "board-emulator", "--board", "master",
                           "--rt-priority", "1", "--duration", "0.3"], cwd=REPO, capture_output=True, text=True,
                          timeout=60)
    if "not permitted" in done.stderr:
        pytest.skip("SCHED_FIFO is not permitted here (needs root, CAP_SYS_NICE or LimitRTPRIO)")
    assert done.returncode == 0, done.stderr
    stopped = json.loads(done.stdout.strip().splitlines()[-1])
    assert stopped["event"] == "stopped" and stopped["frames_tx"] > 100  # it ticked: 0.3 s at 1 kHz


def test_a_device_in_use_by_another_emulator_is_busy(cable):
    first = DeviceLine(cable.board_end)
    first.open()
    try:
        with pytest.raises(UserError, match=f"--port {cable.board_end}: busy"):
            DeviceLine(cable.board_end).open()
    finally:
        first.close()


def test_a_board_clock_that_restarts_is_a_reconnection_and_one_that_wraps_is_not():

    link = SerialLink(PortSpec("/nonexistent/telecath-clock"), BoardKind.MASTER, "--master-device", MasterState)
    try:
        link.connected = True  # as after a handshake

        def state(seq: int, board_time_us: int, t: float) -> None:
            link.ingest(encode_message(MasterState(board_time_us=board_time_us, applied_seq=0, counts=(0, 0, 0),
                                                   buttons=1), seq), t)

        wrap = 1 << 32
        state(1, wrap - 500, 100.0)
        state(2, 500, 100.001)  # 1 ms later across the wrap
        state(3, 1500, 100.5)  # a late arrival (host stall): the board's clock is behind the host's, not backwards
        assert link.connected and link.counts["disconnects"] == 0
        state(4, 200, 100.6)  # backwards: a restart
        assert not link.connected and link.latest() is None and link.counts["disconnects"] == 1
        link.connected = True
        state(5, 2_400_000_000, 101.0)  # a baseline 40 min into the board's life
        state(6, 1000, 101.001)  # restarted: modulo 2^32 it looks 31 min ahead, but only 1 ms passed here
        assert not link.connected and link.counts["disconnects"] == 2
    finally:
        link.close()


class RecordingBoard:
    """A board model that records the board time it handled each message at."""

    kind = BoardKind.MASTER
    rate_hz = 1000.0

    def __init__(self):
        self.handled: list[tuple[int, float]] = []

    def handle(self, message, seq, now):
        self.handled.append((seq, now))
        return []

    def tick(self, now):
        return MasterState(board_time_us=int(now * 1e6), applied_seq=0, counts=(0, 0, 0), buttons=0)

    def host_connected(self, now):
        pass

    def reset(self):
        pass


class QueueLine(PtyLine):
    """A line whose host side is a byte queue the test fills (no pty)."""

    def __init__(self):
        super().__init__(None)
        self.pending = b""

    def read(self) -> bytes:
        chunk, self.pending = self.pending[:4096], self.pending[4096:]
        return chunk

    def write(self, data: bytes) -> None:
        pass


def test_a_backlog_after_the_emulators_own_stall_is_handled_across_the_gap_not_all_at_its_end():
    """A real board applies each setpoint as it arrives. When the emulator's process was not scheduled
    for 100 ms, the 100 setpoints the host wrote meanwhile are read at once; handled all at the end,
    the board ran the gap on stale targets and then jumped (the feeder's drives, stepped apart by
    the jump, reported desync:translation right after each stall of the emulator: 0.63 mm of shaft
    strain after a 100 ms stall of a 20 mm/s ramp, 0.35 mm with the backlog spread)."""
    clock = [10.0]
    model, line = RecordingBoard(), QueueLine()
    runtime = BoardRuntime(model, line, clock=lambda: clock[0])
    frame = lambda seq: encode_message(MasterTorque(duty=(0, 0, 0)), seq)  # noqa: E731
    line.pending = frame(1)
    runtime._receive()  # a normal turn: handled now
    clock[0] += 0.100  # the emulator's process was descheduled for 100 ms
    line.pending = b"".join(frame(seq) for seq in range(2, 102))
    runtime._receive()
    times = [t for _, t in model.handled]
    assert [s for s, _ in model.handled] == list(range(1, 102))
    backlog = times[1:]
    assert backlog[-1] == pytest.approx(0.100) and backlog[0] == pytest.approx(0.001)
    assert all(b > a for a, b in zip(backlog, backlog[1:]))
    clock[0] += 0.001
    line.pending = frame(102) + frame(103)  # two frames in one ms: no backlog, both now
    runtime._receive()
    assert [t for _, t in model.handled[-2:]] == [pytest.approx(0.101)] * 2
