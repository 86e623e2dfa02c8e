"""Recording a session to MCAP, and reading, summarizing, repairing and re-publishing it.

:class:`SessionRecorder` subscribes read-only to ``telecath/<session>/**`` (plus the
sites' liveliness tokens and, at a low rate, their status queryables) and writes every
sample to an `MCAP <https://mcap.dev>`_ file through the ``mcap`` package: one channel
per key expression, payloads stored exactly as received (msgpack; status and liveliness
as JSON), a JSON-schema per stream type derived from the msgspec Structs.

Threads: Zenoh callbacks only append ``(kind, key, payload, receive time)`` to a deque;
a writer thread drains it into the MCAP writer and every ``flush_interval_s`` closes the
chunk in progress and flushes it to the OS. A SIGKILLed recorder therefore leaves a file
of complete chunks (everything up to the last flush, at most ``flush_interval_s`` plus a
drain ago) followed by at most one partial chunk and no summary/footer. The streaming
reader used here (:func:`read_recording`, built on ``mcap.stream_reader.StreamReader``)
reads such a file up to its last complete record; :func:`repair` rewrites it as a
finished file for seeking readers and other tools. See docs/recording.md.

Durability (fsync policy): right after a flush, so always at a chunk boundary, the writer
thread calls ``os.fsync`` on the file when it holds unsynced bytes and ``fsync_interval_s``
has passed since the last fsync (0: after every flush that wrote something; None: never,
for tmpfs experiments); also once after the header (with the directory, so the file's
name survives) and once after the footer at :meth:`SessionRecorder.close`. A power or OS
crash therefore loses at most the data received in the last ``fsync_interval_s`` rounded
up to whole flush intervals (1 s with the defaults), plus the drain and the fsync itself.

Gaps: the writer thread writes a marker on ``telecath/<session>/@recorder/gap`` (kind
``gap``, JSON ``{reason, start_ns, end_ns, duration_s, ...}``, log time = its end) when the
control streams (``command``/``feedback``) resume after more than ``gap_threshold_s`` of
silence (``reason: "silence"``), and when a site's liveliness token reappears after it had
disappeared (``reason: "liveliness"``). :func:`summarize` lists them under ``gaps``.

Split files (bounded memory): the ``mcap`` Writer keeps every chunk's index in memory for the
summary it writes at the end (measured: ~2.3 KB per chunk of a 1 kHz session with its Foxglove
channels, ~8 MB per half hour at a 0.5 s flush), so every ``split_interval_s`` (default
10 min) the writer thread finishes the file at a flush boundary (summary, footer, fsync) and
goes on in the next one: ``run.mcap``, ``run.part0002.mcap``, ``run.part0003.mcap``... Every
part is a complete MCAP file with its own summary and the recording metadata (the same
``recording_id``, its ``part`` number). Readers here
(:func:`read_recording` and all built on it) read the whole set when given its first file or
its directory.

Backlog: at most ``max_backlog_bytes`` (default 4 MB: about 3.5 s of a 1 kHz session) of
received samples wait for the writer thread; further ones are dropped, counted
(``dropped``) and marked in the file by a gap marker with ``reason: "dropped"``. The budget is
small on purpose: the allocator keeps a drained backlog's high water as RSS (measured: a 40 MB
backlog left +35 MB after it drained, and ``malloc_trim`` did not give it back: pymalloc arenas
stay pinned by the objects allocated among the samples).

Times: ``log_time`` is the recorder's receive time, ``publish_time`` the sample's Zenoh
timestamp when it carries one (else the receive time); both ns since the UNIX epoch.
"""

from __future__ import annotations

import datetime as dt
import json
import math
import os
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import msgspec
import zenoh
from mcap.exceptions import EndOfFile, McapError
from mcap.records import Channel, Footer, Header, Message, Metadata
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from telecath import __version__
from telecath.core import keys
from telecath.core.errors import UserError
from telecath.core.messages import PROTOCOL_VERSION, message_type, site_decoder_for
from telecath.observe.foxglove_mcap import KIND_FOXGLOVE, FoxgloveChannels
from transport.link import STREAM_QOS

KIND_SAMPLE = "sample"  # a publication on a stream key
KIND_STATUS = "status"  # a status queryable's reply (JSON)
KIND_LIVELINESS = "liveliness"  # a liveliness token appearing or disappearing (JSON)
KIND_GAP = "gap"  # the recorder's own marker: it heard nothing of the session for a while (JSON)

RECORDING_METADATA = "telecath.observe.recording"
PROFILE = "telecath"
DEFAULT_FLUSH_INTERVAL_S = 0.5
DEFAULT_FSYNC_INTERVAL_S = 1.0
DEFAULT_STATUS_INTERVAL_S = 1.0
DEFAULT_GAP_THRESHOLD_S = 0.5
GAP_STREAMS = ("command", "feedback")  # the control streams whose silence is a gap
RECORDER_SITE = "@recorder"  # the "site" chunk of the recorder's own topics (never a Zenoh key)
GAP_REASON_SILENCE = "silence"  # nothing on the control streams for longer than the threshold
GAP_REASON_LIVELINESS = "liveliness"  # a site's liveliness token went and came back
GAP_REASON_DROPPED = "dropped"  # the recorder's own backlog was full: it dropped samples it had received
_PUT = zenoh.SampleKind.PUT
DEFAULT_SPLIT_INTERVAL_S = 600.0  # a new part every 10 min: ~1200 chunk indexes in memory at most
DEFAULT_MAX_BACKLOG_BYTES = 4_000_000  # about 3.5 s of the 2.25 kHz of a 1 kHz session
# What one pending sample costs beside its payload (the tuple, its key and encoding strings, two
# ints, the deque slot; measured with tracemalloc: ~340 B on CPython 3.11).
BACKLOG_ITEM_OVERHEAD_BYTES = 360
PART_SUFFIX = ".part"  # run.mcap, run.part0002.mcap, run.part0003.mcap, ...

_LIVELINESS_SCHEMA = {
    "title": "telecath.Liveliness",
    "type": "object",
    "properties": {"key": {"type": "string"}, "alive": {"type": "boolean"}},
    "required": ["key", "alive"],
}

