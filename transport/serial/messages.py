"""The messages of the serial protocol: little-endian fixed-layout payloads (docs/serial.md).

Each message is a frozen msgspec Struct with its type code (``TYPE``) and its layout
(``LAYOUT``: field name, ``struct`` code, count; count 0 is a scalar, n a tuple of n). A few end
in a variable byte string (``TAIL``). Responses (``FLAG_RESPONSE``) start with the seq of the
request they answer. Host->board: setpoints, hold, homing start, configuration set and get,
ping. Board->host: state, homing status, configuration read-back, pong, error reports.

Enumerations travel as small integers; their names (``HOMING_PHASES``, ``GRIP_STATES``,
``ERROR_CODES``, ...) are part of the protocol. Pure: no I/O.
"""

from __future__ import annotations

import enum
import struct
from typing import ClassVar

import msgspec

from transport.serial.framing import FLAG_RESPONSE, MAX_PAYLOAD, Frame, encode_frame


class BoardKind(enum.IntEnum):
    FOLLOWER = 1  # the Due: five drives, two gripper servos, limit switches, IR sensors
    MASTER = 2  # the Mega: three encoders, the pedal, three reaction motors


# index = wire code (the follower's follower_site.device enums carry the same names)
HOMING_PHASES = ("NOT_HOMED", "RELEASE", "SEEK_SWITCHES", "CLEAR_PROXIMITY", "SEEK_PROXIMITY", "GO_HOME", "LOAD",
                 "DONE", "FAILED")
GRIP_STATES = ("OPEN", "CLOSING", "CLOSED", "OPENING")
FOLLOWER_FAULT_BITS = ("homing_timeout", "host_timeout", "drive_fault")  # bit i of FollowerState.faults
MASTER_FAULT_BITS = ("host_timeout", "motor_fault")  # bit i of MasterState.faults
DUTY_FULL_SCALE = 10000  # MasterTorque.duty: +-10000 = +- the motor's torque limit


class ErrorCode(enum.IntEnum):
    BAD_CRC = 1
    BAD_FRAME = 2  # COBS or too short
    UNKNOWN_TYPE = 3
    BAD_LENGTH = 4
    OUT_OF_RANGE = 5  # detail: the field's index in the message's layout
    BAD_VERSION = 6
    NOT_HOMED = 7  # a setpoint before homing finished
    BUSY = 8  # homing owns the drives


