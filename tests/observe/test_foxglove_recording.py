"""Recordings open in Foxglove as they are: every channel decodes by its declared encoding and schema
with the mcap, protobuf, jsonschema and msgspec libraries only (tests/observe/_mcap_decode.py), the
received bytes stay as they were, and older files convert (``telecath replay --to-foxglove``)."""

from __future__ import annotations

import msgspec
import pytest

from telecath.core.joints import Joints
from telecath.core.messages import FeederState, FollowerState, Mode, encode
from telecath.core.status import FollowerStatus, LoopStatus, RttStatus, StreamStatus
from telecath.observe.foxglove_mcap import KIND_FOXGLOVE
from telecath.observe.recording import KIND_SAMPLE, SessionRecorder, convert_for_foxglove, read_recording
from tests.conftest import last_json_line, run_cli
from tests.observe._mcap_decode import decode_every_message
from tests.telecath.test_recording import SESSION, matched_publisher, publish_all, sample_messages, wait_until

N = 30  # messages per stream
DECODABLE = {("msgpack", "jsonschema"), ("json", "jsonschema"), ("json", ""), ("protobuf", "protobuf")}
STATUS = FollowerStatus(session=SESSION, t=12.5, mode="ENGAGED", loop=LoopStatus(period_jitter_p99_us=42.0),
                        rtt_ms=RttStatus(p50=0.4, p95=0.9, max=2.0, n=10),
                        link={"master/command": StreamStatus(received=99, expected=100, loss=0.01)})


def _with_a_feeder(messages):
    """The sample messages, the follower state carrying a feeder (so the grippers are drawn)."""
    feeder = FeederState(phase="DRIVE", cart_gripper="CLOSED", forward_gripper="OPEN", cart_mm=12.0, feeder_R_deg=3.0)
    out = []
    for key, payload in messages:
        if key.endswith("/follower/state"):
            state = msgspec.msgpack.decode(payload, type=FollowerState)
            payload = encode(msgspec.structs.replace(state, feeder=feeder, mode=Mode.ENGAGED,
                                                     commanded=Joints(state.seq * 0.5, 10.0, 20.0)))
        out.append((key, payload))
    return out


def _record(zenoh_pair, path, foxglove: bool):
    a, b = zenoh_pair
    queryable = b.declare_queryable(f"telecath/{SESSION}/follower/status",
                                    lambda query: query.reply(query.key_expr, msgspec.json.encode(STATUS)))
    messages = _with_a_feeder(sample_messages(N))
    try:
        with SessionRecorder(a, SESSION, path, status_interval_s=0.05, foxglove=foxglove) as rec:
            matched_publisher(b, messages[0][0])  # the recorder's subscription has reached b
            publish_all(b, messages)
            wait_until(lambda: all(rec.counts.get(k, 0) >= N for k, _ in messages), timeout=30.0, what="all messages")
            wait_until(lambda: rec.counts.get(f"telecath/{SESSION}/follower/status", 0) >= 1, what="a status reply")
    finally:
        queryable.undeclare()
    return messages


@pytest.fixture
def recorded(zenoh_pair, tmp_path):
    path = tmp_path / "run.mcap"
    return path, _record(zenoh_pair, path, foxglove=True)


def test_every_channel_decodes_by_its_declared_encoding_and_schema(recorded):
    path, messages = recorded
    decoded, encodings = decode_every_message(path)
    assert set(encodings) <= DECODABLE and ("protobuf", "protobuf") in encodings
    # the received bytes, exactly, and their JSON mirror with the same content
    raw = [m for m in read_recording(path) if m.kind == KIND_SAMPLE]
    assert [(m.topic, m.data) for m in raw] == messages
    commands = decoded[f"telecath/{SESSION}/master/command"]
    assert decoded["/master/command/json"] == commands and [c["seq"] for c in commands] == list(range(1, N + 1))
    # the scene: the centerline with the shape's points (m), the wall-less catheter, frames, poses, the log
    catheter = decoded["/scene/catheter"][-1]
    line = catheter.entities[0].lines[0]
    assert len(line.points) == 2 and line.points[-1].x == pytest.approx(0.245)
    assert {e.id for e in catheter.entities} == {"catheter"}
    children = {t.child_frame_id for update in decoded["/tf"] for t in update.transforms}
    assert children == {"catheter_base", "handler", "tip"}
    assert decoded["/tip/measured"][0].pose.position.z == pytest.approx(0.388 + 1e-5)  # at most 50 Hz: the first
    assert len(decoded["/tip/desired"]) == N
    assert [log.message for log in decoded["/events"]] == ["ENGAGED -> HOLD: watchdog (epoch 0)"] * N
    mechanism = decoded["/scene/mechanism"][-1]
    assert {e.id for e in mechanism.entities} == {"handler", "feeder"}
    feeder = next(e for e in mechanism.entities if e.id == "feeder")
    assert len(feeder.cubes) == 3  # the feeder and its two grippers
    paths = {e.id: len(e.lines[0].points) for e in decoded["/scene/tip_paths"][-1].entities}
    assert set(paths) == {"desired_path", "measured_path"} and paths["desired_path"] >= 1
    link = decoded["/follower/link"][-1]
    assert link["loss"] == {"master_command": 0.01} and link["rtt_p95_ms"] == 0.9
    assert decoded["/follower/status/json"][-1]["loop"]["period_jitter_p99_us"] == 42.0


def test_older_recordings_convert_and_keep_their_bytes(zenoh_pair, tmp_path):
    old, new = tmp_path / "old.mcap", tmp_path / "new.mcap"
    _record(zenoh_pair, old, foxglove=False)
    assert not any(m.kind == KIND_FOXGLOVE for m in read_recording(old))
    result = run_cli("replay", str(old), "--to-foxglove", str(new), "--json")
    assert result.returncode == 0, result.stderr
    summary = last_json_line(result.stdout)
    assert summary["complete"] and "/scene/catheter" in summary["channels"]
    before = [(m.topic, m.data, m.log_time_ns) for m in read_recording(old)]
    after = [(m.topic, m.data, m.log_time_ns) for m in read_recording(new) if m.kind != KIND_FOXGLOVE]
    assert after == before
    decoded, encodings = decode_every_message(new)
    assert set(encodings) <= DECODABLE
    assert len(decoded["/scene/catheter"]) == N and len(decoded["/follower/state/json"]) == N
    # converting the converted file derives the same channels again, not twice
    again = tmp_path / "again.mcap"
    assert convert_for_foxglove(new, again)["messages"] == summary["messages"]


def test_to_foxglove_refuses_its_input_and_an_existing_output(tmp_path, recorded):
    path, _ = recorded
    same = run_cli("replay", str(path), "--to-foxglove", str(path))
    assert same.returncode == 2 and "--to-foxglove" in same.stderr and "Traceback" not in same.stderr
    exists = tmp_path / "exists.mcap"
    exists.write_bytes(b"")
    refused = run_cli("replay", str(path), "--to-foxglove", str(exists))
    assert refused.returncode == 2 and "already exists" in refused.stderr
