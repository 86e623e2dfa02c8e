"""Fuzz (hypothesis) over the stream decoder and the message decoder: any bytes in, no exception
out, no frame that was not sent, and every frame thrown away counted."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from transport.serial.framing import MAX_ENCODED, FrameDecoder, encode_frame
from transport.serial.messages import MessageError, decode_message, encode_message
from transport.serial.vectors import load_vectors, message_from_fields

VALID = [encode_message(message_from_fields(v["message"], v["fields"]), v["seq"], v["flags"])
         for v in load_vectors()["frame"]]
frames = st.lists(st.sampled_from(VALID), min_size=1, max_size=12)


def _feed_in_chunks(decoder: FrameDecoder, data: bytes, cuts: list[int]):
    out, start = [], 0
    for cut in sorted(c % (len(data) + 1) for c in cuts) + [len(data)]:
        out += decoder.feed(data[start:cut])
        start = max(start, cut)
    return out


def _segments(data: bytes) -> int:
    """Non-empty runs between delimiters that a delimiter has closed."""
    return sum(1 for part in data.split(b"\x00")[:-1] if part)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=600), st.lists(st.integers(0, 600), max_size=6))
def test_random_bytes_never_raise_and_every_segment_is_accounted(data, cuts):
    decoder = FrameDecoder()
    found = _feed_in_chunks(decoder, data + b"\x00", cuts)
    assert decoder.frames == len(found)
    assert decoder.frames + decoder.resyncs == _segments(data + b"\x00")
    assert decoder.buffered == 0
    for frame in found:
        try:
            decode_message(frame)
        except MessageError as exc:
            assert exc.reason in ("unknown_type", "bad_length")


@settings(max_examples=300, deadline=None)
@given(frames, st.data())
def test_bit_flips_never_yield_a_frame_that_was_not_sent(sent, data):
    stream = bytearray(b"".join(sent))
    n_flips = data.draw(st.integers(1, 3))
    for _ in range(n_flips):
        bit = data.draw(st.integers(0, len(stream) * 8 - 1))
        stream[bit // 8] ^= 1 << (bit % 8)
    decoder = FrameDecoder()
    found = decoder.feed(bytes(stream))
    originals = set(sent)
    for frame in found:
        assert encode_frame(frame.type, frame.seq, frame.flags, frame.payload) in originals
    assert decoder.frames + decoder.resyncs == _segments(bytes(stream))
    assert decoder.frames >= len(sent) - 2 * n_flips  # a flip costs at most the frame(s) it touched


@settings(max_examples=200, deadline=None)
@given(frames, st.data())
def test_truncations_and_lost_bytes_cost_only_the_frames_they_hit(sent, data):
    stream = bytearray(b"".join(sent))
    n_lost = data.draw(st.integers(1, 4))
    for _ in range(n_lost):
        if len(stream) > 1:
            del stream[data.draw(st.integers(0, len(stream) - 1))]
    cut = data.draw(st.integers(0, len(stream)))
    decoder = FrameDecoder()
    found = decoder.feed(bytes(stream[:cut])) + decoder.feed(bytes(stream[cut:]))
    assert all(encode_frame(f.type, f.seq, f.flags, f.payload) in set(sent) for f in found)
    assert decoder.frames >= len(sent) - 2 * n_lost


@settings(max_examples=100, deadline=None)
@given(st.integers(MAX_ENCODED + 1, 5000), frames)
def test_oversize_runs_are_skipped_to_the_next_delimiter(length, sent):
    decoder = FrameDecoder()
    found = decoder.feed(b"\x07" * length) + decoder.feed(b"\x00" + b"".join(sent))
    assert decoder.errors["oversize"] == 1
    assert len(found) == len(sent)
    assert decoder.buffered == 0


@settings(max_examples=60, deadline=None)
@given(st.lists(st.one_of(st.binary(max_size=120), st.sampled_from(VALID)), max_size=20))
def test_the_driver_link_never_raises_and_counts_what_it_threw_away(chunks):
    from transport.serial.messages import BoardKind, FollowerState
    from transport.serial.port import PortSpec, SerialLink

    link = SerialLink(PortSpec("/nonexistent/telecath-fuzz"), BoardKind.FOLLOWER, "--follower-device", FollowerState)
    try:
        link.connected = True  # as after a handshake: states are kept
        for chunk in [*chunks, b"\x00"]:
            link.ingest(chunk, 1.0)
        status = link.status(1.0)
        assert status.frames_rx + status.resyncs == _segments(b"".join(chunks) + b"\x00")
        assert status.unknown_type + status.bad_length + status.states <= status.frames_rx
        assert status.resyncs == status.crc_errors + sum(status.frame_errors.values())
        latest = link.latest()
        if latest is not None:
            assert isinstance(latest[0], FollowerState)
    finally:
        link.close()
