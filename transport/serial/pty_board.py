"""A board emulator's side of the line: a pseudo-terminal or an existing serial device, the
protocol's framing, a fixed-rate board loop and faults on demand (bit errors, lost bytes, a stall,
an unplug).

The board model (``follower_site.board_emulator``, ``master_site.board_emulator``) answers
messages and produces its state each tick; this module only moves bytes. On a new pty
(:class:`PtyLine`) the host opens the pty's slave path (or the stable ``link`` symlink to it) with
the same driver it uses for a real board; an unplug closes the pty (the host's reads fail with EIO,
as with a USB board pulled out), power-cycles the board model, and after the outage opens a new pty
behind the same link path. On an existing device (:class:`DeviceLine`: a USB-serial adapter or a
null-modem cable to the host's machine, or one end of a pty pair such as socat's) the host is at the
cable's other end; an unplug cannot pull that cable, so the board powers off: silent, input dropped,
and it comes back un-homed.
"""

from __future__ import annotations

import errno
import os
import re
import select
import stat
import threading
import time
import tty
from dataclasses import dataclass
from typing import Callable, Protocol

import numpy as np
import serial

from telecath.core.errors import UserError
from telecath.core.units import parse_duration
from transport.serial.port import DEFAULT_BAUD
from transport.serial.framing import FrameDecoder
from transport.serial.messages import BoardKind, Error, ErrorCode, Message, MessageError, decode_message, encode_message

DEFAULT_UNPLUG_AT_S = 5.0
LATE_TICK_S = (0.005, 0.020, 0.100)  # tick gaps counted over each of these (the emulator's own stalls)
STALLS_KEPT = 20
RX_READS_PER_TURN = 16  # 4 KiB each: a backlog of 64 KiB (1.3 s of setpoints) read in one turn
BACKLOG_GAP_TICKS = 3  # frames read after a longer gap than this were a backlog (this process stalled)
_FRAME_ERROR_CODES = {"crc": ErrorCode.BAD_CRC, "cobs": ErrorCode.BAD_FRAME, "short": ErrorCode.BAD_FRAME,
                      "oversize": ErrorCode.BAD_FRAME, "version": ErrorCode.BAD_VERSION}
_MESSAGE_ERROR_CODES = {"unknown_type": ErrorCode.UNKNOWN_TYPE, "bad_length": ErrorCode.BAD_LENGTH}
_SPELL = re.compile(r"^(?P<length>[^@]+)(@(?P<at>.+))?$")


class BoardModel(Protocol):
    """What the line runtime needs of an emulated board."""

    kind: BoardKind
    rate_hz: float

    def handle(self, message: Message, seq: int, now: float) -> list[Message]:
        """Apply one message from the host (board clock ``now``, s); the replies to send."""

    def tick(self, now: float) -> Message:
        """Advance to ``now`` and return the state to send."""

    def host_connected(self, now: float) -> None:
        """The first frame from a host since power-on arrived."""

    def reset(self) -> None:
        """Power cycle: the board restarts (un-homed, encoders at zero); the plant stays where it is."""


@dataclass(frozen=True)
class Spell:
    """A fault lasting ``length_s`` that starts ``at_s`` after the host's first frame."""

    length_s: float
    at_s: float

    @classmethod
    def parse(cls, text: str, flag: str, default_at_s: float = DEFAULT_UNPLUG_AT_S) -> "Spell":
        match = _SPELL.match(text.strip())
        if not match:
            raise UserError(f"{flag}: expected DURATION[@TIME], e.g. 200ms@5s, got {text!r}")
        length = parse_duration(match.group("length"), flag)
        at = parse_duration(match.group("at"), flag) if match.group("at") else default_at_s
        if length <= 0:
            raise UserError(f"{flag}: the duration must be > 0, got {text!r}")
        return cls(length, at)


@dataclass(frozen=True)
class LineFaults:
    """Faults on the line, both directions: bit error rate (per bit), byte loss (per byte)."""

    corrupt: float = 0.0
    drop_bytes: float = 0.0
    stall: Spell | None = None  # the board freezes: reads and sends nothing
    unplug: Spell | None = None  # the port vanishes and the board loses power
    seed: int = 0

    def __post_init__(self):
        for name in ("corrupt", "drop_bytes"):
            value = getattr(self, name)
            if not 0.0 <= value < 1.0:
                raise UserError(f"--{name.replace('_', '-')}: a probability in [0, 1), got {value!r}")


