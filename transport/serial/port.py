"""A site's serial link to its board over pyserial: a reader thread, the stream decoder, the
newest state, a bounded queue of responses, reconnection, and counters.

The reader thread owns the port. It decodes frames as they arrive (the decoder resynchronizes at
the next delimiter after garbage or a lost byte), keeps the newest state message with its arrival
time, and queues responses (at most ``RESPONSES_KEPT``; the oldest go first and are counted). A
read or write error (EIO when a USB board is unplugged, the port closed) closes the port; the
thread then tries to reopen the same path every ``REOPEN_INTERVAL_S``. Each (re)open sends a
delimiter and a Ping: the link is ``connected`` only once the board has answered with the right
board kind, and ``connection`` counts those handshakes (a driver notices a reconnection by it).
A board that restarts behind a port that stays open (a UART cable or a USB bridge chip that stays
powered: a watchdog or brown-out reset) is noticed by its clock: a state whose board clock went
backwards, or leapt further ahead than the host's time since the last state, is a power cycle; the
link drops to not connected (a disconnect) and handshakes again, as after an unplug.
"""

from __future__ import annotations

import errno
import os
import re
import threading
import time
from collections import deque
from dataclasses import dataclass

import serial

from telecath.core.errors import UserError
from telecath.core.status import SerialLinkStatus
from telecath.core.units import parse_duration
from transport.serial.framing import DELIMITER, FLAG_RESPONSE, FrameDecoder
from transport.serial.messages import (BoardKind, ErrorCode, Error, Message, MessageError, Ping, Pong, decode_message,
                                       encode_message)

DEFAULT_BAUD = 1_000_000  # docs/serial.md: the Mega's exact 1 Mbaud; USB CDC (the Due's native port) ignores it
DEFAULT_STATE_TIMEOUT_S = 0.1  # no state for this long: the link is stale (the follower's default watchdog)
RESPONSES_KEPT = 32
REOPEN_INTERVAL_S = 0.1
PING_INTERVAL_S = 0.25  # the handshake ping is repeated until answered
READ_TIMEOUT_S = 0.02
HANDSHAKE_TIMEOUT_S = 2.0
BOARD_CLOCK_WRAP_US = 1 << 32
BOARD_CLOCK_LEAP_S = 10.0  # a board clock ahead of the host's elapsed time by more than this: it restarted
_SPEC = re.compile(r"^serial:(?P<path>[^,]+)(?P<options>(,[a-z_]+=[^,]*)*)$")


@dataclass(frozen=True)
class PortSpec:
    """Where the board is: ``serial:/dev/ttyACM0[,baud=N][,timeout=100ms]``."""

    path: str
    baud: int = DEFAULT_BAUD
    state_timeout_s: float = DEFAULT_STATE_TIMEOUT_S
    text: str = ""

    @classmethod
    def parse(cls, text: str, flag: str) -> "PortSpec":
        match = _SPEC.match(text.strip())
        if not match:
            raise UserError(f"{flag}: expected serial:PATH[,baud=N][,timeout=DURATION], got {text!r}")
        baud, timeout = DEFAULT_BAUD, DEFAULT_STATE_TIMEOUT_S
        for option in filter(None, match.group("options").split(",")):
            key, value = option.split("=", 1)
            if key == "baud":
                if not value.isdigit() or int(value) <= 0:
                    raise UserError(f"{flag}: baud must be a positive whole number, got {value!r}")
                baud = int(value)
            elif key == "timeout":
                timeout = parse_duration(value, f"{flag} timeout")
                if timeout <= 0:
                    raise UserError(f"{flag}: timeout must be > 0, got {value!r}")
            else:
                raise UserError(f"{flag}: unknown option {key!r} (known: baud, timeout)")
        return cls(match.group("path"), baud, timeout, text.strip())


class BoardTimeout(Exception):
    """A request the board did not answer in time (or the link went down meanwhile)."""


class BoardRefused(Exception):
    """The board answered a request with an Error report."""

    def __init__(self, error: Error):
        super().__init__(f"board refused: {ErrorCode(error.code).name if error.code in ErrorCode._value2member_map_ else error.code}"
                         f" (type 0x{error.offending_type:02x}, field {error.detail})")
        self.error = error


