"""SessionRecorder → MCAP → readers, repair and re-publishing, with in-process Zenoh sessions
on an explicit loopback endpoint (tests/conftest.py ``zenoh_pair``)."""

from __future__ import annotations

import json
import os
import threading
import time
from pathlib import Path
from typing import NamedTuple

import msgspec
import pytest
import zenoh
from mcap.exceptions import EndOfFile
from mcap.reader import NonSeekingReader, make_reader

from telecath.cli import main
from telecath.core.errors import UserError
from telecath.core.joints import Forces, Joints
from telecath.core.messages import (
    STREAM_TYPES,
    CatheterShape,
    Feedback,
    FollowerState,
    Heartbeat,
    MasterCommand,
    Mode,
    TipState,
    TrackerSample,
    Transition,
    encode,
)
from telecath.cli.record import parse_fsync_interval
from telecath.observe.foxglove_mcap import KIND_FOXGLOVE
from telecath.observe.recording import (
    KIND_GAP,
    KIND_LIVELINESS,
    KIND_SAMPLE,
    KIND_STATUS,
    SessionRecorder,
    gap_topic,
    publish_recording,
    read_recording,
    repair,
    retarget_key,
    summarize,
)

SESSION = "rec1"


def wait_until(predicate, timeout=10.0, what="condition", poll_s=0.005):
    """Poll ``predicate`` until it is truthy (returned) or ``timeout`` (s) has passed (assertion)."""
    deadline = time.monotonic() + timeout
    while not (result := predicate()):
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(poll_s)
    return result


class SampleCollector:
    """A Zenoh subscriber callback keeping ``(key, payload)`` of every sample, in arrival order."""

    def __init__(self):
        self.samples: list[tuple[str, bytes]] = []
        self._lock = threading.Lock()

    def __call__(self, sample) -> None:
        with self._lock:
            self.samples.append((str(sample.key_expr), sample.payload.to_bytes()))


def sample_messages(n: int) -> list[tuple[str, bytes]]:
    """(key, payload) of ``n`` messages of every stream type, in publication order."""
    out = []
    for i in range(1, n + 1):
        out += [
            (f"telecath/{SESSION}/master/command", encode(MasterCommand(
                session_id="a" * 16, seq=i, t_send=i * 1e-3, setpoint=Joints(i * 0.1, 2.0, -3.0), engaged=True))),
            (f"telecath/{SESSION}/follower/feedback", encode(Feedback(
                session_id="a" * 16, seq=i, t_send=i * 1e-3, force=Forces(0.5, 1.0, 2.0),
                measured=Joints(i * 0.1, 2.0, -3.0), command_seq=i, mode=Mode.ENGAGED))),
            (f"telecath/{SESSION}/follower/state", encode(FollowerState(
                session_id="a" * 16, seq=i, t_send=i * 1e-3, mode=Mode.ENGAGED, measured=Joints.ZERO,
                commanded=Joints.ZERO, faults=["none"] if i % 2 else []))),
            (f"telecath/{SESSION}/master/heartbeat", encode(Heartbeat(
                site="master", session_id="a" * 16, seq=i, t_send=i * 1e-3, echo_t_send=0.5))),
            (f"telecath/{SESSION}/follower/tip", encode(TipState(
                session_id="a" * 16, seq=i, t_send=i * 1e-3, position_cm=(24.5, -3.6, 38.8 + i * 1e-3),
                direction=(1.0, 0.0, 0.0), measured=Joints(i * 0.1, 2.0, -3.0), command_seq=i))),
            (f"telecath/{SESSION}/follower/event", encode(Transition(
                site="follower", seq=i, t=i * 1e-3, from_mode="ENGAGED", to_mode="HOLD", reason="watchdog"))),
            (f"telecath/{SESSION}/follower/shape", encode(CatheterShape(
                session_id="a" * 16, seq=i, t_send=i * 1e-3, points_cm=[(16.5, -3.6, 38.8), (24.5, -3.6, 38.8)]))),
            (f"telecath/{SESSION}/tracker/tip", encode(TrackerSample(  # same stream name as follower/tip
                session_id="a" * 16, seq=i, t_send=i * 1e-3, t_measured=i * 1e-3 - 0.02,
                position_cm=(24.4, -3.5, 38.7 + i * 1e-3), rms_mm=0.87, source="sim:aurora"))),
        ]
    return out


