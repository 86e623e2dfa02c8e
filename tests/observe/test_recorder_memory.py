"""The recorder's memory stays bounded over a long session (issue 13 item 9: < 10 MB after warm-up).

No Zenoh: a fake session hands :class:`SessionRecorder` nothing, and the test calls its sample
callback (``_on_sample``, the path a Zenoh subscriber takes) with fake samples of a 1 kHz session's
streams, realistic payloads and channels. Receive times come from a fake wall clock and flushes,
fsync and splits from a fake monotonic clock, so 30 minutes of chunks (3600 at the 0.5 s flush of
the durability policy) pass in seconds. What grows with time in the recorder is per chunk and per
channel in it (the ``mcap`` Writer's chunk indexes, kept for the summary), not per sample, so each
0.5 s chunk holds a thinned sample of the session: every raw stream a real chunk holds, one
message each. The Foxglove channels are off here (deriving them costs ~5 ms of scene per chunk,
20 s for the half hour); they add 17 channels (23 in a chunk on average) and so about 2.3x the
per-chunk growth measured here (docs/recording.md, "Long recordings"), which the split bounds the
same way. ``python -m tests.observe.test_recorder_memory 30`` measures the RSS at the full rate
with them (~4 min).
"""

from __future__ import annotations

import gc
import json
import time
import tracemalloc
import types

import msgspec
import pytest
import zenoh

from telecath.core.joints import Forces, Joints
from telecath.core.messages import (
    CatheterShape,
    Feedback,
    FeederState,
    FollowerState,
    Heartbeat,
    MasterCommand,
    Mode,
    TipState,
    encode,
)
from telecath.core.status import FollowerStatus, LoopStatus, MasterStatus, RttStatus, StreamStatus
from telecath.observe import recording
from telecath.observe.recording import KIND_GAP, KIND_SAMPLE, SessionRecorder, read_recording

SESSION = "mem1"
FLUSH_S = 0.5  # the durability policy's flush interval: one chunk per 0.5 s
WARM_UP_CHUNKS = 120  # 60 s, as the soak
SESSION_MINUTES = 30
GROWTH_BOUND_MB = 2.0  # measured: 1.2 MB with the 10-minute split; 3.5 MB in one file (the code before it)


class _Subscriber:
    def undeclare(self) -> None:
        pass


class FakeZenoh:
    """Enough of a ``zenoh.Session`` for the recorder to start: subscribers that never deliver."""

    def zid(self) -> str:
        return "0" * 32

    def declare_subscriber(self, *args, **kwargs) -> _Subscriber:
        return _Subscriber()

    def liveliness(self) -> "FakeZenoh":
        return self


class FakeSample:
    """What ``_on_sample`` reads of a ``zenoh.Sample``."""

    kind = zenoh.SampleKind.PUT
    timestamp = None
    encoding = "zenoh/bytes"

    def __init__(self, key: str, payload: bytes):
        self.key_expr = _KeyExpr(key)
        self.payload = types.SimpleNamespace(to_bytes=lambda: bytes(bytearray(payload)))  # a new object, as Zenoh's


class _KeyExpr:
    def __init__(self, key: str):
        self._key = key

    def __str__(self) -> str:
        return self._key[:1] + self._key[1:]  # a new string, as Zenoh's


class Clocks:
    """The recorder's monotonic clock (flushes, fsyncs, splits) and its wall clock (receive times)."""

    def __init__(self):
        self.monotonic_s = 1000.0
        self.wall_ns = 1_765_000_000_000_000_000

    def __call__(self) -> float:
        return self.monotonic_s

    def time_ns(self) -> int:
        return self.wall_ns


