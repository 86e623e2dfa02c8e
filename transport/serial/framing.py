"""Frames on the wire: ``COBS(header + payload + CRC) 0x00`` (docs/serial.md).

Header (5 bytes, little-endian): version u8, type u8, seq u16, flags u8. CRC-16/CCITT-FALSE
(poly 0x1021, init 0xFFFF, no reflection, no final xor; ``binascii.crc_hqx``) over header and
payload, appended little-endian. COBS removes every 0x00 from the frame, so a 0x00 always ends
one: a decoder that lost a byte or read garbage starts afresh at the next delimiter.

Pure: no I/O, no clocks.
"""

from __future__ import annotations

import binascii
import struct

import msgspec
from cobs import cobs

PROTOCOL_VERSION = 2
DELIMITER = b"\x00"
HEADER = struct.Struct("<BBHB")  # version, type, seq, flags
CRC_SIZE = 2
MAX_PAYLOAD = 96  # bytes; every message fits (the largest, a follower setpoint, is 65)
MAX_RAW = HEADER.size + MAX_PAYLOAD + CRC_SIZE
MAX_ENCODED = MAX_RAW + (MAX_RAW + 253) // 254  # COBS adds one byte per started 254

FLAG_RESPONSE = 0x01  # the frame answers a request: its payload starts with the request's seq (u16)

# what the decoder counts when it throws a frame away
FRAME_ERRORS = ("cobs", "short", "crc", "version", "oversize")


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE of ``data`` (check value: ``crc16(b"123456789") == 0x29B1``)."""
    return binascii.crc_hqx(data, 0xFFFF)


class Frame(msgspec.Struct, frozen=True):
    """One decoded frame: its header fields and the payload bytes (CRC checked)."""

    type: int
    seq: int
    flags: int
    payload: bytes
    version: int = PROTOCOL_VERSION


def encode_frame(type_: int, seq: int, flags: int, payload: bytes) -> bytes:
    """The bytes to write for one frame, delimiter included."""
    if len(payload) > MAX_PAYLOAD:
        raise ValueError(f"serial frame: payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}")
    raw = HEADER.pack(PROTOCOL_VERSION, type_, seq & 0xFFFF, flags) + payload
    raw += crc16(raw).to_bytes(CRC_SIZE, "little")
    return cobs.encode(raw) + DELIMITER


def decode_frame(encoded: bytes) -> Frame | str:
    """One frame's bytes between delimiters (not empty) -> the frame, or the error's name."""
    if len(encoded) > MAX_ENCODED:
        return "oversize"
    try:
        raw = cobs.decode(encoded)
    except cobs.DecodeError:
        return "cobs"
    if len(raw) < HEADER.size + CRC_SIZE:
        return "short"
    body, crc = raw[:-CRC_SIZE], int.from_bytes(raw[-CRC_SIZE:], "little")
    if crc16(body) != crc:
        return "crc"
    version, type_, seq, flags = HEADER.unpack_from(body)
    if version != PROTOCOL_VERSION:
        return "version"
    return Frame(type_, seq, flags, bytes(body[HEADER.size:]), version)


class FrameDecoder:
    """Bytes in, frames out, for a stream that may lose, add or flip bytes.

    Holds at most ``MAX_ENCODED`` bytes of an unfinished frame; past that it throws the frame
    away (``oversize``) and skips to the next delimiter. Every frame thrown away is counted in
    ``errors`` by reason (``FRAME_ERRORS``) and in ``resyncs``; ``discarded_bytes`` counts their
    bytes. Empty frames (two delimiters in a row: a sender flushing the line) are not errors.
    Never raises on any input.
    """

    def __init__(self) -> None:
        self._partial = bytearray()
        self._skipping = False  # an oversize frame: drop bytes until the next delimiter
        self.frames = 0
        self.errors: dict[str, int] = dict.fromkeys(FRAME_ERRORS, 0)
        self.resyncs = 0
        self.discarded_bytes = 0

    def feed(self, data: bytes) -> list[Frame]:
        frames: list[Frame] = []
        start, end = 0, len(data)
        while start < end:
            stop = data.find(0, start)
            if stop < 0:
                self._append(data[start:])
                break
            self._append(data[start:stop])
            self._finish(frames)
            start = stop + 1
        return frames

    def _append(self, chunk: bytes) -> None:
        if self._skipping:
            self.discarded_bytes += len(chunk)
        elif len(self._partial) + len(chunk) > MAX_ENCODED:
            self._reject("oversize", len(self._partial) + len(chunk))
            self._partial.clear()
            self._skipping = True
        else:
            self._partial += chunk

    def _finish(self, frames: list[Frame]) -> None:
        if self._skipping:
            self._skipping = False
            return
        if not self._partial:
            return
        result = decode_frame(bytes(self._partial))
        if isinstance(result, Frame):
            frames.append(result)
            self.frames += 1
        else:
            self._reject(result, len(self._partial))
        self._partial.clear()

    def _reject(self, reason: str, n_bytes: int) -> None:
        self.errors[reason] += 1
        self.resyncs += 1
        self.discarded_bytes += n_bytes

    @property
    def buffered(self) -> int:
        """Bytes of an unfinished frame held now (never more than ``MAX_ENCODED``)."""
        return len(self._partial)


__all__ = ["PROTOCOL_VERSION", "DELIMITER", "HEADER", "MAX_PAYLOAD", "MAX_ENCODED", "FLAG_RESPONSE", "FRAME_ERRORS",
           "Frame", "FrameDecoder", "crc16", "encode_frame", "decode_frame"]