def publish_all(zenoh_session, messages):
    """Publish every message, blocking on congestion: a busy machine must delay them, never drop them
    (a default publisher drops on a full queue, and the fixture then waited for messages never sent)."""
    publishers = {}
    for key, payload in messages:
        if key not in publishers:
            publishers[key] = zenoh_session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK,
                                                              reliability=zenoh.Reliability.RELIABLE)
        publishers[key].put(payload)
    return publishers


class Recorded(NamedTuple):
    path: Path
    messages: list[tuple[str, bytes]]  # (key, payload) as published
    status: dict  # the status queryable's reply
    published_ns: tuple[int, int]  # wall clock just before the first publication, and once all had arrived


@pytest.fixture
def recorded(zenoh_pair, tmp_path) -> Recorded:
    """A finished recording of 50 messages per stream, a status reply and a liveliness token's life."""
    a, b = zenoh_pair
    path = tmp_path / "run.mcap"
    status = {"site": "follower", "session": SESSION, "mode": "ENGAGED"}
    queryable = b.declare_queryable(f"telecath/{SESSION}/follower/status",
                                    lambda query: query.reply(query.key_expr, json.dumps(status)))
    messages = sample_messages(50)
    with SessionRecorder(a, SESSION, path, status_interval_s=0.05) as rec:
        token = b.liveliness().declare_token(f"telecath/{SESSION}/master/alive/0123456789abcdef")
        alive_key = f"telecath/{SESSION}/master/alive/0123456789abcdef"
        wait_until(lambda: rec.counts.get(alive_key, 0) >= 1, what="liveliness put")
        # The first publication may race the recorder's subscription reaching b: publish until one lands.
        probe = b.declare_publisher(f"telecath/{SESSION}/master/probe")
        wait_until(lambda: probe.put(b"probe") or rec.counts.get(f"telecath/{SESSION}/master/probe", 0) > 0,
                   what="subscription to reach the publisher")
        published_from = time.time_ns()
        publish_all(b, messages)
        token.undeclare()
        wait_until(lambda: rec.counts.get(alive_key, 0) >= 2, what="liveliness delete")
        wait_until(lambda: all(rec.counts.get(k, 0) >= 50 for k in {k for k, _ in messages}),
                   what="all messages", timeout=30.0)  # a loaded 2-core box drains slowly
        arrived_by = time.time_ns()
        wait_until(lambda: rec.counts.get(f"telecath/{SESSION}/follower/status", 0) >= 1, what="a status reply")
    queryable.undeclare()
    return Recorded(path, messages, status, (published_from, arrived_by))


def test_round_trip_keeps_every_payload_with_channels_schemas_and_times(recorded):
    path, messages, status, _ = recorded
    got = list(read_recording(path))
    for stream_key in {k for k, _ in messages}:
        recorded_payloads = [m.data for m in got if m.topic == stream_key]
        assert recorded_payloads == [p for k, p in messages if k == stream_key]
    by_kind = {m.kind for m in got}
    assert by_kind == {KIND_SAMPLE, KIND_LIVELINESS, KIND_STATUS, KIND_FOXGLOVE}  # + channels derived for Foxglove
    alive = [json.loads(m.data) for m in got if m.kind == KIND_LIVELINESS]
    assert [a["alive"] for a in alive] == [True, False]
    statuses = [json.loads(m.data) for m in got if m.kind == KIND_STATUS]
    assert statuses and statuses[0] == status
    log_times = [m.log_time_ns for m in got]
    assert all(m.publish_time_ns > 0 for m in got)
    assert log_times[0] <= log_times[-1]

    # A standard MCAP reader (seeking: summary, indexes) sees the same, with schemas per stream type.
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary.statistics.message_count == len(got)
        topics = {c.topic: c for c in summary.channels.values()}
        command = topics[f"telecath/{SESSION}/master/command"]
        assert command.message_encoding == "msgpack"
        schema = summary.schemas[command.schema_id]
        assert (schema.name, schema.encoding) == ("telecath.MasterCommand", "jsonschema")
        assert json.loads(schema.data) == json.loads(msgspec.json.encode(msgspec.json.schema(MasterCommand)))
        assert topics[f"telecath/{SESSION}/follower/status"].message_encoding == "json"
        decoded = [msgspec.msgpack.decode(msg.data) for _, ch, msg in reader.iter_messages(topics=[command.topic])]
        assert [d["seq"] for d in decoded] == list(range(1, 51))
        assert {s.name for s in summary.schemas.values()} >= {f"telecath.{t.__name__}" for t in STREAM_TYPES.values()}


