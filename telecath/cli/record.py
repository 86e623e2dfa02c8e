"""``telecath record``: write every stream of a session to an MCAP file, read-only on the network.

Progress (messages, rate, size, bytes fsynced, gaps) goes to stderr once a second;
SIGINT/SIGTERM or ``--duration`` finish the file cleanly (summary and footer, then fsync).
A SIGKILL loses at most the last ``--flush-interval`` (0.5 s) and leaves a file ``telecath
replay`` reads; an OS crash or power loss at most the last ``--fsync-interval`` (1 s)
rounded up to whole flush intervals (docs/recording.md, "Crash safety"). Every
``--split-minutes`` (10) the file is finished and the recording goes on in the next part,
``FILE.part0002.mcap``, ... (bounded memory; ``telecath replay FILE.mcap`` reads the whole set).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import signal
import sys
import threading
import time

from telecath.core.errors import UserError
from telecath.core.units import parse_duration

FSYNC_NEVER = "never"
DEFAULT_SPLIT_MINUTES = "10"
DEFAULT_MAX_BACKLOG_MB = "4"
MIN_MAX_BACKLOG_MB = 0.1
from transport.flags import add_session_argument, session_from_args
from transport.session import add_transport_arguments, open_session, transport_from_args

PROGRESS_PERIOD_S = 1.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_session_argument(parser)
    parser.add_argument("--out", required=True, metavar="FILE.mcap", help="MCAP file to write")
    parser.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    parser.add_argument("--duration", metavar="SECONDS", help="stop after this long (default: until Ctrl-C/SIGTERM)")
    parser.add_argument("--flush-interval", default="0.5s", metavar="DURATION",
                        help="close a chunk and flush the file to the OS this often: the most a kill -9 of the "
                             "recorder loses (default 0.5s)")
    parser.add_argument("--fsync-interval", default="1s", metavar="DURATION|never",
                        help="fsync the file at most this often, right after a flush: the most an OS crash or "
                             "power loss loses, rounded up to whole flush intervals (0: after every flush; "
                             "never: no fsync, e.g. on tmpfs; default 1s)")
    parser.add_argument("--gap-threshold", default="0.5s", metavar="DURATION",
                        help="mark a silence of the command/feedback streams longer than this as a gap in the "
                             "file (0: no silence markers; default 0.5s)")
    parser.add_argument("--split-minutes", default=DEFAULT_SPLIT_MINUTES, metavar="MINUTES",
                        help="finish the file and go on in the next part (FILE.part0002.mcap, ...) this often, "
                             "which bounds the recorder's memory; each part is a complete MCAP file and telecath "
                             "replay FILE.mcap reads them all (0: one file, memory grows ~8 MB per half hour; "
                             f"default {DEFAULT_SPLIT_MINUTES})")
    parser.add_argument("--max-backlog-mb", default=DEFAULT_MAX_BACKLOG_MB, metavar="MB",
                        help="the most received data (MB) waiting for the writer; beyond it samples are dropped, "
                             "counted and marked in the file (default 4: about 3.5 s of a 1 kHz session; raise it "
                             "on a loaded box or a slow disk, at the cost of that much memory)")
    parser.add_argument("--status-interval", default="1s", metavar="DURATION",
                        help="record the sites' status snapshots this often (0: never; default 1s)")
    parser.add_argument("--compression", default="zstd", choices=("zstd", "lz4", "none"),
                        help="chunk compression (default zstd)")
    parser.add_argument("--json", action="store_true", help="print the final counts as one JSON line on stdout")
    add_transport_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from telecath.observe.recording import SessionRecorder  # start-up: mcap loads when recording, not for --help

    session = session_from_args(args)
    duration = parse_duration(args.duration, "--duration") if args.duration is not None else None
    flush_interval = parse_duration(args.flush_interval, "--flush-interval")
    if flush_interval <= 0:
        raise UserError(f"--flush-interval: must be > 0, got {args.flush_interval!r}")
    fsync_interval = parse_fsync_interval(args.fsync_interval)
    split_interval = parse_split_minutes(args.split_minutes, flush_interval)
    max_backlog_bytes = parse_max_backlog_mb(args.max_backlog_mb)
    gap_threshold = parse_duration(args.gap_threshold, "--gap-threshold")
    status_interval = parse_duration(args.status_interval, "--status-interval")
    if not args.out.endswith(".mcap"):
        raise UserError(f"--out: expected a FILE.mcap path, got {args.out!r}")
    transport = require_endpoint(transport_from_args(args), "record")
    z = open_session(transport)
    try:
        recorder = SessionRecorder(z, session, args.out, flush_interval_s=flush_interval,
                                   status_interval_s=status_interval, compression=args.compression,
                                   overwrite=args.force, fsync_interval_s=fsync_interval,
                                   gap_threshold_s=gap_threshold, split_interval_s=split_interval,
                                   max_backlog_bytes=max_backlog_bytes)
        with stop_on_signals() as stop:
            recorder.start()
            started = time.monotonic()
            try:
                print(f"recording telecath/{session}/** to {args.out} (Ctrl-C to stop)", file=sys.stderr,
                      flush=True)
                _watch(recorder, stop, started, duration)
            finally:
                recorder.close()
        elapsed = time.monotonic() - started
    finally:
        z.close()
    if sys.stderr.isatty():
        print(file=sys.stderr)
    stats = recorder.stats()
    if recorder.error is not None:
        raise UserError(f"{args.out}: writing failed: {recorder.error}")
    print(f"recorded {stats['messages']} messages on {stats['channels']} channels in {elapsed:.1f} s "
          f"to {args.out} ({stats['bytes'] / 1e6:.2f} MB in {len(stats['parts'])} part(s), {stats['dropped']} "
          f"dropped, {stats['gaps']} gaps)",
          file=sys.stderr)
    if args.json:
        print(json.dumps({**stats, "duration_s": round(elapsed, 3), "session": session}))
    return 0


def parse_fsync_interval(text: str) -> float | None:
    """Seconds from ``--fsync-interval`` (``1s``, ``200ms``, ``0``), or None for ``never``."""
    if str(text).strip().lower() == FSYNC_NEVER:
        return None
    try:
        return parse_duration(text, "--fsync-interval")
    except UserError:
        raise UserError(f"--fsync-interval: expected a duration like 1s or 200ms, 0 (after every flush) or "
                        f"{FSYNC_NEVER}, got {text!r}") from None


def parse_split_minutes(text: str, flush_interval_s: float) -> float | None:
    """Seconds between parts from ``--split-minutes`` (minutes, fractions allowed), or None for 0 (one file)."""
    try:
        minutes = float(str(text).strip())
    except ValueError:
        minutes = math.nan
    if not math.isfinite(minutes) or minutes < 0:
        raise UserError(f"--split-minutes: expected a number of minutes >= 0 (0: one file), got {text!r}")
    if minutes == 0:
        return None
    if minutes * 60.0 < flush_interval_s:
        raise UserError(f"--split-minutes: {text!r} is shorter than --flush-interval ({flush_interval_s:g} s)")
    return minutes * 60.0


def parse_max_backlog_mb(text: str) -> int:
    """Bytes from ``--max-backlog-mb`` (MB, fractions allowed, at least MIN_MAX_BACKLOG_MB)."""
    try:
        megabytes = float(str(text).strip())
    except ValueError:
        megabytes = math.nan
    if not (math.isfinite(megabytes) and megabytes >= MIN_MAX_BACKLOG_MB):
        raise UserError(f"--max-backlog-mb: expected a number of MB >= {MIN_MAX_BACKLOG_MB:g}, got {text!r}")
    return int(megabytes * 1e6)


def require_endpoint(transport, what: str):
    """``transport`` if it can reach anyone (multicast scouting is off by default), else a UserError."""
    if not transport.connect and not transport.listen and not transport.multicast_scouting:
        raise UserError(f"{what} needs --connect ENDPOINT (a site's, peer's or router's), --listen, or --scouting")
    return transport


@contextlib.contextmanager
def stop_on_signals():
    """An Event set on SIGINT/SIGTERM while in the block; the previous handlers come back after."""
    stop = threading.Event()
    # Set from another thread: the handler may interrupt the main thread inside stop.wait().
    handler = lambda *_: threading.Thread(target=stop.set, daemon=True).start()  # noqa: E731
    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield stop
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


def _watch(recorder, stop: threading.Event, started: float, duration: float | None) -> None:
    """Print progress until ``stop`` is set, ``duration`` (s) has passed or the writer failed."""
    last_count, last_t = 0, started
    tty = sys.stderr.isatty()
    while True:
        now = time.monotonic()
        remaining = None if duration is None else started + duration - now
        if stop.is_set() or (remaining is not None and remaining <= 0) or recorder.error is not None:
            return
        stop.wait(PROGRESS_PERIOD_S if remaining is None else min(PROGRESS_PERIOD_S, remaining))
        now = time.monotonic()
        count = recorder.message_count
        rate = (count - last_count) / max(now - last_t, 1e-9)
        last_count, last_t = count, now
        synced = "not fsynced" if recorder.fsync_interval_s is None else f"{recorder.synced_bytes} B synced"
        line = (f"{now - started:6.1f} s  {count} messages  {rate:7.0f} msg/s  {len(recorder.counts)} channels  "
                f"{recorder.bytes_written / 1e6:.2f} MB  {synced}  {recorder.gap_count} gaps  "
                f"{recorder.dropped} dropped")
        print(f"\r{line}" if tty else line, end="" if tty else "\n", file=sys.stderr, flush=True)
