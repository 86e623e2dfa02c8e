"""A recording split into parts (``split_interval_s`` / ``--split-minutes``): every part a complete MCAP
file, and every reader of this project reading the set whole (each sample once, in order), from its
first file or its directory. No Zenoh: the recorder's callbacks are fed directly with a fake clock
(tests/observe/test_recorder_memory.py)."""

from __future__ import annotations

import json

import pytest
import zenoh
from mcap.reader import make_reader

from telecath.cli import main
from telecath.cli.record import parse_max_backlog_mb, parse_split_minutes
from telecath.core.errors import UserError
from telecath.observe.recording import (
    KIND_FOXGLOVE,
    KIND_GAP,
    KIND_LIVELINESS,
    KIND_SAMPLE,
    RECORDING_METADATA,
    SessionRecorder,
    convert_for_foxglove,
    part_path,
    publish_recording,
    read_recording,
    recording_parts,
    repair,
    summarize,
)
from tests.observe.test_recorder_memory import (
    FLUSH_S,
    SESSION,
    Clocks,
    FakeSample,
    FakeZenoh,
    chunk_samples,
    fake_clocks,
)

SPLIT_S = 5.0  # a part every 10 chunks
CHUNKS = 25  # 12.5 s: parts at 0, 5 and 10 s
SILENT_CHUNKS = range(9, 12)  # no command/feedback: a silence gap that starts in part 1 and ends in part 2
TOKEN = f"telecath/{SESSION}/master/alive/0123456789abcdef"


@pytest.fixture
def clocks(monkeypatch) -> Clocks:
    return fake_clocks(monkeypatch)


class FakeLiveliness(FakeSample):
    def __init__(self, key: str, alive: bool):
        super().__init__(key, b"")
        self.kind = zenoh.SampleKind.PUT if alive else zenoh.SampleKind.DELETE


def record_split(path, clocks: Clocks, chunks: int = CHUNKS, close: bool = True, **kwargs) -> tuple[SessionRecorder,
                                                                                                      list]:
    """Record ``chunks`` chunks of the synthetic session, a token present from the start, gone in chunks
    18-19; returns the recorder and the (topic, payload, receive ns) fed, in order."""
    recorder = SessionRecorder(FakeZenoh(), SESSION, path, status_interval_s=0, clock=clocks,
                               split_interval_s=SPLIT_S, **kwargs)
    recorder.start()
    fed = []
    for i in range(chunks):
        events = [(TOKEN, None, True)] if i in (0, 20) else [(TOKEN, None, False)] if i == 18 else []
        for key, payload in chunk_samples(i):
            if i in SILENT_CHUNKS and key.rsplit("/", 1)[-1] in ("command", "feedback"):
                continue
            if not key.endswith("/status"):
                events.append((key, payload, None))
        for key, payload, alive in events:
            clocks.wall_ns += int(FLUSH_S * 1e9) // len(events)  # 0.5 s of receive times per chunk
            if alive is None:
                recorder._on_sample(FakeSample(key, payload))
                fed.append((key, payload, clocks.wall_ns))
            else:
                recorder._on_liveliness(FakeLiveliness(key, alive))
                fed.append((key, json.dumps({"key": key, "alive": alive}).encode(), clocks.wall_ns))
        clocks.monotonic_s += FLUSH_S
        assert recorder.flush(30.0)
    if close:
        recorder.close()
        assert recorder.error is None
    return recorder, fed


def received(messages) -> list[tuple[str, bytes, int]]:
    return [(m.topic, m.data, m.log_time_ns) for m in messages if m.kind in (KIND_SAMPLE, KIND_LIVELINESS)]


