"""``telecath record`` / ``telecath replay`` against a real follower + master pair (issue 7, item 4).

The recorder is a separate process connected to the follower's loopback endpoint. It is
SIGKILLed mid-run and the file is read, also as a power cut right then would leave it (cut at
the last fsync the recorder reported); a second recorder is stopped with SIGTERM and must
leave a finished file; the killed file is summarized and re-published into a fresh session.
A third recorder, on a test-owned endpoint, records a silence and a site token gone and back
(issue 13, item 10), which ``telecath replay`` lists as gaps.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import NamedTuple

import pytest
from mcap.exceptions import EndOfFile
from mcap.reader import NonSeekingReader, make_reader

from telecath.core.errors import UserError
from telecath.core.joints import Joints
from telecath.core.messages import MasterCommand, decoder_for, encode
from telecath.observe.foxglove_mcap import KIND_FOXGLOVE
from telecath.observe.recording import (
    KIND_GAP,
    KIND_LIVELINESS,
    KIND_SAMPLE,
    KIND_STATUS,
    gap_topic,
    read_recording,
    retarget_key,
)
from tests.conftest import REPO, SiteProcess, last_json_line, run_cli
from tests.telecath.test_recording import SampleCollector
from tests.telecath.test_recording import wait_until as _wait_until
from transport.session import TransportConfig, open_session

pytestmark = pytest.mark.integration

SESSION = "rec"
STREAMS = {f"telecath/{SESSION}/master/command", f"telecath/{SESSION}/follower/feedback",
           f"telecath/{SESSION}/follower/state", f"telecath/{SESSION}/master/heartbeat",
           f"telecath/{SESSION}/follower/heartbeat", f"telecath/{SESSION}/follower/tip",
           f"telecath/{SESSION}/follower/shape"}


def wait_until(predicate, timeout=20.0, what="condition"):
    return _wait_until(predicate, timeout=timeout, what=what, poll_s=0.05)


def start_recorder(endpoint: str, out, *extra: str, session: str = SESSION) -> subprocess.Popen:
    argv = [sys.executable, "-m", "telecath.cli", "record", "--session", session, "--out", str(out),
            "--connect", endpoint, *extra]
    return subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))


def messages_in(path):
    """The file's messages so far, or None while it has no header yet."""
    try:
        return list(read_recording(path))
    except UserError:
        return None


def recorded_span_s(path, topic: str) -> float:
    msgs = [m for m in (messages_in(path) or []) if m.topic == topic]
    return (msgs[-1].log_time_ns - msgs[0].log_time_ns) / 1e9 if len(msgs) > 1 else 0.0


@pytest.fixture(scope="module")
def sites(tmp_path_factory):
    from transport.ports import free_tcp_port

    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    follower = SiteProcess("follower", "--session", SESSION, "--listen", endpoint)
    master = None
    try:
        follower.wait_ready()
        master = SiteProcess("master", "--session", SESSION, "--connect", endpoint)
        master.wait_ready()
        yield endpoint
    finally:
        if master is not None:
            master.stop()
        follower.stop()


class Killed(NamedTuple):
    path: Path
    kill_ns: int  # wall clock just before the SIGKILL
    stderr: str  # the recorder's progress lines, up to the kill


@pytest.fixture(scope="module")
def killed_recording(sites, tmp_path_factory) -> Killed:
    """Record ≥ 2 s of the running pair, SIGKILL the recorder."""
    path = tmp_path_factory.mktemp("rec") / "killed.mcap"
    recorder = start_recorder(sites, path)
    try:
        command = f"telecath/{SESSION}/master/command"
        wait_until(lambda: recorder.poll() is None and recorded_span_s(path, command) >= 2.0, timeout=30,
                   what=f"2 s of commands in the file (recorder rc {recorder.poll()})")
        # The poll above returns just after a flush landed; kill just before the next one is due
        # (flush interval 0.5 s), the worst moment. This picks the kill time, it synchronizes nothing.
        time.sleep(0.45)
        kill_ns = time.time_ns()
        recorder.send_signal(signal.SIGKILL)
        _, stderr = recorder.communicate(timeout=10)
        assert recorder.returncode == -signal.SIGKILL
    finally:
        if recorder.poll() is None:
            recorder.kill()
            recorder.wait()
    return Killed(path, kill_ns, stderr)


