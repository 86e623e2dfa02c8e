"""A minimal Foxglove WebSocket protocol client over ``websockets``, as
Foxglove itself talks to a server: read the advertised channels, subscribe, decode message data by
each channel's advertised encoding and schema (protobuf from its FileDescriptorSet, JSON)."""

from __future__ import annotations

import base64
import contextlib
import json
import socket
import struct
import time

from websockets.sync.client import connect

from tests.observe._mcap_decode import protobuf_class

# foxglove-sdk 0.30 speaks the Foxglove WebSocket protocol under its new name (the messages are those of
# foxglove.websocket.v1, which it no longer accepts in the handshake)
SUBPROTOCOL = "foxglove.sdk.v1"
MESSAGE_DATA = 0x01  # binary opcode: subscription id (u32), receive time (u64 ns), payload


def wait_for_port(port: int, timeout_s: float, host: str = "127.0.0.1") -> None:
    """Until something accepts TCP connections on ``port`` (the view process is starting)."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            socket.create_connection((host, port), timeout=1.0).close()
            return
        except OSError:
            assert time.monotonic() < deadline, f"nothing listens on {host}:{port} after {timeout_s} s"
            time.sleep(0.1)


@contextlib.contextmanager
def foxglove_client(port: int, host: str = "127.0.0.1"):
    """A :class:`FoxgloveClient` connected to ``ws://host:port``, closed when the block ends."""
    with connect(f"ws://{host}:{port}", subprotocols=[SUBPROTOCOL], open_timeout=20, max_size=None) as ws:
        assert ws.subprotocol == SUBPROTOCOL
        yield FoxgloveClient(ws)


class FoxgloveClient:
    def __init__(self, ws):
        self.ws = ws
        self.server_info: dict | None = None
        self.channels: dict[str, dict] = {}  # topic -> advertised channel
        self._subscriptions: dict[int, dict] = {}  # subscription id -> channel
        self._decoders: dict[int, object] = {}

    def _handle_text(self, text: str) -> None:
        message = json.loads(text)
        if message["op"] == "serverInfo":
            self.server_info = message
        elif message["op"] == "advertise":
            for channel in message["channels"]:
                self.channels[channel["topic"]] = channel

    def wait_for_channels(self, topics: set[str], timeout_s: float) -> None:
        """Read until every topic in ``topics`` has been advertised."""
        deadline = time.monotonic() + timeout_s
        while not topics <= set(self.channels):
            remaining = deadline - time.monotonic()
            assert remaining > 0, f"not advertised within {timeout_s} s: {sorted(topics - set(self.channels))}"
            try:
                frame = self.ws.recv(timeout=remaining)
            except TimeoutError:
                continue
            if isinstance(frame, str):
                self._handle_text(frame)

    def subscribe(self, topics: list[str]) -> None:
        subscriptions = []
        for topic in topics:
            channel = self.channels[topic]
            sub_id = len(self._subscriptions) + 1
            self._subscriptions[sub_id] = channel
            subscriptions.append({"id": sub_id, "channelId": channel["id"]})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subscriptions}))

    def _decode(self, sub_id: int, payload: bytes):
        channel = self._subscriptions[sub_id]
        if channel["encoding"] == "json":
            return json.loads(payload)
        assert channel["encoding"] == "protobuf" and channel["schemaEncoding"] == "protobuf", channel
        if sub_id not in self._decoders:
            self._decoders[sub_id] = protobuf_class(channel["schemaName"], base64.b64decode(channel["schema"]))
        return self._decoders[sub_id].FromString(payload)

    def messages(self, timeout_s: float):
        """Yield ``(topic, receive ns, decoded message)`` of the subscribed channels until ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while (remaining := deadline - time.monotonic()) > 0:
            try:
                frame = self.ws.recv(timeout=remaining)
            except TimeoutError:
                return
            if isinstance(frame, str):
                self._handle_text(frame)
                continue
            assert frame[0] == MESSAGE_DATA, f"unexpected binary opcode {frame[0]}"
            sub_id, log_ns = struct.unpack_from("<IQ", frame, 1)
            yield self._subscriptions[sub_id]["topic"], log_ns, self._decode(sub_id, frame[13:])
