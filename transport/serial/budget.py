"""The serial bandwidth budget: bytes per frame × frames per second × 10 bits per byte (8N1: a
start and a stop bit) against the line's rate, per direction (the line is full duplex).

Pure; ``docs/serial.md`` shows the table, ``benchmarks/serial_latency.py`` prints it.
"""

from __future__ import annotations

from dataclasses import dataclass

from transport.serial.framing import CRC_SIZE, HEADER
from transport.serial.messages import FollowerSetpoint, FollowerState, Message, MasterState, MasterTorque, payload_size

BITS_PER_BYTE = 10  # 8 data bits, a start and a stop bit
BAUD_RATES = (115_200, 250_000, 500_000, 1_000_000, 2_000_000)
# What each board streams every tick, per direction (host->board, board->host).
STREAMS: dict[str, tuple[type[Message], type[Message]]] = {
    "follower": (FollowerSetpoint, FollowerState),
    "master": (MasterTorque, MasterState),
}


def frame_bytes(message: type[Message], tail: int = 0) -> int:
    """Bytes on the wire for one frame of ``message``: COBS(header + payload + CRC) and the delimiter."""
    raw = HEADER.size + payload_size(message) + tail + CRC_SIZE
    return raw + (raw + 253) // 254 + 1


def wire_time_s(message: type[Message], baud: float) -> float:
    """Seconds one frame of ``message`` occupies the line at ``baud``."""
    return frame_bytes(message) * BITS_PER_BYTE / baud


@dataclass(frozen=True)
class BudgetRow:
    board: str
    direction: str  # "host->board" or "board->host"
    message: str
    frame_bytes: int
    bits_per_s: int  # at rate_hz
    load: dict[int, float]  # baud -> fraction of the line


def budget(rate_hz: float = 1000.0, bauds: tuple[int, ...] = BAUD_RATES) -> list[BudgetRow]:
    rows = []
    for board, (down, up) in STREAMS.items():
        for direction, message in (("host->board", down), ("board->host", up)):
            n = frame_bytes(message)
            bits = int(n * BITS_PER_BYTE * rate_hz)
            rows.append(BudgetRow(board, direction, message.__name__, n, bits, {b: bits / b for b in bauds}))
    return rows


def markdown_table(rate_hz: float = 1000.0, bauds: tuple[int, ...] = BAUD_RATES) -> str:
    """The budget as a Markdown table (loads above 100 % cannot work; keep below about 50 %)."""
    head = "| board | direction | message | bytes/frame | kbit/s at {:g} Hz | ".format(rate_hz) + " | ".join(
        f"{b / 1000:g} kBd" for b in bauds) + " |"
    lines = [head, "|" + "---|" * (5 + len(bauds))]
    for r in budget(rate_hz, bauds):
        loads = " | ".join(f"{100 * r.load[b]:.0f} %" for b in bauds)
        lines.append(f"| {r.board} | {r.direction} | {r.message} | {r.frame_bytes} | {r.bits_per_s / 1000:g} | {loads} |")
    return "\n".join(lines)


__all__ = ["BITS_PER_BYTE", "BAUD_RATES", "STREAMS", "BudgetRow", "budget", "frame_bytes", "wire_time_s",
           "markdown_table"]