def test_sigkilled_recorder_leaves_a_readable_file_missing_at_most_the_last_second(killed_recording):
    path, kill_ns, _ = killed_recording
    recording = read_recording(path)
    messages = list(recording)
    assert not recording.info.complete  # no footer: the recorder never finished
    topics = {m.topic for m in messages}
    assert STREAMS <= topics, topics
    assert any(m.kind == KIND_LIVELINESS for m in messages)
    assert {m.topic for m in messages if m.kind == KIND_STATUS} == {f"telecath/{SESSION}/master/status",
                                                                     f"telecath/{SESSION}/follower/status"}
    # Everything up to ~1 s before the kill is there: the newest message is at most 1 s old.
    lost_s = (kill_ns - max(m.log_time_ns for m in messages)) / 1e9
    assert lost_s <= 1.0, f"the last {lost_s:.2f} s before the kill were lost"
    # ... and nothing before it is missing: the reliable 50 Hz state stream has no seq gap,
    # and every sample payload decodes as its stream's type.
    state = [decoder_for("state").decode(m.data).seq for m in messages if m.topic.endswith("/follower/state")]
    assert state == list(range(state[0], state[0] + len(state))), "gap in the recorded state stream"
    for m in messages:
        if m.kind == KIND_SAMPLE:
            decoder_for(m.stream).decode(m.data)
    # The generic streaming reader of the mcap package reads the same, then hits the missing footer.
    with open(path, "rb") as f:
        count = 0
        with pytest.raises(EndOfFile):
            for _ in NonSeekingReader(f).iter_messages(log_time_order=False):
                count += 1
    assert count == len(messages)
    print(f"\nSIGKILL: {len(messages)} messages survived, "
          f"{(messages[-1].log_time_ns - messages[0].log_time_ns) / 1e9:.2f} s span, last {lost_s * 1e3:.0f} ms lost")


def test_a_power_cut_after_the_kill_keeps_everything_up_to_the_last_fsync(killed_recording, tmp_path):
    """The kernel keeps a SIGKILLed process's writes; a power cut keeps only what was fsynced. The recorder
    reports the file's size at its last fsync in each progress line ("N B synced"): that prefix reads
    whole, ends at a record boundary, and is at most a few seconds older than the kill."""
    path, kill_ns, stderr = killed_recording
    synced = [int(n) for n in re.findall(r"(\d+) B synced", stderr)]
    assert synced, stderr
    assert synced == sorted(synced)
    data = path.read_bytes()
    assert 0 < synced[-1] <= len(data)
    cut = tmp_path / "power-cut.mcap"
    cut.write_bytes(data[:synced[-1]])
    recording = read_recording(cut)
    kept = [(m.topic, m.data, m.log_time_ns) for m in recording]
    assert recording.info.valid_bytes == synced[-1]  # an fsync follows a flush: a chunk boundary
    assert not recording.info.complete
    whole = [(m.topic, m.data, m.log_time_ns) for m in read_recording(path)]
    assert kept == whole[:len(kept)] and any(t.endswith("/master/command") for t, _, _ in kept)
    # The last progress line is at most 1 s old at the kill, and reports an fsync at most ~1 s
    # (--fsync-interval, rounded up to flushes) older than that.
    lost_s = (kill_ns - kept[-1][2]) / 1e9
    assert lost_s <= 3.0, f"a power cut would lose the last {lost_s:.2f} s"
    print(f"\npower cut at the last reported fsync ({synced[-1]} of {len(data)} B): {len(kept)} of "
          f"{len(whole)} messages kept, the last {lost_s * 1e3:.0f} ms before the kill lost")