def _status(site: str, i: int) -> bytes:
    peer = "master" if site == "follower" else "follower"
    link = {f"{peer}/{stream}": StreamStatus(received=i * 500, expected=i * 505, loss=0.01, rate_hz=1000.0)
            for stream in ("command" if site == "follower" else "feedback", "heartbeat")}
    loop = LoopStatus(rate_hz_target=1000.0, loop_hz=999.8, ticks=i * 500, period_jitter_p50_us=20.0,
                      period_jitter_p99_us=42.0, period_jitter_max_us=900.0,
                      period_jitter_histogram=[(5.0 * (b + 1), 1000 - 20 * b) for b in range(40)])
    common = dict(session=SESSION, t=i * 1.0, mode="ENGAGED", loop=loop, link=link,
                  rtt_ms=RttStatus(p50=100.2, p95=101.0, max=104.0, n=100))
    status = FollowerStatus(**common, accepted=i * 500) if site == "follower" else MasterStatus(**common, seq=i)
    return msgspec.json.encode(status)


def chunk_samples(i: int) -> list[tuple[str, bytes]]:
    """(key, payload) of chunk ``i``: one message of every stream of a 1 kHz session (command and
    feedback 1 kHz, heartbeats 100 Hz each, state 50 Hz, tip 25 Hz, shape 30 Hz; status 1 Hz: every
    other chunk)."""
    t = i * FLUSH_S
    sid = "5f3c9a0e21b7d4c8"
    q = Joints(120.0 + 30 * (i % 16) / 16, 15.0, -8.0)
    seq = i * 500
    out = [
        (f"telecath/{SESSION}/master/command", encode(MasterCommand(
            session_id=sid, seq=seq, t_send=t, setpoint=q, engaged=True))),
        (f"telecath/{SESSION}/follower/feedback", encode(Feedback(
            session_id=sid, seq=seq, t_send=t, force=Forces(0.51, 1.02, 2.03), measured=q,
            command_seq=seq, mode=Mode.ENGAGED))),
    ]
    feeder = FeederState(phase="DRIVE", cart_gripper="CLOSED", forward_gripper="OPEN", cart_mm=12.0, feeder_R_deg=3.0)
    out += [
        (f"telecath/{SESSION}/master/heartbeat", encode(Heartbeat(
            site="master", session_id=sid, seq=i * 50, t_send=t, echo_t_send=t - 0.1))),
        (f"telecath/{SESSION}/follower/heartbeat", encode(Heartbeat(
            site="follower", session_id=sid, seq=i * 50, t_send=t, echo_t_send=t - 0.1))),
        (f"telecath/{SESSION}/follower/state", encode(FollowerState(
            session_id=sid, seq=i * 25, t_send=t, mode=Mode.ENGAGED, measured=q, commanded=q, feeder=feeder))),
        (f"telecath/{SESSION}/follower/tip", encode(TipState(
            session_id=sid, seq=i * 12, t_send=t, position_cm=(24.5, -3.6, 38.8 + i * 1e-3),
            direction=(1.0, 0.0, 0.0), measured=q, command_seq=i * 500))),
        (f"telecath/{SESSION}/follower/shape", encode(CatheterShape(
            session_id=sid, seq=i * 15, t_send=t,
            points_cm=[(16.5 + n * 0.7, -3.6, 38.8 + n * 0.01) for n in range(13)]))),
    ]
    if i % 2 == 0:  # status once a second, each site
        out += [(f"telecath/{SESSION}/{site}/status", _status(site, i)) for site in ("follower", "master")]
    return out


def record(recorder: SessionRecorder, clocks: Clocks, chunks: int, on_chunk=None) -> int:
    """Feed ``chunks`` chunks through the recorder's sample callback, flushing after each; the samples fed."""
    fed = 0
    for i in range(chunks):
        samples = chunk_samples(i)
        for key, payload in samples:
            clocks.wall_ns += int(FLUSH_S * 1e9) // len(samples)
            if key.endswith("/status"):  # a status reply: the status thread's enqueue
                _enqueue_status(recorder, key, payload, clocks.wall_ns)
            else:
                recorder._on_sample(FakeSample(key, payload))
            fed += 1
        clocks.monotonic_s += FLUSH_S
        assert recorder.flush(30.0), "the writer thread did not flush within 30 s"
        if on_chunk is not None:
            on_chunk(i)
    return fed


def _enqueue_status(recorder: SessionRecorder, key: str, payload: bytes, log_ns: int) -> None:
    try:
        recorder._enqueue(recording.KIND_STATUS, key, payload, log_ns, None, "")
    except TypeError:  # the recorder before the byte-bounded backlog took one tuple
        recorder._enqueue((recording.KIND_STATUS, key, payload, log_ns, None, ""))