class LineImpairment:
    """Bit flips and lost bytes, seeded; counts what it did."""

    def __init__(self, faults: LineFaults, stream: int):
        self.faults = faults
        self._rng = np.random.default_rng([faults.seed, stream])
        self.flipped_bits = 0
        self.dropped_bytes = 0

    def apply(self, data: bytes) -> bytes:
        f = self.faults
        if not data or (f.corrupt == 0.0 and f.drop_bytes == 0.0):
            return data
        buf = np.frombuffer(data, dtype=np.uint8).copy()
        if f.corrupt > 0.0:
            flips = self._rng.random(buf.size * 8) < f.corrupt
            if flips.any():
                self.flipped_bits += int(flips.sum())
                buf ^= np.packbits(flips, bitorder="little")
        if f.drop_bytes > 0.0:
            keep = self._rng.random(buf.size) >= f.drop_bytes
            self.dropped_bytes += int(buf.size - keep.sum())
            buf = buf[keep]
        return buf.tobytes()


class PtyLine:
    """A pseudo-terminal in raw mode: the board holds the master side; ``path`` is the slave a host
    opens, ``link`` (optional) a symlink to it that survives an unplug."""

    def __init__(self, link: str | None = None):
        self.link = link
        self.master: int | None = None
        self._slave: int | None = None
        self.path = ""
        self.tx_overflow_bytes = 0  # nobody reading: the pty's buffer was full

    def open(self) -> str:
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no line editing, no CR/LF translation: binary frames
        os.set_blocking(master, False)
        self.master, self._slave = master, slave  # the board keeps the slave open: no hang-up between hosts
        self.path = os.ttyname(slave)
        if self.link:
            tmp = f"{self.link}.tmp{os.getpid()}"
            if os.path.lexists(tmp):
                os.unlink(tmp)
            os.symlink(self.path, tmp)
            os.replace(tmp, self.link)
        return self.path

    def close(self) -> None:
        if self.link and os.path.islink(self.link):
            os.unlink(self.link)
        for fd in (self.master, self._slave):
            if fd is not None:
                os.close(fd)
        self.master = self._slave = None

    def unplug(self) -> None:
        """The cable is pulled: the pty goes (the host's reads fail with EIO)."""
        self.close()

    def replug(self) -> str:
        """Plugged in again: a new pty behind the same link; its path."""
        return self.open()

    def read(self) -> bytes:
        try:
            return os.read(self.master, 4096)
        except BlockingIOError:
            return b""
        except OSError as exc:
            if exc.errno == errno.EIO:
                return b""
            raise

    def write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            try:
                n = os.write(self.master, view)
            except BlockingIOError:
                self.tx_overflow_bytes += len(view)
                return
            view = view[n:]


class DeviceLine(PtyLine):
    """An existing serial device or pty slave at ``path``, opened with pyserial (raw, 8N1, no flow
    control, ``baud``; exclusive, so two emulators cannot share it); ``master`` is its descriptor."""

    def __init__(self, path: str, baud: int = DEFAULT_BAUD):
        super().__init__(link=None)
        self.device_path = path
        self.baud = baud
        self._serial = None

    def open(self) -> str:
        try:
            self._serial = serial.Serial(self.device_path, self.baud, timeout=0, write_timeout=0, exclusive=True)
        except (serial.SerialException, OSError) as exc:
            raise UserError(f"--port {self.device_path}: {_device_problem(exc)}") from None
        self.master = self._serial.fileno()
        os.set_blocking(self.master, False)
        self._serial.reset_input_buffer()
        self.path = self.device_path
        return self.path

    def close(self) -> None:
        if self._serial is not None:
            self._serial.close()
        self._serial = None
        self.master = None

    def read(self) -> bytes:
        try:
            return os.read(self.master, 4096)
        except BlockingIOError:
            return b""
        except OSError as exc:  # EIO: a USB adapter pulled out, or the other end of a pty pair gone
            raise UserError(f"--port {self.device_path}: the device went away ({exc.strerror})") from None

    def unplug(self) -> None:
        """The board powers off; the device stays open (closing one end of a pty pair would end it)."""

    def replug(self) -> str:
        """Powered on again: what arrived while it was off was never received."""
        self._serial.reset_input_buffer()
        return self.path


def _device_problem(exc: Exception) -> str:
    text = str(exc)
    if "Inappropriate ioctl" in text or getattr(exc, "errno", None) == errno.ENOTTY:
        return "not a serial device or pty (it accepts no terminal settings)"
    if "lock" in text or "busy" in text.lower():
        return "busy: another process has it open"
    if "Permission denied" in text or getattr(exc, "errno", None) == errno.EACCES:
        return "permission denied (the dialout group, or a udev rule)"
    return text.splitlines()[0] if text else type(exc).__name__