def test_sigterm_finishes_the_file_for_seeking_readers(sites, tmp_path):
    path = tmp_path / "clean.mcap"
    recorder = start_recorder(sites, path, "--json")
    try:
        wait_until(lambda: len(messages_in(path) or []) >= 1000, what="1000 recorded messages")
        recorder.send_signal(signal.SIGTERM)
        out, err = recorder.communicate(timeout=20)
    finally:
        if recorder.poll() is None:
            recorder.kill()
            recorder.wait()
    assert recorder.returncode == 0, err
    assert "recording telecath/rec/** to" in err and "msg/s" in err
    stats = json.loads(out.strip().splitlines()[-1])
    recording = read_recording(path)
    messages = list(recording)
    assert recording.info.complete and not recording.info.truncated
    # the recorder counts what it received; the file also holds the channels derived for Foxglove
    assert stats["messages"] == len([m for m in messages if m.kind != KIND_FOXGLOVE]) >= 1000
    assert stats["foxglove_messages"] == len([m for m in messages if m.kind == KIND_FOXGLOVE]) > 0
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary.statistics.message_count == len(messages)
        assert STREAMS <= {c.topic for c in summary.channels.values()}


def test_replay_summary_of_the_killed_file(killed_recording):
    path, kill_ns, _ = killed_recording
    result = run_cli("replay", str(path), "--summary", "--json")
    assert result.returncode == 0, result.stderr
    summary = last_json_line(result.stdout)
    messages = list(read_recording(path))
    assert summary["truncated"] or not summary["complete"]
    assert summary["messages"] == len(messages)
    command = summary["channels"][f"telecath/{SESSION}/master/command"]
    commands = [m for m in messages if m.topic.endswith("/master/command")]
    assert command["count"] == len(commands)
    # The span is that of the recorded commands' receive times: the fixture waited for 2 s of them, then
    # killed the recorder 0.45 s later, so it is 2 s at least and at most from the first command to the kill.
    first_ns, last_ns = min(m.log_time_ns for m in commands), max(m.log_time_ns for m in commands)
    assert command["span_s"] == pytest.approx((last_ns - first_ns) / 1e9, abs=1e-6)
    assert 2.0 <= command["span_s"] <= (kill_ns - first_ns) / 1e9
    # ... and matches what the master published over it: its send times span the same (a receive may lag).
    t_send = [decoder_for("command").decode(m.data).t_send for m in commands]
    assert command["span_s"] == pytest.approx(max(t_send) - min(t_send), abs=0.5)
    assert command["rate_hz"] == pytest.approx((command["count"] - 1) / command["span_s"], rel=1e-3)
    assert command["rate_hz"] > 100  # the 1 kHz master, as received by a recorder on a busy machine
    assert command["sample"]["seq"] >= 1 and len(command["sample"]["setpoint"]) == 3
    human = run_cli("replay", str(path))
    assert human.returncode == 0, human.stderr
    assert "master/command" in human.stdout and "truncated" in human.stdout
    fixed = path.with_name("fixed.mcap")
    repaired = run_cli("replay", str(path), "--repair", str(fixed), "--json")
    assert repaired.returncode == 0, repaired.stderr
    assert last_json_line(repaired.stdout)["complete"] is True
    with open(fixed, "rb") as f:
        assert make_reader(f).get_summary().statistics.message_count == len(messages)


def test_replay_publish_into_a_fresh_session(killed_recording, sites):
    path = killed_recording.path
    observer = open_session(TransportConfig(connect=(sites,)))
    collector = SampleCollector()
    received = collector.samples
    sub = observer.declare_subscriber("telecath/fresh/**", collector)
    try:
        result = run_cli("replay", str(path), "--publish", "--session", "fresh", "--speed", "8",
                         "--connect", sites, "--json")
        assert result.returncode == 0, result.stderr
        published = last_json_line(result.stdout)
        expected = [(retarget_key(m.topic, "fresh"), m.data) for m in read_recording(path) if m.kind == KIND_SAMPLE]
        assert published["published"] == published["total"] == len(expected)
        wait_until(lambda: len(received) >= len(expected), what="the replayed samples")
    finally:
        sub.undeclare()
        observer.close()
    for key in {k for k, _ in expected}:
        assert [p for k, p in received if k == key] == [p for k, p in expected if k == key], key
    assert {k for k, _ in received} == {retarget_key(t, "fresh") for t in STREAMS}


def test_replay_publish_refuses_a_session_with_running_sites(killed_recording, sites):
    path = killed_recording.path
    result = run_cli("replay", str(path), "--publish", "--connect", sites)
    assert result.returncode == 2
    assert "has running sites" in result.stderr and len(result.stderr.strip().splitlines()) == 1