def fake_clocks(monkeypatch) -> Clocks:
    """Fake clocks for a recorder; its receive times (``time.time_ns()`` in the callbacks) follow the fake wall clock."""
    clocks = Clocks()
    monkeypatch.setattr(recording, "time", types.SimpleNamespace(
        time_ns=clocks.time_ns, monotonic=time.monotonic, time=time.time, sleep=time.sleep))
    return clocks


@pytest.fixture
def clocks(monkeypatch) -> Clocks:
    return fake_clocks(monkeypatch)


def test_thirty_minutes_of_a_session_grow_the_recorders_memory_by_less_than_the_bound(tmp_path, clocks):
    recorder = SessionRecorder(FakeZenoh(), SESSION, tmp_path / "run.mcap", status_interval_s=0,
                               fsync_interval_s=None, clock=clocks, foxglove=False)
    traced: list[int] = []
    tracemalloc.start()
    try:
        recorder.start()

        def sample_memory(i: int) -> None:
            if i == WARM_UP_CHUNKS:
                gc.collect()
            if i >= WARM_UP_CHUNKS:
                traced.append(tracemalloc.get_traced_memory()[0])

        fed = record(recorder, clocks, SESSION_MINUTES * 120, sample_memory)
        recorder.close()
    finally:
        tracemalloc.stop()
    assert recorder.error is None
    growth_mb = (max(traced) - traced[0]) / 1e6
    assert growth_mb < GROWTH_BOUND_MB, (
        f"the recorder's traced memory grew {growth_mb:.1f} MB over {SESSION_MINUTES} min after the warm-up "
        f"(bound {GROWTH_BOUND_MB} MB)")
    assert sum(1 for _ in read_recording(tmp_path / "run.mcap")) == fed and recorder.dropped == 0


def test_a_stalled_writer_holds_at_most_its_byte_budget_then_drops_counts_and_marks(tmp_path, clocks):
    """The writer thread stalls (a slow disk, a loaded box) while 30 MB of samples arrive: memory stays
    within the backlog's byte budget, what did not fit is counted and a gap marker says so."""
    stalled = recording.threading.Event()
    released = recording.threading.Event()

    def stalling_clock() -> float:
        if stalled.is_set():
            released.wait(30.0)
        return clocks.monotonic_s

    recorder = SessionRecorder(FakeZenoh(), SESSION, tmp_path / "run.mcap", status_interval_s=0,
                               fsync_interval_s=None, clock=stalling_clock, foxglove=False)
    recorder.start()
    payload = encode(Feedback(session_id="5f3c9a0e21b7d4c8", seq=1, t_send=1.0, force=Forces(0.5, 1.0, 2.0),
                              measured=Joints(120.0, 15.0, -8.0), command_seq=1, mode=Mode.ENGAGED))
    key = f"telecath/{SESSION}/follower/heartbeat"
    n = 30_000_000 // (len(payload) + 300)
    try:
        stalled.set()
        recorder.flush(0.2)  # the writer is now inside the clock, stalled
        gc.collect()
        tracemalloc.start()
        for _ in range(n):
            clocks.wall_ns += 1_000_000
            recorder._on_sample(FakeSample(key, payload))
        held_mb = tracemalloc.get_traced_memory()[0] / 1e6
        tracemalloc.stop()
    finally:
        stalled.clear()
        released.set()
    assert recorder.flush(30.0)
    recorder.close()
    budget_mb = getattr(recorder, "max_backlog_bytes", 0) / 1e6
    print(f"held {held_mb:.2f} MB of a {budget_mb} MB budget; {recorder.dropped} of {n} dropped")
    assert held_mb < budget_mb + 0.25, f"the stalled backlog held {held_mb:.1f} MB (budget {budget_mb} MB)"
    assert recorder.dropped > 0
    messages = list(read_recording(tmp_path / "run.mcap"))
    written = [m for m in messages if m.kind == KIND_SAMPLE and m.topic == key]
    markers = [json.loads(m.data) for m in messages if m.kind == KIND_GAP]
    assert len(written) + recorder.dropped == n
    dropped_markers = [g for g in markers if g["reason"] == "dropped"]
    assert sum(g["dropped"] for g in dropped_markers) == recorder.dropped
    assert all(g["start_ns"] <= g["end_ns"] for g in dropped_markers)


