"""The C99 core (deploy/firmware/core) compiled with the host's C compiler: every test vector both
ways, invalid frames, resynchronization, and the Python driver talking to a C board over a pty."""

from __future__ import annotations

import os
import shutil
import subprocess
import time
import tty
from pathlib import Path

import pytest

from follower_site.drives import FollowerDrives
from follower_site.serial_device import SerialFollowerMcu
from transport.serial.framing import crc16
from transport.serial.messages import BY_NAME, BoardKind, FollowerState, Hold, Ping, encode_message
from transport.serial.vectors import load_vectors, message_from_fields

REPO = Path(__file__).resolve().parents[2]
FIRMWARE = REPO / "deploy" / "firmware"
VECTORS = load_vectors()
ERROR_CODES = {"unknown_type": 3, "bad_length": 4}


@pytest.fixture(scope="module")
def board_host(tmp_path_factory) -> Path:
    cc = shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
    if cc is None:
        pytest.skip("no C compiler on this machine (cc, gcc or clang): the C core is not checked")
    exe = tmp_path_factory.mktemp("firmware") / "board_host"
    subprocess.run([cc, "-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-O2", "-o", str(exe),
                    str(FIRMWARE / "host" / "board_host.c"), str(FIRMWARE / "core" / "telecath_serial.c")],
                   check=True, capture_output=True, text=True)
    return exe


def _run(exe: Path, mode: str, data: bytes) -> list[str]:
    out = subprocess.run([str(exe), mode], input=data, capture_output=True, timeout=30, check=True)
    return out.stdout.decode().splitlines()


def _text(message, seq: int, flags: int) -> str:
    """The harness's line for a message: type seq flags, values in layout order, the tail in hex."""
    parts = [str(message.TYPE), str(seq), str(flags)]
    for name, code, count in message.LAYOUT:
        value = getattr(message, name)
        for v in (value if count else (value,)):
            parts.append("%.9g" % v if code == "f" else str(int(v)))
    if message.TAIL:
        parts.append(getattr(message, message.TAIL).hex() or "-")
    return " ".join(parts)


def test_c_crc_matches_the_check_value(board_host):
    assert crc16(b"123456789") == 0x29B1  # the C side's CRC is checked through every frame below


def test_c_decodes_every_frame_vector(board_host):
    frames = VECTORS["frame"]
    lines = _run(board_host, "decode", b"".join(bytes.fromhex(v["hex"]) for v in frames))
    expected = ["FRAME " + _text(message_from_fields(v["message"], v["fields"]), v["seq"], v["flags"]) for v in frames]
    assert lines == expected + [f"STATS {len(frames)} 0"]


def test_c_encodes_every_frame_vector(board_host):
    frames = VECTORS["frame"]
    text = "".join(_text(message_from_fields(v["message"], v["fields"]), v["seq"], v["flags"]) + "\n" for v in frames)
    assert _run(board_host, "encode", text.encode()) == [v["hex"] for v in frames]


@pytest.mark.parametrize("vector", VECTORS["invalid"], ids=lambda v: v["name"])
def test_c_rejects_every_invalid_vector(board_host, vector):
    lines = _run(board_host, "decode", bytes.fromhex(vector["hex"]))
    if vector["error"] in ERROR_CODES:
        assert lines[0].startswith(f"MSGERR {ERROR_CODES[vector['error']]} ")
    else:
        assert lines == [f"ERR {vector['error']}", "STATS 0 1"]


@pytest.mark.parametrize("vector", VECTORS["stream"], ids=lambda v: v["name"])
def test_c_resyncs_like_the_python_decoder(board_host, vector):
    lines = _run(board_host, "decode", bytes.fromhex(vector["hex"]))
    types = [int(line.split()[1]) for line in lines if line.startswith("FRAME")]
    assert types == [BY_NAME[name].TYPE for name in vector["messages"]]
    errors: dict[str, int] = {}
    for line in lines:
        if line.startswith("ERR "):
            errors[line[4:]] = errors.get(line[4:], 0) + 1
    assert errors == vector["errors"]


def test_python_driver_talks_to_the_c_board_over_a_pty(board_host):
    from transport.serial.port import PortSpec, SerialLink

    master, slave = os.openpty()
    tty.setraw(slave)
    proc = subprocess.Popen([str(board_host), "board"], stdin=master, stdout=master)
    link = None
    try:
        path = os.ttyname(slave)
        link = SerialLink.open(PortSpec(path, text=f"serial:{path}"), BoardKind.FOLLOWER, "--follower-device",
                               FollowerState)
        mcu = SerialFollowerMcu(link, FollowerDrives())  # reads every drive back: the C board's count sizes match
        target = (12.5, -30.0, 7.25, 40.0, -30.0)
        mcu.set_targets(target)
        mcu.set_grippers(False, True)
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:
            mcu.step_to(0.0)
            r = mcu.read()
            if r.grippers[1].value == "CLOSED" and abs(r.position[0] - 12.5) < 0.01:
                break
            time.sleep(0.002)
        r = mcu.read()
        for got, want, size in zip(r.position, target, mcu.count_size):
            assert abs(got - want) <= size
        assert r.homed and r.grippers[1].value == "CLOSED"
        # garbage, a frame with a bad CRC, a frame of an unknown type: each reported, then the link goes on
        good = encode_message(Hold(), 9)
        raw = bytearray(good)
        raw[3] ^= 0x10
        link._write(b"\x13\x37\x00" + bytes(raw))  # noqa: SLF001 - raw bytes past the driver's encoder
        link._write(encode_message(Ping(nonce=1), 10)[:2] + b"\x00")
        assert link.request(Ping(nonce=77)).nonce == 77
        deadline = time.monotonic() + 5.0
        while sum(link.board_errors.values()) < 3 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert link.board_errors.get("BAD_FRAME", 0) + link.board_errors.get("BAD_CRC", 0) >= 3
        assert link.board_errors.get("BAD_CRC", 0) >= 1
        assert link.status(time.monotonic()).crc_errors == 0  # nothing the board sent was corrupt
    finally:
        if link is not None:
            link.close()
        proc.kill()
        proc.wait(timeout=5)
        os.close(master)
        os.close(slave)


def test_the_follower_sketch_compiles_against_the_core():
    """The Due sketch is not built for the board in CI; the host's C++ compiler checks it against the
    core's header with the Arduino calls it makes stood in (deploy/firmware/host/arduino)."""
    cxx = shutil.which("c++") or shutil.which("g++") or shutil.which("clang++")
    if cxx is None:
        pytest.skip("no C++ compiler on this machine (c++, g++ or clang++): the follower sketch is not checked")
    out = subprocess.run([cxx, "-std=c++11", "-fsyntax-only", "-Wall", "-Wextra", "-Werror",
                          "-I", str(FIRMWARE / "host" / "arduino"), "-I", str(FIRMWARE / "core"),
                          "-I", str(FIRMWARE / "follower"), "-include", "Arduino.h", "-x", "c++",
                          str(FIRMWARE / "follower" / "follower.ino")], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr[-3000:]