_GAP_SCHEMA = {
    "title": "telecath.RecorderGap",
    "description": "The recorder heard nothing of the session (reason silence: no command/feedback sample; "
                   "reason liveliness: a site's token was gone; reason dropped: it dropped what it received, its "
                   "backlog full) from start_ns to end_ns (ns since the UNIX epoch, recorder receive times).",
    "type": "object",
    "properties": {
        "reason": {"type": "string", "enum": [GAP_REASON_SILENCE, GAP_REASON_LIVELINESS, GAP_REASON_DROPPED]},
        "start_ns": {"type": "integer"},
        "end_ns": {"type": "integer"},
        "duration_s": {"type": "number"},
        "threshold_s": {"type": "number"},
        "streams": {"type": "array", "items": {"type": "string"}},
        "last_topic": {"type": "string"},
        "next_topic": {"type": "string"},
        "site": {"type": "string"},
        "gone": {"type": "string"},
        "back": {"type": "string"},
        "recorder_dropped": {"type": "boolean"},
        "dropped": {"type": "integer", "description": "reason dropped: samples the recorder received and dropped "
                                                      "between start_ns and end_ns"},
        "max_backlog_bytes": {"type": "integer"},
    },
    "required": ["reason", "start_ns", "end_ns", "duration_s"],
}


def part_path(first: str | Path, part: int) -> Path:
    """The file of part ``part`` (1, 2, ...) of a split recording whose first file is ``first``:
    part 1 is ``first`` itself, then ``<stem>.part0002<suffix>``, ``<stem>.part0003<suffix>``..."""
    first = Path(first)
    return first if part == 1 else first.with_name(f"{first.stem}{PART_SUFFIX}{part:04d}{first.suffix}")


def gap_topic(session: str) -> str:
    """The MCAP topic of the recorder's gap markers in a recording of ``session``."""
    return f"{keys.ROOT}/{session}/{RECORDER_SITE}/gap"


def _schema_of(kind: str, site: str, stream: str) -> tuple[str, bytes] | None:
    """(schema name, JSON-schema bytes) of a channel of this kind on ``<site>/<stream>``, else None."""
    if kind == KIND_SAMPLE:
        return stream_schema(stream, site)
    if kind == KIND_LIVELINESS:
        return "telecath.Liveliness", json.dumps(_LIVELINESS_SCHEMA).encode()
    if kind == KIND_GAP:
        return "telecath.RecorderGap", json.dumps(_GAP_SCHEMA).encode()
    return None  # status: self-describing JSON


def ntp64_to_unix_ns(timestamp) -> int | None:
    """ns since the UNIX epoch of a ``zenoh.Timestamp`` (None if there is none)."""
    if timestamp is None:
        return None
    return int(timestamp.get_time_as_ntp64().as_nanos())


@dataclass(frozen=True)
class TopicInfo:
    """What a key expression is: ``telecath/<session>/<site>/<stream>[/...]``."""

    session: str
    site: str
    stream: str

    @classmethod
    def of(cls, key: str) -> "TopicInfo":
        parts = key.split("/")
        if len(parts) >= 4 and parts[0] == keys.ROOT:
            return cls(parts[1], parts[2], parts[3])
        return cls("", "", key)


def stream_schema(stream: str, site: str = "") -> tuple[str, bytes] | None:
    """(schema name, JSON-schema bytes) of a known stream's message type, else None; ``site`` tells
    streams of the same name apart (``tracker/tip`` is a ``TrackerSample``, ``follower/tip`` a ``TipState``)."""
    struct_type = message_type(site, stream)
    if struct_type is None:
        return None
    return f"telecath.{struct_type.__name__}", msgspec.json.encode(msgspec.json.schema(struct_type))


def retarget_key(key: str, session: str | None) -> str:
    """``key`` with its session chunk replaced by ``session`` (unchanged if None)."""
    parts = key.split("/")
    if session is None or len(parts) < 2 or parts[0] != keys.ROOT:
        return key
    return "/".join([parts[0], session, *parts[2:]])


# ----------------------------------------------------------------------------- recording