def open_port(spec: PortSpec, flag: str) -> serial.Serial:
    """The port opened exclusively, or a one-line UserError saying why not."""
    try:
        return serial.Serial(spec.path, spec.baud, timeout=READ_TIMEOUT_S, write_timeout=0.5, exclusive=True)
    except serial.SerialException as exc:
        raise UserError(f"{flag} {spec.text or spec.path}: {_why(exc, spec.path)}") from None
    except (OSError, ValueError) as exc:
        raise UserError(f"{flag} {spec.text or spec.path}: {exc}") from None


def _why(exc: serial.SerialException, path: str) -> str:
    code = exc.errno if isinstance(exc.errno, int) else None
    if code == errno.ENOENT or (code is None and not os.path.exists(path)):
        return "no such port (is the board plugged in? `ls /dev/ttyACM* /dev/ttyUSB*`)"
    if code in (errno.EBUSY, errno.EAGAIN, errno.EWOULDBLOCK) or "exclusively lock" in str(exc):
        return "the port is busy (another program has it open)"
    if code == errno.EACCES:
        return "permission denied (add yourself to the dialout group)"
    return str(exc)


class SerialLink:
    """The link to one board: ``send`` and ``request`` from any thread, ``latest`` from the loop."""

    def __init__(self, spec: PortSpec, board: BoardKind, flag: str, state_type: type[Message],
                 clock=time.monotonic, port: serial.Serial | None = None):
        self.spec, self.board, self.flag, self.state_type = spec, board, flag, state_type
        self.clock = clock
        self.decoder = FrameDecoder()
        self._write_lock = threading.Lock()
        self._cond = threading.Condition()
        self._port: serial.Serial | None = None
        self._seq = 0
        self._latest: tuple[Message, float] | None = None
        self._responses: deque[Message] = deque()
        self._closed = False
        self.connected = False
        self.connection = 0
        self.wrong_board: int | None = None
        self._nonce = 0
        self._ping_at = 0.0
        self._last_board_seq: int | None = None
        self._last_board_time: tuple[int, float] | None = None  # (board_time_us, host arrival time)
        self.counts: dict[str, int] = dict.fromkeys(
            ("frames_tx", "states", "lost_frames", "unknown_type", "bad_length", "responses_dropped", "write_errors",
             "writes_while_down", "disconnects", "reconnects", "stale"), 0)
        self.board_errors: dict[str, int] = {}
        self._stale = False
        self._thread = threading.Thread(target=self._run, name=f"serial:{spec.path}", daemon=True)
        if port is not None:
            self._attach(port)
        self._thread.start()

    # ------------------------------------------------------------------ opening
    @classmethod
    def open(cls, spec: PortSpec, board: BoardKind, flag: str, state_type: type[Message],
             timeout_s: float = HANDSHAKE_TIMEOUT_S) -> "SerialLink":
        """Open the port and wait for the board's answer; a missing, busy, silent or wrong board is a UserError."""
        link = cls(spec, board, flag, state_type, port=open_port(spec, flag))
        if not link.wait_connected(timeout_s):
            wrong = link.wrong_board
            link.close()
            if wrong is not None:
                kind = BoardKind(wrong).name.lower() if wrong in BoardKind._value2member_map_ else f"kind {wrong}"
                raise UserError(f"{flag} {spec.text}: the board there is a {kind} board, not a {board.name.lower()} board")
            raise UserError(f"{flag} {spec.text}: no answer from the board within {timeout_s:g} s (wrong port or baud "
                            f"rate, or not running the telecath firmware; docs/serial.md)")
        return link

    def _attach(self, port: serial.Serial) -> None:
        self._port = port
        self._last_board_seq = None
        self._last_board_time = None
        try:
            port.reset_input_buffer()
        except (serial.SerialException, OSError):
            pass
        self._write(DELIMITER)  # ends whatever half frame the board holds
        self._ping()

    def _ping(self) -> None:
        self._nonce = (self._nonce + 1) & 0xFFFFFFFF
        self._ping_at = self.clock()
        self.send(Ping(nonce=self._nonce), handshake=True)

    def wait_connected(self, timeout_s: float) -> bool:
        deadline = self.clock() + timeout_s
        with self._cond:
            while not self.connected and not self._closed:
                left = deadline - self.clock()
                if left <= 0:
                    return False
                self._cond.wait(left)
        return self.connected

    # ------------------------------------------------------------------ sending
    def send(self, message: Message, handshake: bool = False) -> int | None:
        """Write one frame; its seq, or None when the port is down (counted, never raised)."""
        if not (self.connected or handshake):
            self.counts["writes_while_down"] += 1
            return None
        with self._write_lock:
            self._seq = (self._seq + 1) & 0xFFFF
            seq = self._seq
            ok = self._write(encode_message(message, seq))
        return seq if ok else None

    def _write(self, data: bytes) -> bool:
        port = self._port
        if port is None:
            self.counts["writes_while_down"] += 1
            return False
        try:
            port.write(data)
            self.counts["frames_tx"] += data != DELIMITER
            return True
        except (serial.SerialException, OSError):
            self.counts["write_errors"] += 1
            self._lost(port)
            return False

    def request(self, message: Message, timeout_s: float = 0.5, retries: int = 0) -> Message:
        """Send and wait for the response that names this frame's seq (an Error raises BoardRefused).

        ``retries``: for a read that may be repeated (a configuration read-back, a ping), send it again
        this many times when no answer came in ``timeout_s``: on a noisy line a corrupted request or
        reply is lost. The answer to any of the attempts is taken (on a loaded host one may come just
        after its attempt's time ran out)."""
        asked: set[int] = set()
        for attempt in range(retries + 1):
            try:
                return self._request_once(message, timeout_s, asked)
            except BoardTimeout:
                if attempt == retries or self._closed:
                    if attempt:
                        raise BoardTimeout(f"{type(message).__name__}: no answer to {attempt + 1} tries of "
                                           f"{timeout_s:g} s each") from None
                    raise
        raise AssertionError("unreachable")

    def _request_once(self, message: Message, timeout_s: float, asked: set[int]) -> Message:
        with self._cond:
            seq = self.send(message)
            if seq is None:
                raise BoardTimeout(f"{type(message).__name__}: the port is down")
            asked.add(seq)
            deadline = self.clock() + timeout_s
            while True:
                for reply in self._responses:
                    if reply.request_seq in asked:
                        self._responses.remove(reply)
                        if isinstance(reply, Error):
                            raise BoardRefused(reply)
                        return reply
                left = deadline - self.clock()
                if left <= 0 or self._closed:
                    raise BoardTimeout(f"{type(message).__name__}: no answer within {timeout_s:g} s")
                self._cond.wait(left)

    # ------------------------------------------------------------------ receiving
    def latest(self) -> tuple[Message, float] | None:
        """The newest state message and when it arrived (this link's clock), or None before one."""
        return self._latest

    def wait_state(self, newer_than: float, timeout_s: float) -> tuple[Message, float] | None:
        """Wait for a state that arrived after ``newer_than``; None when none came in time."""
        deadline = self.clock() + timeout_s
        with self._cond:
            while self._latest is None or self._latest[1] <= newer_than:
                left = deadline - self.clock()
                if left <= 0 or self._closed:
                    return None
                self._cond.wait(left)
            return self._latest

    def healthy(self, now: float) -> bool:
        """Connected, with a state younger than the spec's timeout (a new stale spell is counted)."""
        latest = self._latest
        fresh = self.connected and latest is not None and now - latest[1] <= self.spec.state_timeout_s
        if not fresh and not self._stale and self.connected and latest is not None:
            self.counts["stale"] += 1
        self._stale = not fresh
        return fresh

    def ingest(self, data: bytes, t: float) -> None:
        """Bytes from the port: decode, count, keep the newest state, queue responses. Never raises."""
        for frame in self.decoder.feed(data):
            try:
                message = decode_message(frame)
            except MessageError as exc:
                self.counts[exc.reason] += 1
                continue
            self._count_seq(frame.seq)
            if isinstance(message, self.state_type):
                if self._board_restarted(message.board_time_us, t):
                    self._lost_board()
                    continue
                if self.connected:
                    self.counts["states"] += 1
                    with self._cond:
                        self._latest = (message, t)
                        self._cond.notify_all()
            elif isinstance(message, Pong) and not self.connected:
                self._on_pong(message)
            elif frame.flags & FLAG_RESPONSE or isinstance(message, Error):
                if isinstance(message, Error):
                    name = ErrorCode(message.code).name if message.code in ErrorCode._value2member_map_ else str(message.code)
                    self.board_errors[name] = self.board_errors.get(name, 0) + 1
                with self._cond:
                    if len(self._responses) >= RESPONSES_KEPT:
                        self._responses.popleft()
                        self.counts["responses_dropped"] += 1
                    self._responses.append(message)
                    self._cond.notify_all()

    def _board_restarted(self, board_time_us: int, t: float) -> bool:
        """Whether a state's board clock (µs, wraps at 2^32) says the board restarted since the last state."""
        last, self._last_board_time = self._last_board_time, (board_time_us, t)
        if last is None:
            return False
        ahead_us = (board_time_us - last[0]) % BOARD_CLOCK_WRAP_US
        if ahead_us >= BOARD_CLOCK_WRAP_US // 2:
            return True  # backwards
        return ahead_us > ((t - last[1]) + BOARD_CLOCK_LEAP_S) * 1e6

    def _lost_board(self) -> None:
        """The board restarted behind an open port: as after an unplug, no state until a new handshake."""
        with self._cond:
            if self.connected:
                self.counts["disconnects"] += 1
            self.connected = False
            self._latest = None
            self._last_board_time = None
            self._ping_at = 0.0  # handshake at once
            self._cond.notify_all()

    def _count_seq(self, seq: int) -> None:
        last = self._last_board_seq
        if last is not None:
            gap = (seq - last - 1) & 0xFFFF
            if gap < 0x8000:  # a larger gap is a restarted board, not lost frames
                self.counts["lost_frames"] += gap
        self._last_board_seq = seq

    def _on_pong(self, pong: Pong) -> None:
        if pong.nonce != self._nonce:
            return
        if pong.board != self.board:
            self.wrong_board = pong.board
            return
        with self._cond:
            self.connected = True
            self.connection += 1
            if self.connection > 1:
                self.counts["reconnects"] += 1
            self._cond.notify_all()

    # ------------------------------------------------------------------ the reader thread
    def _run(self) -> None:
        while not self._closed:
            port = self._port
            if port is None:
                self._reopen()
                continue
            try:
                data = port.read(1)
                if data and port.in_waiting:
                    data += port.read(port.in_waiting)
            except (serial.SerialException, OSError, TypeError, AttributeError):
                # TypeError/AttributeError: pyserial's read racing close() from another thread
                self._lost(port)
                continue
            if data:
                self.ingest(data, self.clock())
            if not self.connected and self.clock() - self._ping_at > PING_INTERVAL_S:
                self._ping()

    def _lost(self, port: serial.Serial) -> None:
        with self._cond:
            if self._port is not port:
                return
            self._port = None
            if self.connected:
                self.counts["disconnects"] += 1
            self.connected = False
            self._latest = None
            self._cond.notify_all()
        try:
            port.close()
        except Exception:
            pass

    def _reopen(self) -> None:
        time.sleep(REOPEN_INTERVAL_S)  # a polling interval while the port is gone, not a synchronization
        if self._closed:
            return
        try:
            port = serial.Serial(self.spec.path, self.spec.baud, timeout=READ_TIMEOUT_S, write_timeout=0.5,
                                 exclusive=True)
        except (serial.SerialException, OSError, ValueError):
            return
        self._attach(port)

    # ------------------------------------------------------------------ reporting, closing
    def status(self, now: float) -> SerialLinkStatus:
        latest = self._latest
        d = self.decoder
        return SerialLinkStatus(
            port=self.spec.path, board=self.board.name.lower(), connected=self.connected, connections=self.connection,
            frames_rx=d.frames, frames_tx=self.counts["frames_tx"], states=self.counts["states"],
            lost_frames=self.counts["lost_frames"], crc_errors=d.errors["crc"],
            frame_errors={k: n for k, n in d.errors.items() if n and k != "crc"}, resyncs=d.resyncs,
            discarded_bytes=d.discarded_bytes, unknown_type=self.counts["unknown_type"],
            bad_length=self.counts["bad_length"], stale=self.counts["stale"], disconnects=self.counts["disconnects"],
            reconnects=self.counts["reconnects"], write_errors=self.counts["write_errors"],
            writes_while_down=self.counts["writes_while_down"], responses_dropped=self.counts["responses_dropped"],
            board_errors=dict(self.board_errors),
            state_age_ms=round((now - latest[1]) * 1e3, 3) if latest is not None else None)

    def close(self) -> None:
        self._closed = True
        with self._cond:
            self._cond.notify_all()
        port = self._port
        self._port = None
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            if port is not None:
                try:
                    port.cancel_read()
                except Exception:
                    pass
            self._thread.join(timeout=2.0)
        if port is not None:
            try:
                port.close()
            except Exception:
                pass


__all__ = ["PortSpec", "SerialLink", "BoardTimeout", "BoardRefused", "open_port", "DEFAULT_BAUD",
           "DEFAULT_STATE_TIMEOUT_S"]
