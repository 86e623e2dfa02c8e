"""Foxglove channels in an MCAP recording, derived from the exact received bytes as they are written.

:class:`FoxgloveChannels` sits beside the recorder's (or a conversion's) ``mcap`` writer: for
every sample of a typed stream of the recorded session and every status reply it decodes the
bytes and writes what :class:`~telecath.observe.foxglove_scene.FoxgloveScene` makes of them
(JSON mirrors with JSON Schema, the scene, transforms and poses in Foxglove's well-known
protobuf schemas) on channels whose metadata ``kind`` is ``foxglove``. The received bytes are
written unchanged by the caller, so replay and re-publishing never read these channels; a
repaired or converted file derives them afresh from the raw channels.
"""

from __future__ import annotations

import msgspec

from telecath.core.messages import message_type, site_decoder_for
from telecath.core.status import decode_status
from telecath.observe.foxglove_scene import ChannelSpec, FoxgloveMessage, FoxgloveScene

KIND_FOXGLOVE = "foxglove"  # a channel derived for Foxglove (JSON mirror or well-known schema)


class FoxgloveChannels:
    """Writes the Foxglove view of a session's samples into an open ``mcap.writer.Writer``.

    ``on_message(topic)``: called per message written (the recorder counts them per topic).
    ``undecodable``: samples of a typed stream whose bytes did not decode (skipped here; the raw
    channel still holds them).
    """

    def __init__(self, writer, session_name: str, on_message=None, scene: FoxgloveScene | None = None):
        self._writer = writer
        self._session = session_name
        self._on_message = on_message
        self.scene = scene or FoxgloveScene()
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._sequence: dict[int, int] = {}
        self.messages = 0
        self.undecodable = 0

    def add_sample(self, key: str, payload: bytes, log_ns: int) -> None:
        """A sample received on ``key`` (``telecath/<session>/<site>/<stream>``) at ``log_ns``."""
        parts = key.split("/")
        if len(parts) != 4 or parts[1] != self._session or message_type(parts[2], parts[3]) is None:
            return
        try:
            message = site_decoder_for(parts[2], parts[3]).decode(payload)  # tracker/tip is not follower/tip
        except (msgspec.DecodeError, msgspec.ValidationError):
            self.undecodable += 1
            return
        self._write(self.scene.sample(parts[2], parts[3], message, log_ns))

    def add_status(self, payload: bytes, log_ns: int) -> None:
        """A status queryable's reply (JSON) received at ``log_ns``."""
        try:
            status = decode_status(payload)
        except (msgspec.DecodeError, msgspec.ValidationError):
            self.undecodable += 1
            return
        self._write(self.scene.status(status, log_ns))

    def _write(self, messages: list[FoxgloveMessage]) -> None:
        for message in messages:
            channel_id = self._channels.get(message.channel.topic)
            if channel_id is None:
                channel_id = self._register(message.channel)
            sequence = self._sequence[channel_id] = self._sequence[channel_id] + 1
            self._writer.add_message(channel_id, log_time=message.log_time_ns, data=message.data,
                                     publish_time=message.log_time_ns, sequence=sequence & 0xFFFFFFFF)
            self.messages += 1
            if self._on_message is not None:
                self._on_message(message.channel.topic)

    def _register(self, channel: ChannelSpec) -> int:
        schema_id = self._schemas.get(channel.schema_name)
        if schema_id is None:
            schema_id = self._schemas[channel.schema_name] = self._writer.register_schema(
                channel.schema_name, channel.schema_encoding, channel.schema_data)
        channel_id = self._channels[channel.topic] = self._writer.register_channel(
            channel.topic, channel.message_encoding, schema_id,
            metadata={"kind": KIND_FOXGLOVE, "session": self._session, "site": "", "stream": channel.topic})
        self._sequence[channel_id] = 0
        return channel_id