class SessionRecorder:
    """Records everything of one session to an MCAP file; read-only on the network.

    Use as a context manager (``with SessionRecorder(z, "lab1", "run.mcap") as rec: ...``)
    or call :meth:`start` and :meth:`close`. ``flush_interval_s``: how often (s) the chunk in
    progress is closed and handed to the OS, the most a SIGKILL can lose (plus the drain).
    ``fsync_interval_s``: the least time (s) between two ``os.fsync`` of the file, each right
    after a flush (0: after every flush that wrote something; None: never); the file is also
    synced after its header and at :meth:`close`. ``status_interval_s``: how often (s) the
    sites' status queryables are queried and their replies recorded (0: never).
    ``gap_threshold_s``: a silence of the control streams longer than this is marked as a gap
    (0: no silence markers; liveliness gaps are always marked). ``split_interval_s``: start a
    new part file (:func:`part_path`) at the first flush this long (s) after the part began
    (None: one file, whose chunk indexes then grow ~8 MB per half hour); at least
    ``flush_interval_s``. ``max_backlog_bytes``: the most received data (payloads plus
    ``BACKLOG_ITEM_OVERHEAD_BYTES`` each) waiting for the writer thread; beyond it samples are
    dropped, counted and marked. ``clock``: the monotonic clock that schedules flushes, fsyncs
    and splits (tests pass a fake one).
    """

    def __init__(self, zenoh_session, session_name: str, path: str | Path,
                 flush_interval_s: float = DEFAULT_FLUSH_INTERVAL_S,
                 status_interval_s: float = DEFAULT_STATUS_INTERVAL_S,
                 compression: str = "zstd", overwrite: bool = True,
                 fsync_interval_s: float | None = DEFAULT_FSYNC_INTERVAL_S,
                 gap_threshold_s: float = DEFAULT_GAP_THRESHOLD_S,
                 clock: Callable[[], float] = time.monotonic, foxglove: bool = True,
                 split_interval_s: float | None = DEFAULT_SPLIT_INTERVAL_S,
                 max_backlog_bytes: int = DEFAULT_MAX_BACKLOG_BYTES):
        if not flush_interval_s > 0:
            raise UserError(f"flush interval must be > 0 s, got {flush_interval_s!r}")
        if status_interval_s < 0:
            raise UserError(f"status interval must be >= 0 s, got {status_interval_s!r}")
        if fsync_interval_s is not None and not (math.isfinite(fsync_interval_s) and fsync_interval_s >= 0):
            raise UserError(f"fsync interval must be >= 0 s (or None: never), got {fsync_interval_s!r}")
        if not (math.isfinite(gap_threshold_s) and gap_threshold_s >= 0):
            raise UserError(f"gap threshold must be >= 0 s, got {gap_threshold_s!r}")
        if split_interval_s is not None and not (math.isfinite(split_interval_s)
                                                 and split_interval_s >= flush_interval_s):
            raise UserError(f"split interval must be at least the flush interval ({flush_interval_s!r} s) "
                            f"or None (one file), got {split_interval_s!r}")
        if not max_backlog_bytes > 0:
            raise UserError(f"max backlog must be > 0 bytes, got {max_backlog_bytes!r}")
        self.zenoh = zenoh_session
        self.session_name = keys.check_session_name(session_name)
        self.path = Path(path)
        if self.path.exists() and not overwrite:
            raise UserError(f"{self.path}: already exists (choose another --out, or --force to overwrite)")
        if split_interval_s is not None and not overwrite:
            stale = sorted(self.path.parent.glob(f"{self.path.stem}{PART_SUFFIX}*{self.path.suffix}"))
            if stale:
                raise UserError(f"{stale[0]}: a part of an earlier recording is there (choose another --out, "
                                f"or --force to overwrite)")
        if not self.path.parent.is_dir():
            raise UserError(f"{self.path}: directory {self.path.parent} does not exist")
        self.flush_interval_s = float(flush_interval_s)
        self.fsync_interval_s = None if fsync_interval_s is None else float(fsync_interval_s)
        self.status_interval_s = float(status_interval_s)
        self.gap_threshold_s = float(gap_threshold_s)
        self.split_interval_s = None if split_interval_s is None else float(split_interval_s)
        self.max_backlog_bytes = int(max_backlog_bytes)
        self.recording_id = uuid.uuid4().hex  # the same in every part's metadata
        self.parts: list[Path] = []  # the files written so far, in order (the last one is open)
        self._part_started_at = 0.0  # clock() when the open part began
        self._part_offset = 0  # bytes of the finished parts (bytes_written and synced_bytes add them)
        self._clock = clock
        self._last_fsync_at = 0.0  # clock() at the last fsync (set by start)
        self._last_flush_at = 0.0  # clock() at the last flush (set by start)
        self._compression = compression
        self.foxglove = foxglove  # also write the Foxglove channels (telecath.observe.foxglove_mcap)
        self._foxglove: FoxgloveChannels | None = None
        self._foxglove_messages_before = 0  # Foxglove messages of the finished parts
        self._part_synced = 0  # bytes of the open part at its last fsync
        self._pending: deque = deque()  # (kind, key, payload, receive ns, publish ns, encoding, size)
        self._backlog_lock = threading.Lock()
        self._pending_bytes = 0  # sizes of what is in _pending (under _backlog_lock)
        self.backlog_high_water_bytes = 0
        self._unmarked_drops: tuple[int, int, int] | None = None  # (count, first ns, last ns), under the lock
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._cv = threading.Condition()
        self._flush_requested = 0
        self._flush_done = 0
        self._closables: list = []
        self._threads: list[threading.Thread] = []
        self._file = None
        self._writer = None
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._sequence: dict[str, int] = {}  # topic -> last sequence written (continues across parts)
        self.counts: dict[str, int] = {}  # topic -> messages written
        self.dropped = 0  # samples not recorded because max_backlog_bytes were waiting for the writer
        self.error: BaseException | None = None  # what stopped the writer thread, if anything
        self.started_ns: int | None = None
        self.bytes_written = 0
        self.flushes = 0  # periodic or requested flushes done by the writer thread
        self.fsyncs = 0  # os.fsync calls on the file
        self.synced_bytes = 0  # bytes of the parts at the open part's last fsync: what survives a power loss
        self.last_fsync_ns: int | None = None  # wall time of the last fsync
        self.gaps: deque[dict] = deque(maxlen=100)  # the last gap markers written
        self.gap_count = 0  # gap markers written
        # Gap detection state, touched by the writer thread only.
        self._control_keys: set[str] = set()
        self._last_control: tuple[int, str, int] | None = None  # (receive ns, topic, self.dropped then)
        self._alive: dict[str, set[str]] = {}  # site -> its liveliness keys present
        self._gone: dict[str, tuple[int, str]] = {}  # site -> (ns its last token went, that key)

    # -- lifecycle

    def __enter__(self) -> "SessionRecorder":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def start(self) -> "SessionRecorder":
        self.started_ns = time.time_ns()
        self._zid = str(self.zenoh.zid())  # read once: later parts are opened by the writer thread
        try:
            self._open_part(1)
        except OSError as exc:
            if self._file is not None:
                self._file.close()
            raise UserError(f"{self.path}: cannot write: {exc.strerror}") from None
        self._last_fsync_at = self._last_flush_at = self._part_started_at = self._clock()
        writer_thread = threading.Thread(target=self._write_loop, name="mcap-writer", daemon=True)
        writer_thread.start()
        self._threads.append(writer_thread)
        pattern = keys.session_pattern(self.session_name)
        try:
            self._closables.append(self.zenoh.declare_subscriber(pattern, self._on_sample))
            self._closables.append(self.zenoh.liveliness().declare_subscriber(pattern, self._on_liveliness,
                                                                              history=True))
        except BaseException:
            self.close()
            raise
        if self.status_interval_s > 0:
            status_thread = threading.Thread(target=self._status_loop, name="status-poll", daemon=True)
            status_thread.start()
            self._threads.append(status_thread)
        return self

    def _open_part(self, part: int) -> None:
        """Open part ``part`` (1, 2, ...): header, recording metadata, fsync of it and its directory entry."""
        compression = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
        path = part_path(self.path, part)
        self._file = open(path, "wb")
        self.parts.append(path)
        self._part_synced = 0
        self._writer = Writer(self._file, compression=compression[self._compression])
        self._writer.start(profile=PROFILE, library=f"telecath {__version__} (mcap-python)")
        self._writer.add_metadata(RECORDING_METADATA, {
            "session": self.session_name,
            "started_unix_ns": str(self.started_ns),
            "zid": self._zid,
            "flush_interval_s": repr(self.flush_interval_s),
            "fsync_interval_s": "never" if self.fsync_interval_s is None else repr(self.fsync_interval_s),
            "gap_threshold_s": repr(self.gap_threshold_s),
            "protocol_version": str(PROTOCOL_VERSION),
            "recording_id": self.recording_id,
            "part": str(part),
            "part_started_unix_ns": str(time.time_ns()),
            "split_interval_s": "never" if self.split_interval_s is None else repr(self.split_interval_s),
            # The liveliness tokens present when the part began (a part read alone has not seen them appear).
            "alive_at_start": json.dumps(sorted(k for present in self._alive.values() for k in present)),
        })
        self._schemas, self._channels = {}, {}  # registered again, in this file, when next used
        if self.foxglove:
            previous = self._foxglove
            if previous is not None:
                self._foxglove_messages_before += previous.messages
            self._foxglove = FoxgloveChannels(self._writer, self.session_name,
                                              scene=previous.scene if previous is not None else None)
        self._writer.flush()
        self._fsync()  # the header and metadata, and (below) the file's directory entry
        if self.fsync_interval_s is not None:
            _fsync_directory(path.parent)

    def _finish_part(self) -> None:
        """Summary and footer of the open part, fsynced (unless never), and the file closed."""
        self._writer.finish()
        self._file.flush()
        self._fsync()
        self._part_offset += self._file.tell()
        self.bytes_written = self._part_offset
        self._file.close()

    def close(self, timeout_s: float = 10.0) -> None:
        """Stop subscribing, write what is pending, finish the file (summary and footer), fsync it."""
        for closable in self._closables:
            try:
                closable.undeclare()
            except Exception:  # the Zenoh session may already be closed
                pass
        self._closables.clear()
        self._stop.set()
        self._wake.set()
        for thread in self._threads:
            thread.join(timeout_s)
        self._threads.clear()

    def flush(self, timeout_s: float = 5.0) -> bool:
        """Write everything received so far to the file (a chunk boundary, handed to the OS, and
        fsynced if ``fsync_interval_s`` has passed since the last fsync); True once done (within
        ``timeout_s``)."""
        with self._cv:
            self._flush_requested += 1
            target = self._flush_requested
            self._wake.set()
            return self._cv.wait_for(lambda: self._flush_done >= target or self._stop.is_set(), timeout_s)

    @property
    def message_count(self) -> int:
        return sum(list(self.counts.values()))

    def stats(self) -> dict:
        foxglove = self._foxglove_messages_before + (self._foxglove.messages if self._foxglove is not None else 0)
        return {"path": str(self.path), "messages": self.message_count, "channels": len(self.counts),
                "dropped": self.dropped, "bytes": self.bytes_written, "synced_bytes": self.synced_bytes,
                "fsyncs": self.fsyncs, "gaps": self.gap_count, "per_channel": dict(self.counts),
                "foxglove_messages": foxglove, "parts": [str(path) for path in self.parts],
                "backlog_high_water_bytes": self.backlog_high_water_bytes}

    # -- Zenoh callbacks: only append

    def _enqueue(self, kind: str, key: str, payload: bytes, log_ns: int, publish_ns: int | None,
                 encoding: str) -> None:
        size = len(payload) + BACKLOG_ITEM_OVERHEAD_BYTES
        with self._backlog_lock:
            if self._pending_bytes + size > self.max_backlog_bytes:
                self.dropped += 1
                count, first_ns, _ = self._unmarked_drops or (0, log_ns, log_ns)
                self._unmarked_drops = (count + 1, first_ns, log_ns)
                return
            self._pending_bytes += size
            if self._pending_bytes > self.backlog_high_water_bytes:
                self.backlog_high_water_bytes = self._pending_bytes
            self._pending.append((kind, key, payload, log_ns, publish_ns, encoding, size))

    def _on_sample(self, sample) -> None:
        if sample.kind != _PUT:
            return
        self._enqueue(KIND_SAMPLE, str(sample.key_expr), sample.payload.to_bytes(), time.time_ns(),
                      ntp64_to_unix_ns(sample.timestamp), str(sample.encoding))

    def _on_liveliness(self, sample) -> None:
        key = str(sample.key_expr)
        payload = json.dumps({"key": key, "alive": sample.kind == _PUT}).encode()
        self._enqueue(KIND_LIVELINESS, key, payload, time.time_ns(), ntp64_to_unix_ns(sample.timestamp), "")

    def _status_loop(self) -> None:
        # One query per site: sites answer on the query's key, so a wildcard query would
        # record every site's replies on the one topic ``telecath/<s>/*/status``.
        status_keys = [keys.status_key(self.session_name, site) for site in keys.SITES]
        while not self._stop.is_set():
            for key in status_keys:
                try:
                    for reply in self.zenoh.get(key, timeout=min(0.5, max(self.status_interval_s, 0.1))):
                        if reply.ok is not None:
                            self._enqueue(KIND_STATUS, key, reply.ok.payload.to_bytes(), time.time_ns(),
                                          ntp64_to_unix_ns(reply.ok.timestamp), "")
                except Exception:  # the session is closing under us
                    if self._stop.is_set():
                        return
            self._stop.wait(self.status_interval_s)

    # -- writer thread

    def _fsync(self) -> None:
        """``os.fsync`` the file if the policy allows it at all and it holds unsynced bytes.

        Called only right after ``Writer.flush()`` (or ``finish()``), so what is synced ends at
        a record boundary and reads as a complete MCAP prefix.
        """
        if self.fsync_interval_s is None:
            return
        size = self._file.tell()
        if size <= self._part_synced:
            return
        os.fsync(self._file.fileno())
        self._part_synced = size
        self.synced_bytes = self._part_offset + size
        self.fsyncs += 1
        self.last_fsync_ns = time.time_ns()

    def _write_loop(self) -> None:
        last_flush = self._last_flush_at
        tick = min(0.05, self.flush_interval_s / 4)
        try:
            while True:
                stopping = self._stop.is_set()
                self._wake.wait(tick)
                self._wake.clear()
                with self._cv:
                    requested = self._flush_requested
                self._drain()
                now = self._clock()
                if stopping:
                    break
                if requested > self._flush_done or now - last_flush >= self.flush_interval_s:
                    self._mark_drops()
                    self._writer.flush()
                    self.bytes_written = self._part_offset + self._file.tell()
                    last_flush = now
                    if (self.fsync_interval_s is not None
                            and now - self._last_fsync_at >= self.fsync_interval_s
                            and self.bytes_written > self.synced_bytes):
                        self._fsync()
                        self._last_fsync_at = now
                    if self.split_interval_s is not None and now - self._part_started_at >= self.split_interval_s:
                        self._finish_part()  # fsynced: the next part starts with nothing unsynced
                        self._open_part(len(self.parts) + 1)
                        self._part_started_at = self._last_fsync_at = now
                    self.flushes += 1  # after its fsync: a flush counted is a flush whose fsync is done
                    with self._cv:
                        self._flush_done = requested
                        self._cv.notify_all()
            self._mark_drops()
            self._finish_part()
        except BaseException as exc:  # disk full, file closed...: keep it for the caller
            self.error = exc
        finally:
            try:
                self._file.close()
            except OSError:
                pass
            with self._cv:
                self._flush_done = self._flush_requested
                self._cv.notify_all()

    def _drain(self) -> None:
        pending = self._pending
        control_keys = self._control_keys
        lock = self._backlog_lock
        while pending:
            kind, key, payload, log_ns, publish_ns, encoding, size = pending.popleft()
            with lock:
                self._pending_bytes -= size
            channel_id = self._channels.get(key)
            if channel_id is None:
                channel_id = self._register_channel(kind, key, encoding)
            if key in control_keys:
                self._heard_control(key, log_ns)
            elif kind == KIND_LIVELINESS:
                self._heard_liveliness(key, payload, log_ns)
            self._add(channel_id, key, payload, log_ns, publish_ns)
            if self._foxglove is not None:
                derive_foxglove(self._foxglove, kind, key, payload, log_ns)

    def _mark_drops(self) -> None:
        """A gap marker for the samples dropped since the last one (the backlog was full), if any."""
        with self._backlog_lock:
            drops, self._unmarked_drops = self._unmarked_drops, None
        if drops is not None:
            count, first_ns, last_ns = drops
            self._write_gap({"reason": GAP_REASON_DROPPED, "start_ns": first_ns, "end_ns": last_ns,
                             "duration_s": round((last_ns - first_ns) / 1e9, 6), "dropped": count,
                             "max_backlog_bytes": self.max_backlog_bytes})

    def _add(self, channel_id: int, key: str, payload: bytes, log_ns: int, publish_ns: int | None) -> None:
        sequence = self._sequence[key] = self._sequence.get(key, 0) + 1
        self._writer.add_message(channel_id, log_time=log_ns, data=payload,
                                 publish_time=publish_ns if publish_ns is not None else log_ns,
                                 sequence=sequence & 0xFFFFFFFF)
        self.counts[key] += 1

    # -- gap markers (writer thread)

    def _heard_control(self, key: str, log_ns: int) -> None:
        last = self._last_control
        if last is not None:
            last_ns, last_key, dropped_then = last
            if self.gap_threshold_s > 0 and log_ns - last_ns > self.gap_threshold_s * 1e9:
                marker = {"reason": GAP_REASON_SILENCE, "start_ns": last_ns, "end_ns": log_ns,
                          "duration_s": round((log_ns - last_ns) / 1e9, 6), "threshold_s": self.gap_threshold_s,
                          "streams": list(GAP_STREAMS), "last_topic": last_key, "next_topic": key}
                if self.dropped > dropped_then:  # the recorder itself dropped samples meanwhile
                    marker["recorder_dropped"] = True
                self._write_gap(marker)
            elif log_ns < last_ns:  # callbacks on several threads: keep the latest receive time
                return
        self._last_control = (log_ns, key, self.dropped)

    def _heard_liveliness(self, key: str, payload: bytes, log_ns: int) -> None:
        site = TopicInfo.of(key).site
        try:
            alive = bool(json.loads(payload)["alive"])
        except (ValueError, KeyError, TypeError):
            return
        present = self._alive.setdefault(site, set())
        if alive:
            present.add(key)
            gone = self._gone.pop(site, None)
            if gone is not None:
                gone_ns, gone_key = gone
                self._write_gap({"reason": GAP_REASON_LIVELINESS, "start_ns": gone_ns, "end_ns": log_ns,
                                 "duration_s": round((log_ns - gone_ns) / 1e9, 6), "site": site,
                                 "gone": gone_key, "back": key})
        elif key in present:
            present.discard(key)
            if not present:
                self._gone[site] = (log_ns, key)

    def _write_gap(self, marker: dict) -> None:
        topic = gap_topic(self.session_name)
        channel_id = self._channels.get(topic)
        if channel_id is None:
            channel_id = self._register_channel(KIND_GAP, topic, "")
        self._add(channel_id, topic, json.dumps(marker).encode(), marker["end_ns"], marker["end_ns"])
        self.gaps.append(marker)
        self.gap_count += 1

    def _register_channel(self, kind: str, key: str, zenoh_encoding: str) -> int:
        info = TopicInfo.of(key)
        schema_id = 0
        schema = _schema_of(kind, info.site, info.stream)
        if kind == KIND_SAMPLE:
            message_encoding = "msgpack" if schema is not None else (zenoh_encoding or "zenoh/bytes")
            if info.session == self.session_name and info.stream in GAP_STREAMS and len(key.split("/")) == 4:
                self._control_keys.add(key)
        else:
            message_encoding = "json"
        if schema is not None:
            name, data = schema
            schema_id = self._schemas.get(name) or self._writer.register_schema(name, "jsonschema", data)
            self._schemas[name] = schema_id
        channel_id = self._writer.register_channel(key, message_encoding, schema_id, metadata={
            "kind": kind, "session": info.session, "site": info.site, "stream": info.stream,
            "zenoh_encoding": zenoh_encoding,
        })
        self._channels[key] = channel_id
        self.counts.setdefault(key, 0)
        return channel_id


