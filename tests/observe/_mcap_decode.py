"""Decode every message of an MCAP file by its channel's declared encoding and schema, with the
``mcap``, ``protobuf``, ``jsonschema`` and ``msgspec`` libraries only (no telecath code): what
Foxglove or any other MCAP tool can do with the file."""

from __future__ import annotations

import json
from collections import Counter

import jsonschema
import msgspec
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader


def protobuf_class(schema_name: str, file_descriptor_set: bytes):
    """The message class named ``schema_name`` from a serialized FileDescriptorSet (dependencies first)."""
    files = list(descriptor_pb2.FileDescriptorSet.FromString(file_descriptor_set).file)
    pool = descriptor_pool.DescriptorPool()
    added: set[str] = set()
    while files:
        ready = [f for f in files if set(f.dependency) <= added]
        assert ready, f"{schema_name}: unresolvable dependencies {[f.dependency for f in files]}"
        for f in ready:
            pool.Add(f)
            added.add(f.name)
            files.remove(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))


def decode_every_message(path) -> tuple[dict[str, list], Counter]:
    """(topic -> decoded messages (dicts for JSON/msgpack, protobuf messages), encodings used per channel).

    Fails on an encoding it cannot decode, a JSON or msgpack message its JSON Schema rejects, or a
    protobuf message that does not parse."""
    decoded: dict[str, list] = {}
    encodings: Counter = Counter()
    classes: dict[int, object] = {}
    validators: dict[int, jsonschema.protocols.Validator] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            encoding = channel.message_encoding
            if channel.topic not in decoded:
                encodings[(encoding, schema.encoding if schema else "")] += 1
            if encoding in ("json", "msgpack"):
                value = json.loads(message.data) if encoding == "json" else msgspec.msgpack.decode(message.data)
                if schema is not None:
                    assert schema.encoding == "jsonschema", (channel.topic, schema.encoding)
                    if schema.id not in validators:
                        document = json.loads(schema.data)
                        validators[schema.id] = jsonschema.validators.validator_for(document)(document)
                    validators[schema.id].validate(value)
            elif encoding == "protobuf":
                assert schema is not None and schema.encoding == "protobuf", channel.topic
                if schema.id not in classes:
                    classes[schema.id] = protobuf_class(schema.name, schema.data)
                value = classes[schema.id].FromString(message.data)
            else:
                raise AssertionError(f"{channel.topic}: message encoding {encoding!r} is not decodable")
            decoded.setdefault(channel.topic, []).append(value)
    return decoded, encodings
