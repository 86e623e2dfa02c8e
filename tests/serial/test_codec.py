"""The serial protocol's codec against its shared test vectors (transport/serial/vectors.toml), both ways."""

from __future__ import annotations

import pytest
from cobs import cobs

from follower_site.device import SWITCHES, GripState, HomingPhase
from transport.serial.budget import budget, frame_bytes
from transport.serial.framing import MAX_ENCODED, MAX_PAYLOAD, FrameDecoder, crc16, decode_frame, encode_frame
from transport.serial.messages import (GRIP_STATES, HOMING_PHASES, MESSAGES, FollowerSetpoint, MessageError, Ping,
                                       decode_message, encode_message, payload_size)
from transport.serial.vectors import fields_of, load_vectors, message_from_fields

VECTORS = load_vectors()


@pytest.mark.parametrize("vector", VECTORS["crc"], ids=lambda v: v["data"] or "empty")
def test_crc_check_values(vector):
    assert crc16(bytes.fromhex(vector["data"])) == vector["crc"]


@pytest.mark.parametrize("vector", VECTORS["cobs"], ids=lambda v: v["raw"])
def test_cobs_examples(vector):
    assert cobs.encode(bytes.fromhex(vector["raw"])).hex() == vector["encoded"]


@pytest.mark.parametrize("vector", VECTORS["frame"], ids=lambda v: v["name"])
def test_frame_vector_encodes_to_its_bytes(vector):
    message = message_from_fields(vector["message"], vector["fields"])
    assert encode_message(message, vector["seq"], vector["flags"]).hex() == vector["hex"]


@pytest.mark.parametrize("vector", VECTORS["frame"], ids=lambda v: v["name"])
def test_frame_vector_decodes_to_its_meaning(vector):
    decoder = FrameDecoder()
    [frame] = decoder.feed(bytes.fromhex(vector["hex"]))
    assert (frame.seq, frame.flags) == (vector["seq"], vector["flags"])
    message = decode_message(frame)
    assert type(message).__name__ == vector["message"]
    assert fields_of(message) == vector["fields"]


def test_every_message_type_has_a_vector():
    assert {v["message"] for v in VECTORS["frame"]} == {cls.__name__ for cls in MESSAGES.values()}


@pytest.mark.parametrize("vector", VECTORS["invalid"], ids=lambda v: v["name"])
def test_invalid_vector_gives_its_error(vector):
    decoder = FrameDecoder()
    frames = decoder.feed(bytes.fromhex(vector["hex"]))
    if vector["error"] in ("unknown_type", "bad_length"):
        [frame] = frames
        with pytest.raises(MessageError) as err:
            decode_message(frame)
        assert err.value.reason == vector["error"]
    else:
        assert frames == []
        assert decoder.errors[vector["error"]] == 1
        assert sum(decoder.errors.values()) == decoder.resyncs == 1


@pytest.mark.parametrize("vector", VECTORS["stream"], ids=lambda v: v["name"])
def test_stream_vector_resyncs(vector):
    data = bytes.fromhex(vector["hex"])
    for chunk in (len(data), 1, 7):  # whole, byte by byte, in odd chunks: the same frames
        decoder = FrameDecoder()
        frames = [f for i in range(0, len(data), chunk) for f in decoder.feed(data[i:i + chunk])]
        assert [type(decode_message(f)).__name__ for f in frames] == vector["messages"]
        assert {k: n for k, n in decoder.errors.items() if n} == vector["errors"]


def test_decoder_never_holds_more_than_one_frame():
    decoder = FrameDecoder()
    decoder.feed(b"\x01" * 10_000)
    assert decoder.buffered <= MAX_ENCODED
    assert decoder.errors["oversize"] == 1
    [frame] = decoder.feed(b"\x00" + encode_message(Ping(nonce=3), 1))
    assert decode_message(frame) == Ping(nonce=3)


def test_largest_payload_fits_and_one_more_is_refused():
    assert decode_frame(encode_frame(0x01, 0, 0, bytes(MAX_PAYLOAD))[:-1]).payload == bytes(MAX_PAYLOAD)
    assert len(encode_frame(0x01, 0, 0, b"\xff" * MAX_PAYLOAD)) - 1 <= MAX_ENCODED
    with pytest.raises(ValueError):
        encode_frame(0x01, 0, 0, bytes(MAX_PAYLOAD + 1))


def test_pack_refuses_values_outside_their_field():
    with pytest.raises(ValueError, match="FollowerSetpoint"):
        FollowerSetpoint((0.0,) * 5, (0.0,) * 5, (0.0,) * 5, grippers=256, planned_at_us=0).pack()
    with pytest.raises(ValueError, match="expected 5"):
        FollowerSetpoint((0.0,) * 4, (0.0,) * 5, (0.0,) * 5, grippers=0, planned_at_us=0).pack()


def test_enumerations_match_the_follower_names():
    assert HOMING_PHASES == tuple(p.value for p in HomingPhase)
    assert set(GRIP_STATES) == {g.value for g in GripState}
    assert len(SWITCHES) == 4


def test_budget_counts_the_encoded_frame():
    setpoint = FollowerSetpoint((1.0,) * 5, (1.0,) * 5, (1.0,) * 5, 3, 0xFFFFFFFF)
    assert frame_bytes(FollowerSetpoint) == len(encode_message(setpoint, 1)) == payload_size(FollowerSetpoint) + 9
    rows = {(r.board, r.direction): r for r in budget(1000.0)}
    follower_down = rows[("follower", "host->board")]
    assert follower_down.bits_per_s == follower_down.frame_bytes * 10 * 1000
    assert follower_down.load[2_000_000] < 0.5 and follower_down.load[115_200] > 1.0


def test_docs_show_the_computed_budget():
    from pathlib import Path

    from transport.serial.budget import markdown_table

    docs = (Path(__file__).resolve().parents[2] / "docs" / "serial.md").read_text()
    assert markdown_table(1000.0) in docs