def full_rate_chunk(i: int) -> list[tuple[str, bytes]]:
    """Chunk ``i`` at the session's full rate (~1150 samples: 2.3 kHz), for the RSS measurement below."""
    sid = "5f3c9a0e21b7d4c8"
    base = chunk_samples(i)
    slow = {key.rsplit("/", 1)[-1]: (key, payload) for key, payload in base}
    out = list(base)
    for k in range(1, 500):
        q, seq = Joints(120.0 + k * 0.01, 15.0, -8.0), i * 500 + k
        out += [(f"telecath/{SESSION}/master/command", encode(MasterCommand(
                    session_id=sid, seq=seq, t_send=seq * 1e-3, setpoint=q, engaged=True))),
                (f"telecath/{SESSION}/follower/feedback", encode(Feedback(
                    session_id=sid, seq=seq, t_send=seq * 1e-3, force=Forces(0.5, 1.0, 2.0), measured=q,
                    command_seq=seq, mode=Mode.ENGAGED)))]
        if k % 10 == 0:
            out += [(f"telecath/{SESSION}/{site}/heartbeat", encode(Heartbeat(
                site=site, session_id=sid, seq=seq, t_send=seq * 1e-3, echo_t_send=seq * 1e-3 - 0.1)))
                for site in ("master", "follower")]
        out += [slow[stream] for stream, every in (("state", 20), ("shape", 33), ("tip", 40)) if k % every == 0]
    return out


def measure_rss(minutes: float, split_minutes: float | None, directory: str) -> dict:
    """RSS (MB) of this process while a recorder (Foxglove channels on, fsync as the default) takes ``minutes``
    of a full-rate session through its sample callback, with fake clocks: the figure of issue 13 item 9."""
    import os
    import tempfile

    def rss_mb() -> float:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6

    clocks = Clocks()
    recording.time = types.SimpleNamespace(time_ns=clocks.time_ns, monotonic=time.monotonic, time=time.time,
                                           sleep=time.sleep)
    split = {} if split_minutes is None else {"split_interval_s": split_minutes * 60 or None}
    out = tempfile.mkdtemp(dir=directory)
    recorder = SessionRecorder(FakeZenoh(), SESSION, f"{out}/run.mcap", status_interval_s=0, clock=clocks, **split)
    recorder.start()
    pool = [full_rate_chunk(i) for i in range(16)]
    per_minute, fed = [], 0
    for i in range(int(minutes * 120)):
        samples = pool[i % 16]
        for key, payload in samples:
            clocks.wall_ns += int(FLUSH_S * 1e9) // len(samples)
            if key.endswith("/status"):
                _enqueue_status(recorder, key, payload, clocks.wall_ns)
            else:
                recorder._on_sample(FakeSample(key, payload))
        fed += len(samples)
        clocks.monotonic_s += FLUSH_S
        assert recorder.flush(60.0)
        if i % 120 == 0:
            per_minute.append(round(rss_mb(), 1))
    per_minute.append(round(rss_mb(), 1))
    recorder.close()
    return {"minutes": minutes, "samples": fed, "rate_hz": round(fed / (minutes * 60)), "dropped": recorder.dropped,
            "parts": len(getattr(recorder, "parts", [None])), "rss_mb_per_minute": per_minute,
            "growth_after_warm_up_mb": round(max(per_minute[1:]) - per_minute[1], 1)}


if __name__ == "__main__":  # python -m tests.observe.test_recorder_memory [MINUTES [SPLIT_MINUTES]] (~4 min)
    import sys
    import tempfile

    args = sys.argv[1:]
    print(json.dumps(measure_rss(float(args[0]) if args else 30.0, float(args[1]) if len(args) > 1 else None,
                                 tempfile.gettempdir())))