def derive_foxglove(channels: FoxgloveChannels, kind: str, key: str, payload: bytes, log_ns: int) -> None:
    """Feed one recorded message to the Foxglove channels (samples and status replies; the rest has none)."""
    if kind == KIND_SAMPLE:
        channels.add_sample(key, payload, log_ns)
    elif kind == KIND_STATUS:
        channels.add_status(payload, log_ns)


def _fsync_directory(directory: Path) -> None:
    """fsync a directory, so that a file just created in it keeps its name after a crash (POSIX)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return  # not openable as a file (e.g. Windows): nothing to sync
    try:
        os.fsync(fd)
    except OSError:
        pass  # some file systems cannot sync a directory
    finally:
        os.close(fd)


# ----------------------------------------------------------------------------- reading

@dataclass(frozen=True)
class RecordedMessage:
    topic: str  # the key expression it was received on
    kind: str  # KIND_SAMPLE | KIND_STATUS | KIND_LIVELINESS | KIND_GAP
    stream: str
    message_encoding: str
    log_time_ns: int
    publish_time_ns: int
    data: bytes


@dataclass
class RecordingInfo:
    """What reading a recording found besides messages (filled in as :class:`Recording` is iterated);
    for a split set, over all its parts (``metadata``, ``library`` and ``profile`` from the first)."""

    library: str = ""
    profile: str = ""
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    complete: bool = False  # every part's footer was reached: the recorder finished cleanly
    truncated: bool = False  # a part ends without its footer (a killed recorder, a power cut)
    valid_bytes: int = 0  # the parts' bytes read as complete records (their size when they end at one)
    size_bytes: int = 0  # the parts' sizes
    parts: list[str] = field(default_factory=list)  # the files read, in order


class Recording:
    """One pass over a recording's messages, in file order, tolerant of a truncated tail.

    ``path``: an MCAP file, or the first file of a split recording (then its parts follow, see
    :func:`recording_parts`), or a directory holding one recording. A file that was being
    written when its recorder was killed ends without summary and footer and maybe inside a
    chunk: iteration stops at its last complete record and sets ``info.truncated``. Anything
    else unreadable raises :class:`UserError`.
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.exists():
            raise UserError(f"{self.path}: no such file")
        self.parts = recording_parts(self.path)
        self.info = RecordingInfo()

    def __iter__(self) -> Iterator[RecordedMessage]:
        info = self.info
        info.parts = [str(part) for part in self.parts]
        complete = True
        for part in self.parts:
            yield from self._read_file(part, info.valid_bytes)
            complete = complete and self._footer_seen
        info.complete = complete

    def _read_file(self, path: Path, bytes_before: int) -> Iterator[RecordedMessage]:
        """The messages of one file; adds what it finds to ``self.info``."""
        channels: dict[int, Channel] = {}
        self._footer_seen = False
        info = self.info
        with open(path, "rb") as f:
            info.size_bytes += os.fstat(f.fileno()).st_size
            reads = _ExactReads(f)
            records = StreamReader(reads, validate_crcs=True).records
            footer_seen = False
            try:
                for record in records:
                    # A record (all of a chunk's, for its messages) is yielded once read whole.
                    info.valid_bytes = bytes_before + reads.offset
                    if isinstance(record, Message):
                        channel = channels.get(record.channel_id)
                        if channel is None:
                            raise UserError(f"{path}: corrupt MCAP file: message on unknown channel "
                                            f"{record.channel_id}")
                        yield RecordedMessage(channel.topic, channel.metadata.get("kind", KIND_SAMPLE),
                                              channel.metadata.get("stream", TopicInfo.of(channel.topic).stream),
                                              channel.message_encoding, record.log_time, record.publish_time,
                                              record.data)
                    elif isinstance(record, Channel):
                        channels[record.id] = record
                    elif isinstance(record, Header):
                        if not info.library:
                            info.library, info.profile = record.library, record.profile
                    elif isinstance(record, Metadata):
                        info.metadata.setdefault(record.name, dict(record.metadata))
                    elif isinstance(record, Footer):
                        footer_seen = True
                # Complete only if the closing magic after the footer was read too.
                self._footer_seen = footer_seen
                info.valid_bytes = bytes_before + reads.offset
            except EndOfFile:
                info.truncated = True
            except UserError:
                raise
            except (McapError, ValueError, msgspec.DecodeError, UnicodeDecodeError, OSError) as exc:
                if "magic" in str(exc).lower() or type(exc).__name__ == "InvalidMagic":
                    raise UserError(f"{path}: not an MCAP file") from None
                raise UserError(f"{path}: corrupt MCAP file: {type(exc).__name__}: {exc}") from None
            except Exception as exc:  # zstd/lz4 errors on a damaged chunk
                raise UserError(f"{path}: corrupt MCAP file: {type(exc).__name__}: {exc}") from None


