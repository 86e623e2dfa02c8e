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
_PUT = zenoh.SampleKind.PUT
MAX_BACKLOG = 500_000  # pending samples (about 4 min at the 2.25 kHz of a 1 kHz session)

_LIVELINESS_SCHEMA = {
    "title": "telecath.Liveliness",
    "type": "object",
    "properties": {"key": {"type": "string"}, "alive": {"type": "boolean"}},
    "required": ["key", "alive"],
}

_GAP_SCHEMA = {
    "title": "telecath.RecorderGap",
    "description": "The recorder heard nothing of the session (reason silence: no command/feedback sample; "
                   "reason liveliness: a site's token was gone) from start_ns to end_ns (ns since the UNIX epoch, "
                   "recorder receive times).",
    "type": "object",
    "properties": {
        "reason": {"type": "string", "enum": [GAP_REASON_SILENCE, GAP_REASON_LIVELINESS]},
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
    },
    "required": ["reason", "start_ns", "end_ns", "duration_s"],
}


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
    (0: no silence markers; liveliness gaps are always marked). ``clock``: the monotonic clock
    that schedules flushes and fsyncs (tests pass a fake one).
    """

    def __init__(self, zenoh_session, session_name: str, path: str | Path,
                 flush_interval_s: float = DEFAULT_FLUSH_INTERVAL_S,
                 status_interval_s: float = DEFAULT_STATUS_INTERVAL_S,
                 compression: str = "zstd", overwrite: bool = True,
                 fsync_interval_s: float | None = DEFAULT_FSYNC_INTERVAL_S,
                 gap_threshold_s: float = DEFAULT_GAP_THRESHOLD_S,
                 clock: Callable[[], float] = time.monotonic, foxglove: bool = True):
        if not flush_interval_s > 0:
            raise UserError(f"flush interval must be > 0 s, got {flush_interval_s!r}")
        if status_interval_s < 0:
            raise UserError(f"status interval must be >= 0 s, got {status_interval_s!r}")
        if fsync_interval_s is not None and not (math.isfinite(fsync_interval_s) and fsync_interval_s >= 0):
            raise UserError(f"fsync interval must be >= 0 s (or None: never), got {fsync_interval_s!r}")
        if not (math.isfinite(gap_threshold_s) and gap_threshold_s >= 0):
            raise UserError(f"gap threshold must be >= 0 s, got {gap_threshold_s!r}")
        self.zenoh = zenoh_session
        self.session_name = keys.check_session_name(session_name)
        self.path = Path(path)
        if self.path.exists() and not overwrite:
            raise UserError(f"{self.path}: already exists (choose another --out, or --force to overwrite)")
        if not self.path.parent.is_dir():
            raise UserError(f"{self.path}: directory {self.path.parent} does not exist")
        self.flush_interval_s = float(flush_interval_s)
        self.fsync_interval_s = None if fsync_interval_s is None else float(fsync_interval_s)
        self.status_interval_s = float(status_interval_s)
        self.gap_threshold_s = float(gap_threshold_s)
        self._clock = clock
        self._last_fsync_at = 0.0  # clock() at the last fsync (set by start)
        self._last_flush_at = 0.0  # clock() at the last flush (set by start)
        self._compression = compression
        self.foxglove = foxglove  # also write the Foxglove channels (telecath.observe.foxglove_mcap)
        self._foxglove: FoxgloveChannels | None = None
        self._pending: deque = deque()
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
        self._sequence: dict[int, int] = {}
        self.counts: dict[str, int] = {}  # topic -> messages written
        self.dropped = 0  # samples not recorded because the writer fell MAX_BACKLOG behind
        self.error: BaseException | None = None  # what stopped the writer thread, if anything
        self.started_ns: int | None = None
        self.bytes_written = 0
        self.flushes = 0  # periodic or requested flushes done by the writer thread
        self.fsyncs = 0  # os.fsync calls on the file
        self.synced_bytes = 0  # the file's size at its last fsync: what survives a power loss
        self.last_fsync_ns: int | None = None  # wall time of the last fsync
        self.gaps: list[dict] = []  # the gap markers written so far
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
        compression = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
        try:
            self._file = open(self.path, "wb")
        except OSError as exc:
            raise UserError(f"{self.path}: cannot write: {exc.strerror}") from None
        self._writer = Writer(self._file, compression=compression[self._compression])
        self._writer.start(profile=PROFILE, library=f"telecath {__version__} (mcap-python)")
        self.started_ns = time.time_ns()
        self._writer.add_metadata(RECORDING_METADATA, {
            "session": self.session_name,
            "started_unix_ns": str(self.started_ns),
            "zid": str(self.zenoh.zid()),
            "flush_interval_s": repr(self.flush_interval_s),
            "fsync_interval_s": "never" if self.fsync_interval_s is None else repr(self.fsync_interval_s),
            "gap_threshold_s": repr(self.gap_threshold_s),
            "protocol_version": str(PROTOCOL_VERSION),
        })
        if self.foxglove:
            self._foxglove = FoxgloveChannels(self._writer, self.session_name)
        self._writer.flush()
        try:
            self._fsync()  # the header and metadata, and (below) the file's directory entry
            if self.fsync_interval_s is not None:
                _fsync_directory(self.path.parent)
        except OSError as exc:
            self._file.close()
            raise UserError(f"{self.path}: cannot sync: {exc.strerror}") from None
        self._last_fsync_at = self._last_flush_at = self._clock()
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
        return {"path": str(self.path), "messages": self.message_count, "channels": len(self.counts),
                "dropped": self.dropped, "bytes": self.bytes_written, "synced_bytes": self.synced_bytes,
                "fsyncs": self.fsyncs, "gaps": len(self.gaps), "per_channel": dict(self.counts),
                "foxglove_messages": self._foxglove.messages if self._foxglove is not None else 0}

    # -- Zenoh callbacks: only append

    def _enqueue(self, item: tuple) -> None:
        if len(self._pending) >= MAX_BACKLOG:
            self.dropped += 1
            return
        self._pending.append(item)

    def _on_sample(self, sample) -> None:
        if sample.kind != _PUT:
            return
        self._enqueue((KIND_SAMPLE, str(sample.key_expr), sample.payload.to_bytes(), time.time_ns(),
                       ntp64_to_unix_ns(sample.timestamp), str(sample.encoding)))

    def _on_liveliness(self, sample) -> None:
        key = str(sample.key_expr)
        payload = json.dumps({"key": key, "alive": sample.kind == _PUT}).encode()
        self._enqueue((KIND_LIVELINESS, key, payload, time.time_ns(), ntp64_to_unix_ns(sample.timestamp), ""))

    def _status_loop(self) -> None:
        # One query per site: sites answer on the query's key, so a wildcard query would
        # record every site's replies on the one topic ``telecath/<s>/*/status``.
        status_keys = [keys.status_key(self.session_name, site) for site in keys.SITES]
        while not self._stop.is_set():
            for key in status_keys:
                try:
                    for reply in self.zenoh.get(key, timeout=min(0.5, max(self.status_interval_s, 0.1))):
                        if reply.ok is not None:
                            self._enqueue((KIND_STATUS, key, reply.ok.payload.to_bytes(), time.time_ns(),
                                           ntp64_to_unix_ns(reply.ok.timestamp), ""))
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
        if size <= self.synced_bytes:
            return
        os.fsync(self._file.fileno())
        self.synced_bytes = size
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
                    self._writer.flush()
                    self.bytes_written = self._file.tell()
                    last_flush = now
                    if (self.fsync_interval_s is not None
                            and now - self._last_fsync_at >= self.fsync_interval_s
                            and self.bytes_written > self.synced_bytes):
                        self._fsync()
                        self._last_fsync_at = now
                    self.flushes += 1  # after its fsync: a flush counted is a flush whose fsync is done
                    with self._cv:
                        self._flush_done = requested
                        self._cv.notify_all()
            self._writer.finish()
            self._file.flush()
            self.bytes_written = self._file.tell()
            self._fsync()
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
        while pending:
            kind, key, payload, log_ns, publish_ns, encoding = pending.popleft()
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

    def _add(self, channel_id: int, key: str, payload: bytes, log_ns: int, publish_ns: int | None) -> None:
        sequence = self._sequence[channel_id] = self._sequence[channel_id] + 1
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
        self._sequence[channel_id] = 0
        self.counts[key] = 0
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
    """What reading a file found besides messages (filled in as :class:`Recording` is iterated)."""

    library: str = ""
    profile: str = ""
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    complete: bool = False  # the footer was reached: the recorder finished cleanly
    truncated: bool = False  # the file ends without its footer (a killed recorder, a power cut)
    valid_bytes: int = 0  # the file's bytes read as complete records (its size when it ends at one)
    size_bytes: int = 0  # the file's size


class Recording:
    """One pass over an MCAP file's messages, in file order, tolerant of a truncated tail.

    A file that was being written when its recorder was killed ends without summary and
    footer and maybe inside a chunk: iteration stops at the last complete record and sets
    ``info.truncated``. Anything else unreadable raises :class:`UserError`.
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.is_file():
            raise UserError(f"{self.path}: no such file")
        self.info = RecordingInfo()

    def __iter__(self) -> Iterator[RecordedMessage]:
        channels: dict[int, Channel] = {}
        with open(self.path, "rb") as f:
            self.info.size_bytes = os.fstat(f.fileno()).st_size
            reads = _ExactReads(f)
            records = StreamReader(reads, validate_crcs=True).records
            footer_seen = False
            try:
                for record in records:
                    # A record (all of a chunk's, for its messages) is yielded once read whole.
                    self.info.valid_bytes = reads.offset
                    if isinstance(record, Message):
                        channel = channels.get(record.channel_id)
                        if channel is None:
                            raise UserError(f"{self.path}: corrupt MCAP file: message on unknown channel "
                                            f"{record.channel_id}")
                        yield RecordedMessage(channel.topic, channel.metadata.get("kind", KIND_SAMPLE),
                                              channel.metadata.get("stream", TopicInfo.of(channel.topic).stream),
                                              channel.message_encoding, record.log_time, record.publish_time,
                                              record.data)
                    elif isinstance(record, Channel):
                        channels[record.id] = record
                    elif isinstance(record, Header):
                        self.info.library, self.info.profile = record.library, record.profile
                    elif isinstance(record, Metadata):
                        self.info.metadata[record.name] = dict(record.metadata)
                    elif isinstance(record, Footer):
                        footer_seen = True
                # Complete only if the closing magic after the footer was read too.
                self.info.complete = footer_seen
                self.info.valid_bytes = reads.offset
            except EndOfFile:
                self.info.truncated = True
            except UserError:
                raise
            except (McapError, ValueError, msgspec.DecodeError, UnicodeDecodeError, OSError) as exc:
                if "magic" in str(exc).lower() or type(exc).__name__ == "InvalidMagic":
                    raise UserError(f"{self.path}: not an MCAP file") from None
                raise UserError(f"{self.path}: corrupt MCAP file: {type(exc).__name__}: {exc}") from None
            except Exception as exc:  # zstd/lz4 errors on a damaged chunk
                raise UserError(f"{self.path}: corrupt MCAP file: {type(exc).__name__}: {exc}") from None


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
    """An iterable of the file's :class:`RecordedMessage` (see :class:`Recording`)."""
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
    from the received bytes; returns its :func:`summarize`."""
    return _rewrite(src, dst, "--repair", "repaired")


def convert_for_foxglove(src: str | Path, dst: str | Path) -> dict:
    """A finished copy of any telecath recording (older ones without Foxglove channels too) with the
    Foxglove channels derived from its received bytes (:mod:`telecath.observe.foxglove_mcap`)."""
    return _rewrite(src, dst, "--to-foxglove", "converted for Foxglove")


def _rewrite(src: str | Path, dst: str | Path, flag: str, note: str) -> dict:
    src, dst = Path(src), Path(dst)
    if src.resolve() == dst.resolve():
        raise UserError(f"{flag}: the output must be another file than the input")
    recording = read_recording(src)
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
                for name, data in recording.info.metadata.items():
                    writer.add_metadata(name, data)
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
            for name, data in recording.info.metadata.items():
                writer.add_metadata(name, data)
        writer.finish()
    return summarize(dst)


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
    "stream_schema",
    "KIND_SAMPLE", "KIND_STATUS", "KIND_LIVELINESS", "KIND_GAP", "gap_topic",
]