def test_every_part_is_a_complete_mcap_file_named_after_the_first(tmp_path, clocks):
    first = tmp_path / "run.mcap"
    recorder, fed = record_split(first, clocks)
    names = [p.name for p in recorder.parts]
    assert names == ["run.mcap", "run.part0002.mcap", "run.part0003.mcap"]
    assert sorted(p.name for p in tmp_path.iterdir()) == names
    ids = set()
    for number, part in enumerate(recorder.parts, start=1):
        assert part == part_path(first, number)
        with open(part, "rb") as f:  # mcap's own seeking reader: summary, chunk indexes, every message
            reader = make_reader(f)
            summary = reader.get_summary()
            assert summary is not None and summary.chunk_indexes and summary.statistics.message_count > 0
            assert sum(1 for _ in reader.iter_messages()) == summary.statistics.message_count
            metadata = {m.name: m.metadata for m in reader.iter_metadata()}[RECORDING_METADATA]
        assert metadata["part"] == str(number) and metadata["session"] == SESSION
        ids.add(metadata["recording_id"])
        # The tokens present when the part began: the master's in part 2, not in part 3 (gone in chunks 18-19).
        assert json.loads(metadata["alive_at_start"]) == {1: [], 2: [TOKEN], 3: []}[number]
    assert ids == {recorder.recording_id}
    stats = recorder.stats()
    assert stats["parts"] == [str(p) for p in recorder.parts]
    assert stats["bytes"] == sum(p.stat().st_size for p in recorder.parts) == stats["synced_bytes"]


def test_a_split_set_reads_back_whole_from_its_first_file_or_its_directory(tmp_path, clocks):
    first = tmp_path / "run.mcap"
    recorder, fed = record_split(first, clocks)
    for path in (first, tmp_path):
        recording = read_recording(path)
        messages = list(recording)
        assert received(messages) == fed  # every sample once, in order
        assert recording.info.complete and not recording.info.truncated
        assert recording.info.parts == [str(p) for p in recorder.parts]
        assert recording_parts(path) == recorder.parts
    # A later part alone is itself.
    assert recording_parts(recorder.parts[1]) == [recorder.parts[1]]
    # Gap markers are right across the parts: the silence from part 1 into part 2, the token gone and back.
    gaps = [json.loads(m.data) for m in read_recording(first) if m.kind == KIND_GAP]
    control = [ns for key, _, ns in fed if key.rsplit("/", 1)[-1] in ("command", "feedback")]
    jump = max(range(1, len(control)), key=lambda k: control[k] - control[k - 1])
    assert [g["reason"] for g in gaps] == ["silence", "liveliness"]
    assert (gaps[0]["start_ns"], gaps[0]["end_ns"]) == (control[jump - 1], control[jump])
    assert gaps[1]["gone"] == gaps[1]["back"] == TOKEN
    with open(recorder.parts[0], "rb") as f:
        part1_end = make_reader(f).get_summary().statistics.message_end_time
    assert gaps[0]["start_ns"] <= part1_end < gaps[0]["end_ns"]  # it spans the split