def test_tracker_samples_are_labelled_and_decoded_as_their_own_type_not_the_followers_tip(recorded):
    with open(recorded.path, "rb") as f:
        summary = make_reader(f).get_summary()
    topics = {c.topic: c for c in summary.channels.values()}
    schema_of = {key: summary.schemas[topics[f"telecath/{SESSION}/{key}"].schema_id].name
                 for key in ("tracker/tip", "follower/tip")}
    assert schema_of == {"tracker/tip": "telecath.TrackerSample", "follower/tip": "telecath.TipState"}
    channels = summarize(recorded.path)["channels"]
    tracker, tip = channels[f"telecath/{SESSION}/tracker/tip"], channels[f"telecath/{SESSION}/follower/tip"]
    assert tracker["count"] == 50
    assert tracker["sample"]["source"] == "sim:aurora" and tracker["sample"]["t_measured"] == pytest.approx(-0.019)
    assert tip["sample"]["command_seq"] == 1


def test_summary_counts_rates_spans_and_decodes_a_sample(recorded):
    path, _, _, (published_from, arrived_by) = recorded
    summary = summarize(path)
    assert summary["complete"] and not summary["truncated"]
    assert summary["recording"]["session"] == SESSION
    command = summary["channels"][f"telecath/{SESSION}/master/command"]
    assert command["count"] == 50
    assert command["sample"]["seq"] == 1 and command["sample"]["setpoint"] == [0.1, 2.0, -3.0]
    # The span is the one between the first and the last command's receive (log) times ...
    log_ns = [m.log_time_ns for m in read_recording(path) if m.topic == f"telecath/{SESSION}/master/command"]
    assert (command["first_ns"], command["last_ns"]) == (min(log_ns), max(log_ns))
    assert command["span_s"] == pytest.approx((max(log_ns) - min(log_ns)) / 1e9, abs=1e-6)
    # ... all received while the fixture published them: after the first put, before all had arrived.
    assert published_from <= command["first_ns"] < command["last_ns"] <= arrived_by
    assert 0 < command["span_s"] <= (arrived_by - published_from) / 1e9
    assert command["first"] < command["last"]
    assert command["rate_hz"] == pytest.approx(49 / command["span_s"], rel=1e-3)
    assert summary["messages"] == sum(ch["count"] for ch in summary["channels"].values())


