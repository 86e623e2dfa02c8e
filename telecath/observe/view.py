"""The live view: a session served to Foxglove over its WebSocket protocol (``foxglove-sdk``), read-only.

:class:`LiveView` subscribes to ``telecath/<session>/**`` and queries the sites' status
queryables (never a publisher, queryable or token on the session), turns what it hears into
Foxglove messages with :class:`~telecath.observe.foxglove_scene.FoxgloveScene` (the same
channels as recordings, docs/recording.md) and logs them to a ``foxglove.WebSocketServer``;
Foxglove (app or desktop) connects to ``ws://HOST:PORT`` and ``deploy/foxglove/telecath.json``
lays the panels out.

Threads: Zenoh callbacks and a status thread (one query per site every ``status_interval_s``) only
append ``(key, bytes, receive ns)`` to a bounded deque (the oldest go first when a stalled worker lets
it fill: counted in ``dropped``); one worker thread decodes, derives and logs. The 1 kHz streams are
thinned before they are decoded (``VIEW_RATES_HZ``): a view needs 100 points a second, not 1000.
"""

from __future__ import annotations

import threading
import time
from collections import deque

import foxglove
import msgspec

from telecath.core import keys
from telecath.core.messages import STREAM_TYPES, decoder_for
from telecath.core.status import decode_status
from telecath.observe.foxglove_scene import TIP_MAX_HZ, ChannelSpec, FoxgloveMessage, FoxgloveScene, RateGate

DEFAULT_PORT = 8765
DEFAULT_STATUS_INTERVAL_S = 0.5
MAX_PENDING = 20_000  # samples waiting for the worker (about 9 s of a 1 kHz session)
# streams thinned before decoding (per second); the others (state 50 Hz, shape 30 Hz, events) pass whole
VIEW_RATES_HZ = {"command": 100.0, "feedback": 100.0, "heartbeat": 20.0, "tip": TIP_MAX_HZ}


class LiveView:
    """Serves one session to Foxglove clients; use as a context manager or :meth:`start`/:meth:`close`.

    ``port`` 0 picks a free one (:attr:`port` tells which). ``host``: the interface to listen on
    (127.0.0.1 by default; 0.0.0.0 to let other machines connect).
    """

    def __init__(self, zenoh_session, session_name: str, host: str = "127.0.0.1", port: int = DEFAULT_PORT,
                 status_interval_s: float = DEFAULT_STATUS_INTERVAL_S, scene: FoxgloveScene | None = None):
        self.zenoh = zenoh_session
        self.session_name = keys.check_session_name(session_name)
        self.host, self.requested_port = host, port
        self.status_interval_s = status_interval_s
        self.scene = scene or FoxgloveScene()
        self.context = foxglove.Context()
        self.server = None
        self._pending: deque = deque(maxlen=MAX_PENDING)
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._gates = {stream: RateGate(hz) for stream, hz in VIEW_RATES_HZ.items()}
        self._channels: dict[str, foxglove.Channel] = {}
        self._subscriber = None
        self._threads: list[threading.Thread] = []
        self.received = 0
        self.dropped = 0  # samples the deque let go because the worker fell behind
        self.logged = 0  # Foxglove messages logged
        self.undecodable = 0
        self.error: BaseException | None = None  # what stopped the worker, if anything

    @property
    def port(self) -> int:
        return self.server.port if self.server is not None else self.requested_port

    def __enter__(self) -> "LiveView":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def start(self) -> "LiveView":
        self.server = foxglove.start_server(name=f"telecath {self.session_name}", host=self.host,
                                            port=self.requested_port, context=self.context)
        try:
            self._subscriber = self.zenoh.declare_subscriber(keys.session_pattern(self.session_name), self._on_sample)
        except BaseException:
            self.close()
            raise
        self._threads = [threading.Thread(target=self._run, name="foxglove-view", daemon=True)]
        if self.status_interval_s > 0:
            self._threads.append(threading.Thread(target=self._status_loop, name="view-status", daemon=True))
        for thread in self._threads:
            thread.start()
        return self

    def close(self) -> None:
        if self._subscriber is not None:
            try:
                self._subscriber.undeclare()
            except Exception:  # the Zenoh session may be closed already
                pass
            self._subscriber = None
        self._stop.set()
        self._wake.set()
        for thread in self._threads:
            thread.join(5.0)
        self._threads.clear()
        for channel in self._channels.values():
            channel.close()
        self._channels.clear()
        if self.server is not None:
            self.server.stop()
            self.server = None

    def stats(self) -> dict:
        return {"received": self.received, "dropped": self.dropped, "logged": self.logged,
                "undecodable": self.undecodable, "channels": sorted(self._channels)}

    # -- Zenoh callback: only append

    def _on_sample(self, sample) -> None:
        self._enqueue(str(sample.key_expr), sample.payload.to_bytes())

    def _enqueue(self, key: str, payload: bytes) -> None:
        if len(self._pending) == MAX_PENDING:
            self.dropped += 1
        self._pending.append((key, payload, time.time_ns()))
        if len(self._pending) == 1:  # the worker drains all there is when it wakes (and every 50 ms anyway)
            self._wake.set()

    def _status_loop(self) -> None:
        status_keys = [keys.status_key(self.session_name, site) for site in keys.SITES]
        while not self._stop.is_set():
            for key in status_keys:
                try:
                    for reply in self.zenoh.get(key, timeout=min(0.5, self.status_interval_s)):
                        if reply.ok is not None:
                            self._enqueue(key, reply.ok.payload.to_bytes())
                except Exception:  # the session is closing under us
                    if self._stop.is_set():
                        return
            self._stop.wait(self.status_interval_s)

    # -- worker thread

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                self._wake.wait(0.05)
                self._wake.clear()
                self._drain()
        except BaseException as exc:  # kept for the caller (telecath view reports it)
            self.error = exc

    def _drain(self) -> None:
        pending = self._pending
        while pending:
            key, payload, ns = pending.popleft()
            self.received += 1
            parts = key.split("/")
            if len(parts) != 4 or parts[1] != self.session_name:
                continue
            site, stream = parts[2], parts[3]
            if stream == "status":
                self._status(payload, ns)
                continue
            if stream not in STREAM_TYPES:
                continue
            gate = self._gates.get(stream)
            if gate is not None and not gate.open(key, ns):
                continue
            try:
                message = decoder_for(stream).decode(payload)
            except (msgspec.DecodeError, msgspec.ValidationError):
                self.undecodable += 1
                continue
            self._log(self.scene.sample(site, stream, message, ns))

    def _status(self, payload: bytes, ns: int) -> None:
        try:
            status = decode_status(payload)
        except (msgspec.DecodeError, msgspec.ValidationError):
            self.undecodable += 1
            return
        self._log(self.scene.status(status, ns))

    def _log(self, messages: list[FoxgloveMessage]) -> None:
        for message in messages:
            channel = self._channels.get(message.channel.topic)
            if channel is None:
                channel = self._channels[message.channel.topic] = self._channel(message.channel)
            channel.log(message.data, log_time=message.log_time_ns)
            self.logged += 1

    def _channel(self, spec: ChannelSpec) -> foxglove.Channel:
        schema = foxglove.Schema(name=spec.schema_name, encoding=spec.schema_encoding, data=spec.schema_data)
        return foxglove.Channel(spec.topic, schema=schema, message_encoding=spec.message_encoding,
                                context=self.context)