def recording_parts(path: str | Path) -> list[Path]:
    """The files of the recording at ``path``, in order.

    A file: itself, followed by its later parts when it is part 1 of a split recording (the files
    :func:`part_path` names that carry the same ``recording_id``); a later part alone is just
    itself. A directory: the parts of the one recording it holds (a UserError if none or several).
    A missing middle part is a UserError (the set would read with a hole in it).
    """
    path = Path(path)
    if path.is_dir():
        return _parts_in_directory(path)
    if not path.is_file():
        raise UserError(f"{path}: no such file")
    metadata = _recording_metadata(path)
    if metadata is None or metadata.get("part") != "1" or not metadata.get("recording_id"):
        return [path]
    recording_id = metadata["recording_id"]
    found: dict[int, Path] = {}
    for candidate in path.parent.glob(f"{path.stem}{PART_SUFFIX}*{path.suffix}"):
        number = candidate.name[len(path.stem) + len(PART_SUFFIX):len(candidate.name) - len(path.suffix)]
        if not number.isdigit() or part_path(path, int(number)) != candidate:
            continue
        other = _recording_metadata(candidate)
        if other is not None and other.get("recording_id") == recording_id and other.get("part") == str(int(number)):
            found[int(number)] = candidate
    parts = [path]
    for number in range(2, max(found, default=1) + 1):
        if number not in found:
            raise UserError(f"{part_path(path, number)}: missing: part {number} of the recording {path}, "
                            f"which has parts up to {max(found)}")
        parts.append(found[number])
    return parts