def test_a_file_cut_anywhere_reads_as_a_prefix(recorded, tmp_path):
    """What a SIGKILL leaves (a file cut at any byte) reads up to its last complete record."""
    path = recorded.path
    data = path.read_bytes()
    full = [(m.topic, m.data) for m in read_recording(path)]
    cut_file = tmp_path / "cut.mcap"
    previous = 0
    for cut in range(16, len(data), max(1, len(data) // 97)):
        cut_file.write_bytes(data[:cut])
        recording = read_recording(cut_file)
        got = [(m.topic, m.data) for m in recording]
        assert got == full[:len(got)]
        assert len(got) >= previous
        assert not recording.info.complete
        previous = len(got)
    assert previous > 0


def test_a_live_file_after_flush_holds_everything_published_before_it(zenoh_pair, tmp_path):
    """Snapshot the file while the recorder runs (= a SIGKILL right then): nothing flushed is lost."""
    a, b = zenoh_pair
    path = tmp_path / "live.mcap"
    messages = sample_messages(30)
    with SessionRecorder(a, SESSION, path, flush_interval_s=60.0, status_interval_s=0) as rec:
        probe = b.declare_publisher(f"telecath/{SESSION}/master/probe")
        wait_until(lambda: probe.put(b"p") or rec.message_count > 0, what="subscription")
        publish_all(b, messages)
        wait_until(lambda: rec.message_count >= rec.counts.get(f"telecath/{SESSION}/master/probe", 0) + len(messages),
                   what="all received")
        assert rec.flush()
        snapshot = tmp_path / "snapshot.mcap"
        snapshot.write_bytes(path.read_bytes())
        recording = read_recording(snapshot)
        got = [(m.topic, m.data) for m in recording if not m.topic.endswith("/probe") and m.kind != KIND_FOXGLOVE]
        assert got == messages
        assert not recording.info.complete
        # The generic streaming reader reads it too, ending with EndOfFile where the footer would be.
        with open(snapshot, "rb") as f:
            generic = []
            with pytest.raises(EndOfFile):
                for _, channel, message in NonSeekingReader(f).iter_messages(log_time_order=False):
                    generic.append((channel.topic, message.data, channel.metadata.get("kind")))
        assert [g[:2] for g in generic if not g[0].endswith("/probe") and g[2] != KIND_FOXGLOVE] == messages
        # Repair makes a finished file that seeking readers index.
        repaired = tmp_path / "repaired.mcap"
        summary = repair(snapshot, repaired)
        assert summary["complete"] and summary["messages"] == len(generic)
        with open(repaired, "rb") as f:
            reader = make_reader(f)
            assert reader.get_summary().statistics.message_count == len(generic)
            assert [(c.topic, m.data, c.metadata.get("kind"))  # the Foxglove channels derived afresh, identical
                    for _, c, m in reader.iter_messages(log_time_order=False)] == generic


class _ReadOnlySpy:
    """A Zenoh session stand-in that fails any call that could publish, answer or assert presence."""

    def __init__(self, real):
        self._real = real
        self.calls: list[str] = []

    def __getattr__(self, name):
        if name in ("put", "delete", "declare_publisher", "declare_queryable", "declare_querier"):
            raise AssertionError(f"recorder called session.{name}")
        self.calls.append(name)
        return getattr(self._real, name)

    def liveliness(self):
        spy = self

        class _Liveliness:
            def declare_subscriber(self, *args, **kwargs):
                spy.calls.append("liveliness.declare_subscriber")
                return spy._real.liveliness().declare_subscriber(*args, **kwargs)

            def declare_token(self, *args, **kwargs):
                raise AssertionError("recorder declared a liveliness token")

        return _Liveliness()


def test_the_recorder_only_subscribes_and_queries(zenoh_pair, tmp_path):
    a, b = zenoh_pair
    spy = _ReadOnlySpy(a)
    with SessionRecorder(spy, SESSION, tmp_path / "ro.mcap", status_interval_s=0.01) as rec:
        pub = b.declare_publisher(f"telecath/{SESSION}/master/heartbeat")
        payload = encode(Heartbeat(site="master", session_id="x", seq=1, t_send=0.0))
        wait_until(lambda: pub.put(payload) or rec.message_count > 0, what="a recorded heartbeat")
        wait_until(lambda: spy.calls.count("get") >= 2, what="status polls")
    assert set(spy.calls) <= {"declare_subscriber", "liveliness.declare_subscriber", "get", "zid"}


def test_publish_recording_replays_samples_under_a_new_session(recorded, zenoh_pair):
    path = recorded.path
    a, b = zenoh_pair
    collector = SampleCollector()
    received = collector.samples
    sub = b.declare_subscriber("telecath/**", collector)
    progress = []
    result = publish_recording(a, path, target_session="fresh", speed=1000.0, wait_for_subscribers_s=5.0,
                               on_progress=lambda done, total: progress.append((done, total)))
    expected = [(retarget_key(m.topic, "fresh"), m.data) for m in read_recording(path) if m.kind == KIND_SAMPLE]
    assert result["published"] == result["total"] == len(expected)
    wait_until(lambda: len(received) >= len(expected), what="replayed samples")
    sub.undeclare()
    for key in {k for k, _ in expected}:
        assert [p for k, p in received if k == key] == [p for k, p in expected if k == key]
    assert all(k.startswith("telecath/fresh/") for k, _ in received)
    assert not any("/alive/" in k or k.endswith("/status") for k, _ in received)
    assert progress[-1] == (len(expected), len(expected))


def test_publish_rejects_bad_speed_and_session(recorded, zenoh_pair):
    path = recorded.path
    a, _ = zenoh_pair
    for speed in (0.0, -1.0, float("inf"), float("nan")):
        with pytest.raises(UserError, match="--speed"):
            publish_recording(a, path, speed=speed)
    with pytest.raises(UserError, match="session name"):
        publish_recording(a, path, target_session="bad/name")


def test_retarget_key():
    assert retarget_key("telecath/lab1/master/command", "replay") == "telecath/replay/master/command"
    assert retarget_key("telecath/lab1/master/command", None) == "telecath/lab1/master/command"
    assert retarget_key("other/x", "replay") == "other/x"


# ----------------------------------------------------------------------------- CLI errors

def _error(capsys, *argv: str) -> str:
    assert main(list(argv)) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("telecath: error: ") and "\n" not in err, err
    return err


def test_replay_errors_are_one_line(capsys, tmp_path, recorded):
    path = recorded.path
    assert "no such file" in _error(capsys, "replay", str(tmp_path / "missing.mcap"))
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"definitely not mcap" * 10)
    assert "not an MCAP file" in _error(capsys, "replay", str(junk))
    damaged = tmp_path / "damaged.mcap"
    data = bytearray(path.read_bytes())
    with open(path, "rb") as f:
        chunk = max(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_length)
    middle = chunk.chunk_start_offset + chunk.chunk_length // 2
    for i in range(middle - 8, middle + 8):  # scribble over a chunk's compressed body: the CRC catches it
        data[i] ^= 0x5A
    damaged.write_bytes(bytes(data))
    assert "corrupt MCAP file" in _error(capsys, "replay", str(damaged))
    for bad in ("0", "-2", "fast", "inf"):
        assert "--speed" in _error(capsys, "replay", str(path), "--publish", "--speed", bad)
    assert "only apply with --publish" in _error(capsys, "replay", str(path), "--session", "x")
    assert "--publish needs --connect" in _error(capsys, "replay", str(path), "--publish")


def test_replay_summary_json(capsys, recorded):
    path = recorded.path
    assert main(["replay", str(path), "--summary", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["channels"][f"telecath/{SESSION}/follower/state"]["count"] == 50
    assert main(["replay", str(path)]) == 0
    out = capsys.readouterr().out
    assert "master/command" in out and "msgpack" in out and "complete" in out


def test_record_errors_are_one_line(capsys, tmp_path, endpoint):
    existing = tmp_path / "exists.mcap"
    existing.write_bytes(b"x")
    assert "needs --connect" in _error(capsys, "record", "--session", "s", "--out", str(tmp_path / "a.mcap"))
    assert "already exists" in _error(capsys, "record", "--out", str(existing), "--listen", endpoint)
    assert "FILE.mcap" in _error(capsys, "record", "--out", str(tmp_path / "a.txt"), "--listen", endpoint)
    assert "does not exist" in _error(capsys, "record", "--out", str(tmp_path / "no" / "a.mcap"),
                                      "--listen", endpoint)
    assert "--flush-interval" in _error(capsys, "record", "--out", str(tmp_path / "a.mcap"), "--listen", endpoint,
                                        "--flush-interval", "0")
    assert "session name" in _error(capsys, "record", "--session", "a/b", "--out", str(tmp_path / "a.mcap"),
                                    "--listen", endpoint)


def test_a_file_missing_only_its_closing_magic_is_not_complete(recorded, tmp_path):
    path = recorded.path
    data = path.read_bytes()
    cut_file = tmp_path / "nearly.mcap"
    for missing in range(1, 8):
        cut_file.write_bytes(data[:-missing])
        recording = read_recording(cut_file)
        assert len(list(recording)) == len(list(read_recording(path)))
        assert not recording.info.complete
    whole = read_recording(path)
    list(whole)
    assert whole.info.complete


# ----------------------------------------------------------------------------- durability: fsync

class FakeClock:
    """A monotonic clock that moves only when told to (it schedules the recorder's flushes and fsyncs)."""

    def __init__(self, t: float = 1000.0):
        self.t = t

    def __call__(self) -> float:
        return self.t

    def advance(self, dt: float) -> None:
        self.t += dt


class FsyncSpy:
    """Stands in for ``os.fsync``: keeps the size of ``path`` at each fsync of it, counts the others."""

    def __init__(self, path: Path, real=os.fsync):
        self.path = path
        self.sizes: list[int] = []  # file size at each fsync of the recording
        self.snapshots: list[bytes] = []  # the file's bytes at each of them (what a power loss then keeps)
        self.other = 0  # fsyncs of anything else (the directory)
        self._real = real

    def __call__(self, fd: int) -> None:
        st = os.fstat(fd)
        if self.path.exists() and os.path.samestat(st, os.stat(self.path)):
            self.sizes.append(st.st_size)
            self.snapshots.append(self.path.read_bytes()[:st.st_size])
        else:
            self.other += 1
        self._real(fd)


def matched_publisher(session, key: str, timeout: float = 10.0):
    """A publisher on ``key`` once a subscriber (the recorder's) matches it, so a single put is delivered."""
    pub = session.declare_publisher(key)
    wait_until(lambda: pub.matching_status.matching, timeout=timeout, what=f"a subscriber on {key}")
    return pub


def test_fsync_follows_the_interval_right_after_a_flush_and_at_close(zenoh_pair, tmp_path, monkeypatch):
    """fsync_interval 3, flush_interval 1 (fake clock): an fsync at start, every third flush that wrote
    something, none when nothing is new, one after the footer; each synced size reads whole."""
    a, b = zenoh_pair
    path = tmp_path / "sync.mcap"
    spy = FsyncSpy(path)
    monkeypatch.setattr(os, "fsync", spy)
    clock = FakeClock()
    key = f"telecath/{SESSION}/master/heartbeat"
    rec = SessionRecorder(a, SESSION, path, flush_interval_s=1.0, fsync_interval_s=3.0, status_interval_s=0,
                          clock=clock).start()
    try:
        assert len(spy.sizes) == 1 and spy.other == 1  # the header, and the directory's entry of the file
        pub = matched_publisher(b, key)
        synced_counts = []  # heartbeats in the file at each fsync after the first
        for step in range(1, 10):
            if step <= 6:  # steps 7-9 publish nothing: no fsync though the interval has passed
                pub.put(encode(Heartbeat(site="master", session_id="x", seq=step, t_send=float(step))))
                wait_until(lambda: rec.counts.get(key, 0) == step, what=f"heartbeat {step} drained")
            fsyncs_before = len(spy.sizes)
            clock.advance(1.0)
            wait_until(lambda: rec.flushes == step, what=f"flush {step}")
            if len(spy.sizes) > fsyncs_before:
                synced_counts.append(rec.counts[key])
            assert rec.fsyncs == len(spy.sizes)
        assert synced_counts == [3, 6]  # at t = 3 and t = 6 s
    finally:
        rec.close()
    assert len(spy.sizes) == 4 and rec.fsyncs == 4  # + the finished file
    assert spy.sizes[-1] == path.stat().st_size == rec.synced_bytes
    assert spy.sizes == sorted(spy.sizes)
    # What each fsync made durable (a power loss right after it) reads whole: it ends at a record boundary
    # and holds every message drained before the flush it followed.
    cut = tmp_path / "power-cut.mcap"
    for size, snapshot, expected in zip(spy.sizes[1:3], spy.snapshots[1:3], synced_counts):
        cut.write_bytes(snapshot[:size])
        recording = read_recording(cut)
        seqs = [msgspec.msgpack.decode(m.data)["seq"] for m in recording if m.topic == key]
        assert seqs == list(range(1, expected + 1))
        assert recording.info.valid_bytes == size and not recording.info.complete
        # A power cut may also leave a tail of zeros after the synced bytes: they read as nothing.
        cut.write_bytes(snapshot[:size] + b"\0" * 4096)
        assert [msgspec.msgpack.decode(m.data)["seq"] for m in read_recording(cut) if m.topic == key] == seqs
    finished = read_recording(path)
    assert len([m for m in finished if m.topic == key]) == 6 and finished.info.complete
    assert finished.info.valid_bytes == finished.info.size_bytes == path.stat().st_size
    assert finished.info.metadata["telecath.observe.recording"]["fsync_interval_s"] == "3.0"


def test_fsync_interval_zero_syncs_every_flush_that_wrote_something(zenoh_pair, tmp_path, monkeypatch):
    a, b = zenoh_pair
    path = tmp_path / "every.mcap"
    spy = FsyncSpy(path)
    monkeypatch.setattr(os, "fsync", spy)
    key = f"telecath/{SESSION}/master/heartbeat"
    with SessionRecorder(a, SESSION, path, flush_interval_s=60.0, fsync_interval_s=0, status_interval_s=0) as rec:
        pub = matched_publisher(b, key)
        for seq in (1, 2):
            pub.put(encode(Heartbeat(site="master", session_id="x", seq=seq, t_send=0.0)))
            wait_until(lambda: rec.counts.get(key, 0) == seq, what="heartbeat drained")
            assert rec.flush()
            assert len(spy.sizes) == 1 + seq and spy.sizes[-1] == rec.bytes_written
        assert rec.flush()  # nothing new: no fsync
        assert len(spy.sizes) == 3
    assert len(spy.sizes) == 4 and spy.sizes[-1] == path.stat().st_size


def test_fsync_never_makes_no_fsync_call(zenoh_pair, tmp_path, monkeypatch):
    a, b = zenoh_pair
    path = tmp_path / "tmpfs.mcap"
    spy = FsyncSpy(path)
    monkeypatch.setattr(os, "fsync", spy)
    key = f"telecath/{SESSION}/master/heartbeat"
    with SessionRecorder(a, SESSION, path, flush_interval_s=0.05, fsync_interval_s=None, status_interval_s=0) as rec:
        matched_publisher(b, key).put(encode(Heartbeat(site="master", session_id="x", seq=1, t_send=0.0)))
        wait_until(lambda: rec.counts.get(key, 0) == 1, what="heartbeat drained")
        assert rec.flush()
    assert spy.sizes == [] and spy.other == 0 and rec.fsyncs == 0 and rec.synced_bytes == 0
    recording = read_recording(path)
    assert len([m for m in recording if m.kind != KIND_FOXGLOVE]) == 1 and recording.info.metadata["telecath.observe.recording"][
        "fsync_interval_s"] == "never"


def test_bad_fsync_intervals_and_gap_thresholds_are_refused(zenoh_pair, tmp_path, capsys, endpoint):
    a, _ = zenoh_pair
    for bad in (-1.0, float("inf"), float("nan")):
        with pytest.raises(UserError, match="fsync interval"):
            SessionRecorder(a, SESSION, tmp_path / "x.mcap", fsync_interval_s=bad)
        with pytest.raises(UserError, match="gap threshold"):
            SessionRecorder(a, SESSION, tmp_path / "x.mcap", gap_threshold_s=bad)
    assert parse_fsync_interval("never") is None and parse_fsync_interval(" NEVER ") is None
    assert parse_fsync_interval("0") == 0.0 and parse_fsync_interval("250ms") == 0.25
    assert parse_fsync_interval("2s") == 2.0
    for bad in ("soon", "-1s", "1e999", ""):
        err = _error(capsys, "record", "--out", str(tmp_path / "a.mcap"), "--listen", endpoint,
                     f"--fsync-interval={bad}")
        assert "--fsync-interval" in err and "never" in err
    assert "--gap-threshold" in _error(capsys, "record", "--out", str(tmp_path / "a.mcap"), "--listen", endpoint,
                                       "--gap-threshold=-1")
    assert not (tmp_path / "a.mcap").exists()


# ----------------------------------------------------------------------------- gap markers

def control_messages(first: int, n: int) -> list[tuple[str, bytes]]:
    """``n`` command + feedback pairs from seq ``first`` (only these control streams count for gaps)."""
    return [(k, p) for k, p in sample_messages(first + n - 1)[len(sample_messages(1)) * (first - 1):]
            if k.endswith(("/master/command", "/follower/feedback"))]


def test_a_silence_of_the_control_streams_is_marked_with_its_bounds(zenoh_pair, tmp_path, capsys):
    a, b = zenoh_pair
    path = tmp_path / "gap.mcap"
    command_key, feedback_key = f"telecath/{SESSION}/master/command", f"telecath/{SESSION}/follower/feedback"
    heartbeat_key = f"telecath/{SESSION}/master/heartbeat"
    with SessionRecorder(a, SESSION, path, status_interval_s=0, gap_threshold_s=0.5) as rec:
        pubs = {key: matched_publisher(b, key) for key in (command_key, feedback_key, heartbeat_key)}

        def burst(first: int, n: int) -> None:
            for key, payload in control_messages(first, n):
                pubs[key].put(payload)
            wait_until(lambda: rec.counts.get(command_key, 0) == first + n - 1
                       and rec.counts.get(feedback_key, 0) == first + n - 1, what="the burst drained")

        burst(1, 20)
        time.sleep(0.1)  # a pause under the threshold: no marker
        burst(21, 20)
        # The silence under test: ~1 s with nothing on command/feedback (a heartbeat does not end it).
        pubs[heartbeat_key].put(encode(Heartbeat(site="master", session_id="x", seq=1, t_send=0.0)))
        time.sleep(1.0)
        burst(41, 20)
        assert len(rec.gaps) == 1 and rec.stats()["gaps"] == 1
    messages = list(read_recording(path))
    control = [m for m in messages if m.topic in (command_key, feedback_key)]
    # The gap lies between the 80th and the 81st control message received (index 79 and 80).
    before, after = control[79], control[80]
    assert msgspec.msgpack.decode(before.data)["seq"] == 40 and msgspec.msgpack.decode(after.data)["seq"] == 41
    markers = [m for m in messages if m.kind == KIND_GAP]
    assert [m.topic for m in markers] == [gap_topic(SESSION)] == [f"telecath/{SESSION}/@recorder/gap"]
    gap = json.loads(markers[0].data)
    assert gap["reason"] == "silence" and gap["streams"] == ["command", "feedback"]
    assert (gap["start_ns"], gap["end_ns"]) == (before.log_time_ns, after.log_time_ns)
    assert gap["duration_s"] == pytest.approx((after.log_time_ns - before.log_time_ns) / 1e9, abs=1e-6)
    assert gap["duration_s"] >= 1.0
    assert {gap["last_topic"], gap["next_topic"]} <= {command_key, feedback_key}
    assert markers[0].log_time_ns == gap["end_ns"]
    # A marker sits in file order just before the sample that ended the gap.
    index = messages.index(markers[0])
    assert messages[index + 1] == after
    # summarize (telecath replay FILE) lists it; the seeking reader sees the marker's schema.
    summary = summarize(path)
    assert len(summary["gaps"]) == 1
    listed = summary["gaps"][0]
    assert (listed["reason"], listed["start_ns"], listed["end_ns"]) == ("silence", before.log_time_ns,
                                                                        after.log_time_ns)
    assert listed["start"] < listed["end"] and listed["topic"] == gap_topic(SESSION)
    assert summary["channels"][gap_topic(SESSION)]["kind"] == KIND_GAP
    with open(path, "rb") as f:
        s = make_reader(f).get_summary()
        channel = next(c for c in s.channels.values() if c.topic == gap_topic(SESSION))
        assert s.schemas[channel.schema_id].name == "telecath.RecorderGap"
    assert main(["replay", str(path)]) == 0
    out = capsys.readouterr().out
    assert "1 gap marked by the recorder" in out and "silence: nothing heard on command/feedback" in out
    # A repaired copy keeps the marker (and its schema).
    assert repair(path, tmp_path / "repaired.mcap")["gaps"] == summary["gaps"]


def test_a_site_token_gone_and_back_is_marked(zenoh_pair, tmp_path):
    a, b = zenoh_pair
    path = tmp_path / "alive.mcap"
    first, second = f"telecath/{SESSION}/follower/alive/{'1' * 16}", f"telecath/{SESSION}/follower/alive/{'2' * 16}"
    with SessionRecorder(a, SESSION, path, status_interval_s=0) as rec:
        token = b.liveliness().declare_token(first)
        wait_until(lambda: rec.counts.get(first, 0) == 1, what="the token")
        token.undeclare()
        wait_until(lambda: rec.counts.get(first, 0) == 2, what="the token gone")
        token = b.liveliness().declare_token(second)  # the site restarted: a new token
        wait_until(lambda: rec.counts.get(second, 0) == 1, what="the new token")
        wait_until(lambda: len(rec.gaps) == 1, what="a gap marker")
        token.undeclare()  # gone at the end and not back: no marker
        wait_until(lambda: rec.counts.get(second, 0) == 2, what="the new token gone")
    messages = list(read_recording(path))
    gone = [m for m in messages if m.topic == first][1]
    back = [m for m in messages if m.topic == second][0]
    assert json.loads(gone.data)["alive"] is False and json.loads(back.data)["alive"] is True
    gaps = summarize(path)["gaps"]
    assert len(gaps) == 1
    gap = gaps[0]
    assert (gap["reason"], gap["site"], gap["gone"], gap["back"]) == ("liveliness", "follower", first, second)
    assert (gap["start_ns"], gap["end_ns"]) == (gone.log_time_ns, back.log_time_ns)
    assert gap["duration_s"] == pytest.approx((back.log_time_ns - gone.log_time_ns) / 1e9, abs=1e-6)


def test_no_gap_marker_without_a_silence(recorded):
    summary = summarize(recorded.path)
    assert summary["gaps"] == []
    assert not any(m.kind == KIND_GAP for m in read_recording(recorded.path))