def test_a_recorder_process_marks_a_silence_and_a_token_gone_and_back(tmp_path):
    """A silence of the control streams (~1 s) and a site token that goes and comes back (a restart, a
    router outage) leave gap markers with the bounds of the samples around them; replay lists them."""
    from transport.ports import free_tcp_port

    session = "gapped"
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    command_key = f"telecath/{session}/master/command"
    first, second = f"telecath/{session}/master/alive/{'1' * 16}", f"telecath/{session}/master/alive/{'2' * 16}"
    z = open_session(TransportConfig(listen=(endpoint,)))
    path = tmp_path / "gap.mcap"
    recorder = start_recorder(endpoint, path, "--status-interval", "0", "--gap-threshold", "0.5s",
                              "--fsync-interval", "0", session=session)
    try:
        pub = z.declare_publisher(command_key)
        wait_until(lambda: recorder.poll() is None and pub.matching_status.matching,
                   what=f"the recorder's subscriber (recorder rc {recorder.poll()})")

        def in_file(predicate) -> int:
            return sum(1 for m in (messages_in(path) or []) if predicate(m))

        def burst(seq_from: int, n: int) -> None:
            for seq in range(seq_from, seq_from + n):
                pub.put(encode(MasterCommand(session_id="c" * 16, seq=seq, t_send=seq * 1e-3,
                                             setpoint=Joints(0.0, 0.0, 0.0), engaged=False)))
            wait_until(lambda: in_file(lambda m: m.topic == command_key) >= seq_from + n - 1,
                       what=f"commands up to {seq_from + n - 1} in the file")

        token = z.liveliness().declare_token(first)
        burst(1, 50)
        wait_until(lambda: in_file(lambda m: m.topic == first) >= 1, what="the token in the file")
        token.undeclare()  # the silence under test: ~1 s without commands, the master's token gone
        time.sleep(1.0)
        token = z.liveliness().declare_token(second)
        burst(51, 50)
        wait_until(lambda: in_file(lambda m: m.kind == KIND_GAP) >= 2, what="two gap markers in the file")
        recorder.send_signal(signal.SIGTERM)
        _, err = recorder.communicate(timeout=20)
        token.undeclare()
    finally:
        if recorder.poll() is None:
            recorder.kill()
            recorder.wait()
        z.close()
    assert recorder.returncode == 0, err
    assert "2 gaps" in err and "B synced" in err
    messages = list(read_recording(path))
    commands = [m for m in messages if m.topic == command_key]
    assert [decoder_for("command").decode(m.data).seq for m in commands] == list(range(1, 101))
    gone = next(m for m in messages if m.topic == first and not json.loads(m.data)["alive"])
    back = next(m for m in messages if m.topic == second and json.loads(m.data)["alive"])
    result = run_cli("replay", str(path), "--json")
    assert result.returncode == 0, result.stderr
    summary = last_json_line(result.stdout)
    assert summary["complete"]
    gaps = {g["reason"]: g for g in summary["gaps"]}
    assert sorted(gaps) == ["liveliness", "silence"] and len(summary["gaps"]) == 2
    silence = gaps["silence"]
    assert (silence["start_ns"], silence["end_ns"]) == (commands[49].log_time_ns, commands[50].log_time_ns)
    assert silence["duration_s"] >= 1.0
    token_gap = gaps["liveliness"]
    assert (token_gap["site"], token_gap["gone"], token_gap["back"]) == ("master", first, second)
    assert (token_gap["start_ns"], token_gap["end_ns"]) == (gone.log_time_ns, back.log_time_ns)
    # It starts when the recorder received the token's deletion, a little after undeclare(): under 1 s.
    assert 0.5 < token_gap["duration_s"] <= silence["duration_s"] + 0.1
    assert all(g["topic"] == gap_topic(session) for g in summary["gaps"])
    human = run_cli("replay", str(path))
    assert human.returncode == 0, human.stderr
    assert "2 gaps marked by the recorder" in human.stdout
    assert "silence: nothing heard on command/feedback" in human.stdout and "master site's token" in human.stdout