def _parts_in_directory(directory: Path) -> list[Path]:
    firsts = []
    for candidate in sorted(directory.glob("*.mcap")):
        metadata = _recording_metadata(candidate)
        if metadata is None or metadata.get("part", "1") == "1":
            firsts.append(candidate)
    if not firsts:
        raise UserError(f"{directory}: no recording (.mcap file) in this directory")
    if len(firsts) > 1:
        names = ", ".join(first.name for first in firsts[:4]) + (", ..." if len(firsts) > 4 else "")
        raise UserError(f"{directory}: holds {len(firsts)} recordings ({names}): name the first file of one")
    return recording_parts(firsts[0])


def _recording_metadata(path: Path) -> dict[str, str] | None:
    """The recorder's metadata record of a file (right after its header), None if it has none or is unreadable."""
    try:
        with open(path, "rb") as f:
            for record in StreamReader(_ExactReads(f), validate_crcs=True).records:
                if isinstance(record, Metadata) and record.name == RECORDING_METADATA:
                    return dict(record.metadata)
                if not isinstance(record, (Header, Metadata)):
                    return None  # the recorder writes it before anything else
    except Exception:  # not an MCAP file, cut in its header...: not a part of a set
        return None
    return None


class _ExactReads:
    """A binary file whose ``read(n)`` returns n bytes or raises ``EndOfFile``.

    ``mcap``'s stream reader raises ``EndOfFile`` only at a record boundary; a file cut
    inside a record (a killed writer) would otherwise surface as a struct or CRC error.
    """

    def __init__(self, f):
        self._f = f
        self.offset = 0  # bytes returned so far

    def read(self, n: int = -1) -> bytes:
        data = self._f.read(n)
        if n is not None and 0 <= n != len(data):
            raise EndOfFile()
        self.offset += len(data)
        return data