def line_for(port: str | None, new_pty: bool, baud: int = DEFAULT_BAUD) -> PtyLine:
    """Where the emulated board talks, from ``--port`` and ``--pty``:

    - no ``--port``: a new pty (its /dev/pts path is printed);
    - ``--port PATH`` naming nothing (or a dangling symlink, left by a killed emulator): a new pty
      with a symlink at PATH;
    - ``--port DEV`` naming a character device (through symlinks: /dev/serial/by-id/...): that device;
    - anything else is a one-line error."""
    if port is None:
        return PtyLine(None)
    if not os.path.exists(port):  # nothing there, or a dangling link: ours to make
        if os.path.lexists(port) and not os.path.islink(port):
            raise UserError(f"--port {port}: exists and is not a device")
        return PtyLine(port)
    if not stat.S_ISCHR(os.stat(port).st_mode):
        raise UserError(f"--port {port}: exists and is not a serial device or pty (give a device, or a path "
                        "that does not exist for a new pseudo-terminal linked there)")
    if new_pty:
        raise UserError(f"--port {port}: is a device; --pty makes a new pseudo-terminal, linked at a path that "
                        "does not exist yet (leave out --pty to serve on the device)")
    return DeviceLine(port, baud)


class BoardRuntime:
    """The board loop: read and answer frames, tick the model at its rate, inject faults.

    ``on_event(name, **fields)`` hears ready, unplugged, replugged, stalled, resumed."""

    def __init__(self, model: BoardModel, line: PtyLine, faults: LineFaults = LineFaults(),
                 on_event: Callable[..., None] | None = None, clock=time.monotonic):
        self.model, self.line, self.faults = model, line, faults
        self.on_event = on_event or (lambda name, **fields: None)
        self.clock = clock
        self.rx_faults, self.tx_faults = LineImpairment(faults, 1), LineImpairment(faults, 2)
        self.decoder = FrameDecoder()
        self._seq = 0
        self._t0 = clock()
        self._host_since: float | None = None  # board time of the host's first frame since power-on
        self._host_first: float | None = None  # the first ever (fault schedules count from it)
        self.frames_rx = self.frames_tx = 0
        self.errors_sent = 0
        self._stall_done = self._unplug_done = False
        self._unplug_request: float | None = None
        self._stall_request: float | None = None
        self.late_ticks = dict.fromkeys(LATE_TICK_S, 0)  # gap threshold (s) -> ticks that came later than it
        self.max_tick_gap_s = 0.0
        self.stalls: list[tuple[float, float]] = []  # (board time, gap s) of the longest tick gaps over 20 ms
        self._last_tick: float | None = None
        self._rx_until: float | None = None  # board time up to which the host's frames were handled

    def board_time(self) -> float:
        return self.clock() - self._t0

    def unplug(self, length_s: float) -> None:
        """Unplug now for ``length_s`` (from another thread: the loop does it at its next turn)."""
        self._unplug_request = length_s

    def stall(self, length_s: float) -> None:
        """Freeze the board now for ``length_s`` (from another thread, like :meth:`unplug`)."""
        self._stall_request = length_s

    def run(self, stop: threading.Event, duration_s: float | None = None) -> None:
        path = self.line.open()
        self.on_event("ready", board=self.model.kind.name.lower(), path=path, port=self.line.link or path)
        period = 1.0 / self.model.rate_hz
        next_tick = self.clock()
        end = None if duration_s is None else self.clock() + duration_s
        try:
            while not stop.is_set() and (end is None or self.clock() < end):
                self._scheduled_faults(stop)
                self._receive()
                now = self.clock()
                if now >= next_tick:
                    if now - next_tick > 20 * period:  # far behind (a stall): no burst of catch-up ticks
                        next_tick = now
                    self._count_gap(now)
                    # at its scheduled time, as a board's timer interrupt ticks: the model's fixed-step
                    # grid stays on the schedule (a woken-late tick would repeat or skip a step)
                    self._send(self.model.tick(max(next_tick - self._t0, 0.0)))
                    next_tick += period
                wait = next_tick - self.clock()
                if wait > 0:
                    select.select([self.line.master], [], [], wait)
        finally:
            self.line.close()

    def _count_gap(self, now: float) -> None:
        """The emulator process's own lateness: a real board's tick never waits for a scheduler."""
        last, self._last_tick = self._last_tick, now
        if last is None:
            return
        gap = now - last
        self.max_tick_gap_s = max(self.max_tick_gap_s, gap)
        for threshold in LATE_TICK_S:
            if gap > threshold:
                self.late_ticks[threshold] += 1
        if gap > LATE_TICK_S[1]:
            self.stalls.append((round(now - self._t0, 3), round(gap, 4)))
            if len(self.stalls) > STALLS_KEPT:
                self.stalls.remove(min(self.stalls, key=lambda s: s[1]))

    def timing(self) -> dict:
        """The tick gaps: the longest, how many exceeded 5/20/100 ms, and the longest ones with their board time."""
        return {"max_tick_gap_ms": round(self.max_tick_gap_s * 1e3, 2),
                "ticks_later_than_ms": {f"{t * 1e3:g}": n for t, n in self.late_ticks.items()},
                "longest_gaps": [{"board_t_s": t, "gap_ms": round(g * 1e3, 1)} for t, g in sorted(self.stalls)]}

    # ------------------------------------------------------------------ bytes in and out
    def _read_all(self) -> bytes:
        """What the host wrote since the last turn (a backlog after a stall of this process, too)."""
        chunks = []
        for _ in range(RX_READS_PER_TURN):
            chunk = self.line.read()
            if not chunk:
                break
            chunks.append(chunk)
        return b"".join(chunks)

    def _arrival_times(self, n: int, now: float) -> list[float]:
        """Board times to handle ``n`` frames read at ``now`` at. A real board handles each frame as it
        arrives; a backlog means this process was not scheduled since the last turn, so its frames are
        spread evenly over that gap, each after its share of the simulated time (else the board would
        run the whole gap on stale targets and then jump to the newest: the feeder's drives, stepped
        apart, report a desync that a real board never has)."""
        since, self._rx_until = self._rx_until, now
        if since is None or n < 2 or now - since <= BACKLOG_GAP_TICKS / self.model.rate_hz:
            return [now] * n
        return [since + (now - since) * (i + 1) / n for i in range(n)]

    def _receive(self) -> None:
        data = self.rx_faults.apply(self._read_all())
        now = self.board_time()
        if not data:
            self._rx_until = now
            return
        before = dict(self.decoder.errors)
        frames = self.decoder.feed(data)
        for reason, n in self.decoder.errors.items():
            for _ in range(n - before[reason]):
                self._send(Error(request_seq=0, code=_FRAME_ERROR_CODES[reason]))
        for frame, now in zip(frames, self._arrival_times(len(frames), now)):
            self.frames_rx += 1
            if self._host_since is None:
                self._host_since = now
                self._host_first = self._host_first if self._host_first is not None else self.clock()
                self.model.host_connected(now)
            try:
                message = decode_message(frame)
            except MessageError as exc:
                self._send(Error(request_seq=frame.seq, code=_MESSAGE_ERROR_CODES[exc.reason],
                                 offending_type=frame.type))
                continue
            for reply in self.model.handle(message, frame.seq, now):
                self._send(reply)

    def _send(self, message: Message) -> None:
        self._seq = (self._seq + 1) & 0xFFFF
        self.frames_tx += 1
        self.errors_sent += isinstance(message, Error)
        self.line.write(self.tx_faults.apply(encode_message(message, self._seq)))

    # ------------------------------------------------------------------ stall and unplug
    def _scheduled_faults(self, stop: threading.Event) -> None:
        f = self.faults
        if self._stall_request is not None:
            length, self._stall_request = self._stall_request, None
            self._freeze(length, stop)
        if self._unplug_request is not None:
            length, self._unplug_request = self._unplug_request, None
            self._do_unplug(length, stop)
        if self._host_first is None:
            return
        since = self.clock() - self._host_first
        if f.stall is not None and not self._stall_done and since >= f.stall.at_s:
            self._stall_done = True
            self._freeze(f.stall.length_s, stop)
        if f.unplug is not None and not self._unplug_done and since >= f.unplug.at_s:
            self._unplug_done = True
            self._do_unplug(f.unplug.length_s, stop)

    def _freeze(self, length_s: float, stop: threading.Event) -> None:
        self.on_event("stalled", length_s=length_s)
        stop.wait(length_s)  # the board is frozen: neither reads nor sends
        self.on_event("resumed")
        self._last_tick = self._rx_until = None  # an ordered stall is not the emulator's own lateness

    def _do_unplug(self, length_s: float, stop: threading.Event) -> None:
        self.line.unplug()
        self.model.reset()
        self._seq = 0  # a restarted board numbers its frames from the start
        self._host_since = None
        self.decoder = FrameDecoder()
        self.on_event("unplugged", length_s=length_s)
        stop.wait(length_s)
        self._last_tick = self._rx_until = None  # the outage is no tick gap, nor a backlog
        self._t0 = self.clock()  # power-on again: the board clock restarts
        path = self.line.replug()
        self.on_event("replugged", path=path, port=self.line.link or path)


__all__ = ["BoardModel", "BoardRuntime", "DeviceLine", "LineFaults", "LineImpairment", "PtyLine", "Spell", "line_for"]