def test_summary_repair_conversion_replay_and_the_cli_read_the_whole_set(tmp_path, clocks, capsys):
    first = tmp_path / "rec" / "run.mcap"
    first.parent.mkdir()
    recorder, fed = record_split(first, clocks)
    summary = summarize(first)
    assert summary["parts"] == [str(p) for p in recorder.parts] and summary["complete"]
    counts = {}
    for topic, _, _ in fed:
        counts[topic] = counts.get(topic, 0) + 1
    assert {t: summary["channels"][t]["count"] for t in counts} == counts
    assert [g["reason"] for g in summary["gaps"]] == ["silence", "liveliness"]

    for rewrite in (repair, convert_for_foxglove):
        out = tmp_path / f"{rewrite.__name__}.mcap"
        assert rewrite(tmp_path / "rec", out)["parts"] == [str(out)]  # one finished file
        messages = list(read_recording(out))
        assert received(messages) == fed
        assert any(m.kind == KIND_FOXGLOVE for m in messages)
        assert [json.loads(m.data)["reason"] for m in messages if m.kind == KIND_GAP] == ["silence", "liveliness"]

    published = []

    class FakePublisher:
        def __init__(self, key):
            self.key = key

        def put(self, data):
            published.append((self.key, data))

        def undeclare(self):
            pass

    class PublishingSession:
        def declare_publisher(self, key, **kwargs):
            return FakePublisher(key)

    result = publish_recording(PublishingSession(), first, speed=1e6)
    samples = [(topic, data) for topic, data, _ in fed if "/alive/" not in topic]
    assert published == samples and result["total"] == len(samples)

    assert main(["replay", str(tmp_path / "rec"), "--json"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["parts"] == summary["parts"] and out["messages"] == summary["messages"]


def test_a_killed_recorder_leaves_complete_parts_and_a_truncated_last_one(tmp_path, clocks):
    first = tmp_path / "run.mcap"
    recorder, fed = record_split(first, clocks, chunks=23, close=False)
    last = recorder.parts[-1]
    kept = last.read_bytes()  # what a SIGKILL leaves: the last part flushed, without summary and footer
    recorder.close()
    last.write_bytes(kept)
    recording = read_recording(first)
    got = received(recording)
    assert recording.info.truncated and not recording.info.complete
    assert got == fed  # everything was flushed before the "kill"


def test_a_missing_part_is_an_error_and_a_stale_part_of_an_earlier_recording_is_not_read(tmp_path, clocks):
    first = tmp_path / "run.mcap"
    recorder, _ = record_split(first, clocks)
    stale = recorder.parts[2].read_bytes()
    _, fed = record_split(first, clocks, chunks=15, overwrite=True)  # a shorter one over it: two parts
    part_path(first, 3).write_bytes(stale)  # a part 3 of the earlier recording
    assert received(read_recording(first)) == fed
    recorder, _ = record_split(first, clocks, overwrite=True)  # three parts again
    part_path(first, 2).unlink()
    with pytest.raises(UserError, match="run.part0002.mcap: missing: part 2 of the recording"):
        read_recording(first)
    (tmp_path / "other.mcap").write_bytes(first.read_bytes())
    with pytest.raises(UserError, match="holds 2 recordings"):
        read_recording(tmp_path)
    (tmp_path / "empty").mkdir()
    with pytest.raises(UserError, match="no recording"):
        read_recording(tmp_path / "empty")


def test_bad_split_values_are_one_line_errors(tmp_path, capsys, endpoint):
    assert parse_split_minutes("10", 0.5) == 600.0 and parse_split_minutes("0.5", 0.5) == 30.0
    assert parse_split_minutes("0", 0.5) is None
    for bad in ("soon", "-1", "nan", "inf", ""):
        assert main(["record", "--out", str(tmp_path / "a.mcap"), "--listen", endpoint,
                     f"--split-minutes={bad}"]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("telecath: error: --split-minutes: expected a number of minutes") and "\n" not in err
    assert main(["record", "--out", str(tmp_path / "a.mcap"), "--listen", endpoint, "--split-minutes", "0.001"]) == 2
    err = capsys.readouterr().err.strip()
    assert "--split-minutes" in err and "shorter than --flush-interval" in err and "\n" not in err
    for bad in ("lots", "0", "0.01", "-4", "nan", "inf"):
        assert main(["record", "--out", str(tmp_path / "a.mcap"), "--listen", endpoint,
                     f"--max-backlog-mb={bad}"]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("telecath: error: --max-backlog-mb: expected a number of MB >= 0.1") and "\n" not in err
    assert parse_max_backlog_mb("4") == 4_000_000 and parse_max_backlog_mb(" 0.5 ") == 500_000
    assert not (tmp_path / "a.mcap").exists()
    for bad in (0.1, float("nan"), float("inf"), -5.0):
        with pytest.raises(UserError, match="split interval"):
            SessionRecorder(FakeZenoh(), SESSION, tmp_path / "x.mcap", split_interval_s=bad)
    with pytest.raises(UserError, match="max backlog"):
        SessionRecorder(FakeZenoh(), SESSION, tmp_path / "x.mcap", max_backlog_bytes=0)
    part_path(tmp_path / "x.mcap", 2).write_bytes(b"")
    with pytest.raises(UserError, match=r"x.part0002.mcap: a part of an earlier recording"):
        SessionRecorder(FakeZenoh(), SESSION, tmp_path / "x.mcap", overwrite=False)