def read_recording(path: str | Path) -> Recording:
    """An iterable of the recording's :class:`RecordedMessage`: a file, a split set's first file or its
    directory (see :class:`Recording`)."""
    return Recording(path)


def decode_payload(message: RecordedMessage):
    """The payload as plain Python data (dicts, lists...), or None if it does not decode."""
    try:
        if message.message_encoding == "json":
            return json.loads(message.data)
        site = TopicInfo.of(message.topic).site
        if message_type(site, message.stream) is not None and message.message_encoding == "msgpack":
            return msgspec.to_builtins(site_decoder_for(site, message.stream).decode(message.data))
        if message.message_encoding == "msgpack":
            return msgspec.msgpack.decode(message.data)
    except (msgspec.DecodeError, msgspec.ValidationError, ValueError):
        return None
    return None


def summarize(path: str | Path) -> dict:
    """Per channel: count, first/last log time (ns and ISO UTC), span (s), rate (Hz), a decoded sample;
    ``gaps``: the recorder's gap markers, decoded, with ISO ``start``/``end``, in file order."""
    recording = read_recording(path)
    channels: dict[str, dict] = {}
    gaps: list[dict] = []
    first = last = None
    for message in recording:
        if message.kind == KIND_GAP:
            gap = decode_payload(message)
            if isinstance(gap, dict) and isinstance(gap.get("start_ns"), int) and isinstance(gap.get("end_ns"), int):
                gaps.append({**gap, "topic": message.topic, "start": _iso(gap["start_ns"]),
                             "end": _iso(gap["end_ns"])})
        ch = channels.get(message.topic)
        if ch is None:
            ch = channels[message.topic] = {"kind": message.kind, "stream": message.stream,
                                            "message_encoding": message.message_encoding, "count": 0,
                                            "first_ns": message.log_time_ns, "last_ns": message.log_time_ns,
                                            "sample": decode_payload(message)}
        ch["count"] += 1
        ch["first_ns"] = min(ch["first_ns"], message.log_time_ns)
        ch["last_ns"] = max(ch["last_ns"], message.log_time_ns)
        first = message.log_time_ns if first is None else min(first, message.log_time_ns)
        last = message.log_time_ns if last is None else max(last, message.log_time_ns)
    for ch in channels.values():
        ch["span_s"] = round((ch["last_ns"] - ch["first_ns"]) / 1e9, 6)
        ch["rate_hz"] = round((ch["count"] - 1) / ch["span_s"], 3) if ch["span_s"] > 0 else None
        ch["first"], ch["last"] = _iso(ch["first_ns"]), _iso(ch["last_ns"])
    info = recording.info
    return {
        "path": str(recording.path),
        "parts": info.parts,
        "complete": info.complete,
        "truncated": info.truncated,
        "size_bytes": info.size_bytes,
        "valid_bytes": info.valid_bytes,
        "library": info.library,
        "recording": info.metadata.get(RECORDING_METADATA, {}),
        "messages": sum(ch["count"] for ch in channels.values()),
        "first": _iso(first) if first is not None else None,
        "last": _iso(last) if last is not None else None,
        "span_s": round((last - first) / 1e9, 6) if first is not None else 0.0,
        "channels": dict(sorted(channels.items())),
        "gaps": gaps,
    }


def _iso(ns: int) -> str:
    return dt.datetime.fromtimestamp(ns / 1e9, tz=dt.timezone.utc).isoformat(timespec="microseconds")


def repair(src: str | Path, dst: str | Path) -> dict:
    """Rewrite a (possibly truncated) recording as a finished MCAP file, its Foxglove channels derived afresh
    from the received bytes; returns its :func:`summarize`. A split set (``src`` its first file or its
    directory) becomes one file."""
    return _rewrite(src, dst, "--repair", "repaired")


def convert_for_foxglove(src: str | Path, dst: str | Path) -> dict:
    """A finished copy of any telecath recording (older ones without Foxglove channels too) with the
    Foxglove channels derived from its received bytes (:mod:`telecath.observe.foxglove_mcap`)."""
    return _rewrite(src, dst, "--to-foxglove", "converted for Foxglove")