class MessageError(ValueError):
    """A frame whose type or payload length no message has (``reason``: unknown_type, bad_length)."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


class Message(msgspec.Struct, frozen=True):
    TYPE: ClassVar[int]
    LAYOUT: ClassVar[tuple[tuple[str, str, int], ...]] = ()
    TAIL: ClassVar[str | None] = None  # a trailing bytes field of any length (within MAX_PAYLOAD)
    RESPONSE: ClassVar[bool] = False  # starts with request_seq; sent with FLAG_RESPONSE

    def pack(self) -> bytes:
        layout = _struct(type(self))
        values: list = []
        for name, _code, count in self.LAYOUT:
            value = getattr(self, name)
            if count:
                if len(value) != count:
                    raise ValueError(f"{type(self).__name__}.{name}: expected {count} values, got {len(value)}")
                values.extend(value)
            else:
                values.append(value)
        try:
            fixed = layout.pack(*values)
        except struct.error as exc:
            raise ValueError(f"{type(self).__name__}: {exc}") from None
        return fixed + (getattr(self, self.TAIL) if self.TAIL else b"")

    @classmethod
    def unpack(cls, payload: bytes) -> "Message":
        layout = _struct(cls)
        if len(payload) < layout.size or (cls.TAIL is None and len(payload) != layout.size):
            raise MessageError("bad_length", f"{cls.__name__} has {layout.size} bytes, got {len(payload)}")
        flat = layout.unpack_from(payload)
        fields, i = {}, 0
        for name, _code, count in cls.LAYOUT:
            if count:
                fields[name] = tuple(flat[i:i + count])
                i += count
            else:
                fields[name] = flat[i]
                i += 1
        if cls.TAIL:
            fields[cls.TAIL] = bytes(payload[layout.size:])
        return cls(**fields)


_STRUCTS: dict[type, struct.Struct] = {}


def _struct(cls: type[Message]) -> struct.Struct:
    layout = _STRUCTS.get(cls)
    if layout is None:
        layout = struct.Struct("<" + "".join(f"{count or ''}{code}" for _n, code, count in cls.LAYOUT))
        _STRUCTS[cls] = layout
    return layout


# ------------------------------------------------------------------------------------------- common
class Ping(Message, frozen=True):
    """Host->board: are you there, which board are you? ``data``: up to 32 bytes echoed back."""

    TYPE: ClassVar[int] = 0x01
    LAYOUT = (("nonce", "I", 0),)
    TAIL = "data"
    nonce: int
    data: bytes = b""


class Pong(Message, frozen=True):
    """Board->host: the answer to a Ping, with the board's kind and the ping's nonce and data."""

    TYPE: ClassVar[int] = 0x02
    LAYOUT = (("request_seq", "H", 0), ("board", "B", 0), ("nonce", "I", 0))
    TAIL = "data"
    RESPONSE = True
    request_seq: int
    board: int
    nonce: int
    data: bytes = b""


class ConfigGet(Message, frozen=True):
    """Host->board: read back the configuration of drive/axis ``index`` (answered by the board's config message)."""

    TYPE: ClassVar[int] = 0x03
    LAYOUT = (("index", "B", 0),)
    index: int


class Error(Message, frozen=True):
    """Board->host: a frame the board rejected. ``request_seq`` 0 when the frame was unreadable
    (bad CRC, COBS); ``detail``: the field's index for OUT_OF_RANGE."""

    TYPE: ClassVar[int] = 0x7F
    LAYOUT = (("request_seq", "H", 0), ("code", "B", 0), ("offending_type", "B", 0), ("detail", "B", 0))
    RESPONSE = True
    request_seq: int
    code: int
    offending_type: int = 0
    detail: int = 0


# ------------------------------------------------------------------------------------ follower board
class FollowerSetpoint(Message, frozen=True):
    """Host->board, every tick: per drive (drives.DRIVE_KEYS order) a position target (mm or deg)
    with velocity (/s) and acceleration (/s²) feed-forward; ``grippers`` bit 0 cart closed, bit 1
    forward closed; ``planned_at_us``: the board time (a FollowerState's ``board_time_us``) of the
    state the host planned the targets on. They hold at that time, so the board starts them that
    far along their feed-forward (at most its extrapolation window): a setpoint that waited a tick
    for the board is as good as one in time."""

    TYPE: ClassVar[int] = 0x10
    LAYOUT = (("position", "f", 5), ("velocity", "f", 5), ("accel", "f", 5), ("grippers", "B", 0),
              ("planned_at_us", "I", 0))
    position: tuple[float, ...]
    velocity: tuple[float, ...]
    accel: tuple[float, ...]
    grippers: int
    planned_at_us: int


class Hold(Message, frozen=True):
    """Host->board: servo every drive at its current encoder position."""

    TYPE: ClassVar[int] = 0x11


class HomeStart(Message, frozen=True):
    """Host->board: run the homing routine (answered by a HomingStatus)."""

    TYPE: ClassVar[int] = 0x12


class HomingStatus(Message, frozen=True):
    """Board->host: the homing phase (``HOMING_PHASES``), axes homed (bit i: drive i), fault (0 none, 1 timeout)."""

    TYPE: ClassVar[int] = 0x13
    LAYOUT = (("request_seq", "H", 0), ("phase", "B", 0), ("homed_axes", "B", 0), ("fault", "B", 0))
    RESPONSE = True
    request_seq: int
    phase: int
    homed_axes: int = 0
    fault: int = 0


class FollowerState(Message, frozen=True):
    """Board->host, every board tick: board clock (µs, wraps), the seq of the last setpoint applied,
    encoder counts per drive, drive status (bit 0 moving, 1 at its speed limit, 2 homed), grippers
    (2 bits each, ``GRIP_STATES``: cart bits 0-1, forward 2-3), io (bits 0-3 switches in
    ``follower_site.device.SWITCHES`` order, 4-5 proximity handler, feeder), homing phase, fault bits
    (``FOLLOWER_FAULT_BITS``) and the homing phase a homing timeout happened in."""

    TYPE: ClassVar[int] = 0x14
    LAYOUT = (("board_time_us", "I", 0), ("applied_seq", "H", 0), ("counts", "i", 5), ("drive_status", "B", 5),
              ("grippers", "B", 0), ("io", "B", 0), ("homing", "B", 0), ("faults", "H", 0), ("fault_detail", "B", 0))
    board_time_us: int
    applied_seq: int
    counts: tuple[int, ...]
    drive_status: tuple[int, ...]
    grippers: int
    io: int
    homing: int
    faults: int = 0
    fault_detail: int = 0


class DriveConfig(Message, frozen=True):
    """Both ways. Host->board: set drive ``index``'s PID gains (kp 1/s, ki 1/s², kd s·kp), safe speed
    and acceleration limit (units/s, /s²); ``count_size`` (units per encoder count) is the board's
    and is ignored in a set. Board->host (a response): the values now in force, for a set or a ConfigGet."""

    TYPE: ClassVar[int] = 0x15
    LAYOUT = (("request_seq", "H", 0), ("index", "B", 0), ("kp", "f", 0), ("ki", "f", 0), ("kd", "f", 0),
              ("safe_speed", "f", 0), ("max_accel", "f", 0), ("count_size", "f", 0))
    RESPONSE = True
    request_seq: int
    index: int
    kp: float
    ki: float
    kd: float
    safe_speed: float
    max_accel: float
    count_size: float


# -------------------------------------------------------------------------------------- master board
class MasterTorque(Message, frozen=True):
    """Host->board, every tick: each reaction motor's duty (T, R, B), +-``DUTY_FULL_SCALE`` = +- its
    torque limit; ``enable`` 0 lets every motor go slack."""

    TYPE: ClassVar[int] = 0x20
    LAYOUT = (("duty", "h", 3), ("enable", "B", 0))
    duty: tuple[int, ...]
    enable: int = 1


class MasterState(Message, frozen=True):
    """Board->host, every board tick: board clock (µs, wraps), the seq of the last torque frame
    applied, encoder counts (T, R, B), buttons (bit 0 pedal pressed), fault bits (``MASTER_FAULT_BITS``)."""

    TYPE: ClassVar[int] = 0x21
    LAYOUT = (("board_time_us", "I", 0), ("applied_seq", "H", 0), ("counts", "i", 3), ("buttons", "B", 0),
              ("faults", "B", 0))
    board_time_us: int
    applied_seq: int
    counts: tuple[int, ...]
    buttons: int
    faults: int = 0


class AxisConfig(Message, frozen=True):
    """Both ways, like DriveConfig: axis ``index``'s count size (mm or deg per count, the board's)
    and its motor's torque limit (N or mN·m, what full duty renders; settable down, never up)."""

    TYPE: ClassVar[int] = 0x22
    LAYOUT = (("request_seq", "H", 0), ("index", "B", 0), ("count_size", "f", 0), ("torque_limit", "f", 0))
    RESPONSE = True
    request_seq: int
    index: int
    count_size: float
    torque_limit: float


MESSAGES: dict[int, type[Message]] = {cls.TYPE: cls for cls in (
    Ping, Pong, ConfigGet, Error, FollowerSetpoint, Hold, HomeStart, HomingStatus, FollowerState, DriveConfig,
    MasterTorque, MasterState, AxisConfig)}
BY_NAME: dict[str, type[Message]] = {cls.__name__: cls for cls in MESSAGES.values()}


def decode_message(frame: Frame) -> Message:
    """The message a frame carries; ``MessageError`` for an unknown type or a wrong length."""
    cls = MESSAGES.get(frame.type)
    if cls is None:
        raise MessageError("unknown_type", f"0x{frame.type:02x}")
    return cls.unpack(frame.payload)


def encode_message(message: Message, seq: int, flags: int | None = None) -> bytes:
    """The frame's bytes (delimiter included); responses get ``FLAG_RESPONSE`` unless told otherwise."""
    if flags is None:
        flags = FLAG_RESPONSE if message.RESPONSE else 0
    return encode_frame(message.TYPE, seq, flags, message.pack())


def max_payload_ok() -> bool:
    """Every fixed layout fits a frame (32 tail bytes allowed)."""
    return all(_struct(cls).size + (32 if cls.TAIL else 0) <= MAX_PAYLOAD for cls in MESSAGES.values())


def payload_size(cls: type[Message]) -> int:
    """Bytes of the fixed part of ``cls``'s payload."""
    return _struct(cls).size


__all__ = ["BoardKind", "ErrorCode", "Message", "MessageError", "MESSAGES", "BY_NAME", "HOMING_PHASES", "GRIP_STATES",
           "FOLLOWER_FAULT_BITS", "MASTER_FAULT_BITS", "DUTY_FULL_SCALE", "Ping", "Pong", "ConfigGet", "Error",
           "FollowerSetpoint", "Hold", "HomeStart", "HomingStatus", "FollowerState", "DriveConfig", "MasterTorque",
           "MasterState", "AxisConfig", "decode_message", "encode_message", "payload_size"]
