"""The protocol's test vectors (vectors.toml, shipped with the package): CRC and COBS checks,
frames with their meaning, invalid frames with the error they must give, and byte streams with
the frames a decoder must find in them. Every implementation (this one, deploy/firmware's C
core) is tested against them, both ways."""

from __future__ import annotations

import tomllib
from importlib import resources

from transport.serial.messages import BY_NAME, Message

VECTORS_FILE = "vectors.toml"


def load_vectors() -> dict:
    """The parsed vectors file: keys ``crc``, ``cobs``, ``frame``, ``invalid``, ``stream``."""
    with resources.files("transport.serial").joinpath(VECTORS_FILE).open("rb") as fh:
        return tomllib.load(fh)


def message_from_fields(name: str, fields: dict) -> Message:
    """A message from a vector's ``fields`` (lists become tuples, the byte tail is hex)."""
    cls = BY_NAME[name]
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in fields.items()}
    if cls.TAIL and cls.TAIL in values:
        values[cls.TAIL] = bytes.fromhex(values[cls.TAIL])
    return cls(**values)


def fields_of(message: Message) -> dict:
    """The inverse of :func:`message_from_fields`: plain TOML-ready values."""
    out = {}
    for name in message.__struct_fields__:
        value = getattr(message, name)
        out[name] = value.hex() if isinstance(value, bytes) else list(value) if isinstance(value, tuple) else value
    return out


__all__ = ["load_vectors", "message_from_fields", "fields_of", "VECTORS_FILE"]