def _rewrite(src: str | Path, dst: str | Path, flag: str, note: str) -> dict:
    src, dst = Path(src), Path(dst)
    recording = read_recording(src)
    if dst.resolve() in {part.resolve() for part in recording.parts}:
        raise UserError(f"{flag}: the output must be another file than the input")
    with open(dst, "wb") as f:
        writer = Writer(f)
        writer.start(profile=PROFILE, library=f"telecath {__version__} ({note})")
        channels: dict[str, int] = {}
        schemas: dict[str, int] = {}
        sequence: dict[int, int] = {}
        wrote_metadata = False
        derived: FoxgloveChannels | None = None
        for message in recording:
            if message.kind == KIND_FOXGLOVE:
                continue  # derived afresh below, from the received bytes
            if not wrote_metadata:
                _write_metadata(writer, recording)
                wrote_metadata = True
            channel_id = channels.get(message.topic)
            if channel_id is None:
                schema_id = 0
                info = TopicInfo.of(message.topic)
                schema = _schema_of(message.kind, info.site, message.stream)
                if schema is not None and message.message_encoding in ("msgpack", "json"):
                    schema_id = schemas.get(schema[0]) or writer.register_schema(schema[0], "jsonschema", schema[1])
                    schemas[schema[0]] = schema_id
                channel_id = channels[message.topic] = writer.register_channel(
                    message.topic, message.message_encoding, schema_id,
                    metadata={"kind": message.kind, "session": info.session, "site": info.site,
                              "stream": message.stream})
                sequence[channel_id] = 0
            sequence[channel_id] += 1
            writer.add_message(channel_id, log_time=message.log_time_ns, data=message.data,
                               publish_time=message.publish_time_ns, sequence=sequence[channel_id] & 0xFFFFFFFF)
            if derived is None:
                session = recording.info.metadata.get(RECORDING_METADATA, {}).get("session")
                derived = FoxgloveChannels(writer, session or TopicInfo.of(message.topic).session)
            derive_foxglove(derived, message.kind, message.topic, message.data, message.log_time_ns)
        if not wrote_metadata:
            _write_metadata(writer, recording)
        writer.finish()
    return summarize(dst)


def _write_metadata(writer: Writer, recording: Recording) -> None:
    """The recording's metadata records; a rewritten split set is one file (a new ``recording_id``, part 1)."""
    for name, data in recording.info.metadata.items():
        if name == RECORDING_METADATA and "recording_id" in data:
            data = {**data, "recording_id": uuid.uuid4().hex, "part": "1",
                    "rewritten_from_parts": str(len(recording.parts))}
        writer.add_metadata(name, data)


# ----------------------------------------------------------------------------- re-publishing

def live_sites(zenoh_session, session_name: str, timeout_s: float = 1.0) -> list[str]:
    """Liveliness tokens of running sites in ``session_name`` (keys)."""
    replies = zenoh_session.liveliness().get(f"{keys.ROOT}/{session_name}/*/alive/*", timeout=timeout_s)
    return sorted(str(reply.ok.key_expr) for reply in replies if reply.ok is not None)


def publish_recording(zenoh_session, path: str | Path, target_session: str | None = None, speed: float = 1.0,
                      on_progress: Callable[[int, int], None] | None = None,
                      stop: threading.Event | None = None, wait_for_subscribers_s: float = 0.0) -> dict:
    """Re-publish a recording's stream samples on their keys at recorded timing / ``speed``.

    Only ``sample`` channels are published (status replies and liveliness are not: a replay
    must not impersonate a site). ``target_session`` replaces the session chunk of every key.
    Publishers are reliable and block on congestion (a replay is not a control loop), with
    the stream's priority. ``wait_for_subscribers_s``: wait up to this long (s) for a matching
    subscriber before the first message. ``on_progress(done, total)`` is called now and then.
    Returns counts: ``published``, ``total``, ``per_topic``, ``wall_s``, ``stopped``.
    """
    if not (speed > 0 and speed < float("inf")):
        raise UserError(f"--speed: must be a finite number > 0, got {speed!r}")
    if target_session is not None:
        keys.check_session_name(target_session)
    topics: dict[str, str] = {}
    total = 0
    for message in read_recording(path):
        if message.kind == KIND_SAMPLE:
            topics.setdefault(message.topic, message.stream)
            total += 1
    publishers = {}
    for topic, stream in topics.items():
        qos = STREAM_QOS.get(stream)
        publishers[topic] = zenoh_session.declare_publisher(
            retarget_key(topic, target_session), congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
            priority=qos.priority if qos is not None else zenoh.Priority.DATA)
    stop = stop or threading.Event()
    deadline = time.monotonic() + wait_for_subscribers_s
    while publishers and wait_for_subscribers_s > 0 and time.monotonic() < deadline and not stop.is_set():
        if any(pub.matching_status.matching for pub in publishers.values()):
            break
        stop.wait(0.02)
    per_topic = {topic: 0 for topic in topics}
    published = 0
    start = time.monotonic()
    t0 = None
    try:
        for message in read_recording(path):
            if message.kind != KIND_SAMPLE:
                continue
            if t0 is None:
                t0 = message.log_time_ns
            delay = start + (message.log_time_ns - t0) / 1e9 / speed - time.monotonic()
            if delay > 0 and stop.wait(delay):
                break
            if stop.is_set():
                break
            publishers[message.topic].put(message.data)
            per_topic[message.topic] += 1
            published += 1
            if on_progress is not None and (published % 200 == 0 or published == total):
                on_progress(published, total)
    finally:
        for pub in publishers.values():
            pub.undeclare()
    return {"published": published, "total": total, "wall_s": round(time.monotonic() - start, 3),
            "stopped": stop.is_set(), "target_session": target_session,
            "per_topic": {retarget_key(t, target_session): n for t, n in per_topic.items()}}


__all__ = [
    "SessionRecorder", "Recording", "RecordedMessage", "RecordingInfo", "read_recording", "summarize",
    "decode_payload", "repair", "convert_for_foxglove", "publish_recording", "live_sites", "retarget_key",
    "stream_schema", "part_path", "recording_parts",
    "KIND_SAMPLE", "KIND_STATUS", "KIND_LIVELINESS", "KIND_GAP", "gap_topic",
]
