"""The key space as the deployment's access control sees it: who may write each key of a session.

One table, :data:`KEY_SPACE`, says which role writes which key of ``telecath/<s>/`` and how
(publication, status queryable, liveliness token). The router's ACL is generated from it
(:mod:`transport.deployment.zenoh_configs`) and ``telecath deploy check`` verifies it against
the key-space table of docs/protocol.md (:func:`parse_protocol_table`). Reading is granted
session-wide to every identity of the session: observing is what observers are for, and the
sites' Zenoh sessions must hear who subscribes to their own keys.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from telecath.core import keys

PUBLICATION = "publication"
QUERYABLE = "queryable"
LIVELINESS = "liveliness"

SITE_ROLES = keys.SITES  # ("master", "follower")
OBSERVER = "observer"
ROLES = (*SITE_ROLES, OBSERVER)


@dataclass(frozen=True)
class KeyGrant:
    """One writable key of a session: ``key`` relative to ``telecath/<s>/``, written by ``writer``."""

    key: str
    kind: str
    writer: str

    def full_key(self, session: str) -> str:
        return f"{keys.ROOT}/{session}/{self.key}"


def _site_keys(site: str, streams: tuple[str, ...]) -> tuple[KeyGrant, ...]:
    return (
        *(KeyGrant(f"{site}/{stream}", PUBLICATION, site) for stream in streams),
        KeyGrant(f"{site}/status", QUERYABLE, site),
        KeyGrant(f"{site}/alive/*", LIVELINESS, site),
    )


# The streams each site publishes (transport.link.STREAM_QOS has their QoS). Observers write nothing.
SITE_STREAMS: dict[str, tuple[str, ...]] = {
    "master": ("command", "heartbeat", "event"),
    "follower": ("feedback", "heartbeat", "state", "tip", "shape", "event"),
}
# Keys outside a site's own chunk: the tip tracker (``telecath/<s>/tracker/tip``, keys.tracker_key) and its
# liveliness token (``tracker/alive/<follower id>``) are written by the follower's identity, the site (or a
# device bridge beside it) at the patient's bedside.
EXTRA_GRANTS: tuple[KeyGrant, ...] = (KeyGrant(f"{keys.TRACKER}/tip", PUBLICATION, "follower"),
                                      KeyGrant(f"{keys.TRACKER}/alive/*", LIVELINESS, "follower"))
KEY_SPACE: tuple[KeyGrant, ...] = (*(g for site in SITE_ROLES for g in _site_keys(site, SITE_STREAMS[site])),
                                   *EXTRA_GRANTS)


def grants_of(role: str) -> tuple[KeyGrant, ...]:
    return tuple(g for g in KEY_SPACE if g.writer == role)


# ----------------------------------------------------------------------------- docs/protocol.md

@dataclass(frozen=True)
class ProtocolRow:
    """A row of the key-space table of docs/protocol.md, expanded per site: ``key`` relative to
    ``telecath/<s>/`` (``<session_id>`` and similar placeholders become ``*``), its publisher site."""

    key: str
    publisher: str
    kind: str


_ROW = re.compile(r"^\|\s*`telecath/<s>/(?P<key>[^`]+)`\s*\|(?P<publisher>[^|]*)\|")
_PLACEHOLDER = re.compile(r"<(?!site>)[a-z_]+>")


def parse_protocol_table(markdown: str) -> list[ProtocolRow]:
    """The key-space rows of docs/protocol.md: ``<site>`` rows published by ``both`` become one
    row per site; a row is a liveliness token or a queryable when its line says so."""
    rows: list[ProtocolRow] = []
    for line in markdown.splitlines():
        match = _ROW.match(line.strip())
        if not match:
            continue
        key = _PLACEHOLDER.sub("*", match.group("key"))
        publisher = match.group("publisher").strip()
        line_text = line.lower()
        kind = LIVELINESS if "liveliness" in line_text else QUERYABLE if "queryable" in line_text else PUBLICATION
        if "<site>" in key:
            sites = SITE_ROLES
        else:
            sites = tuple(s for s in SITE_ROLES if publisher.startswith(s)) or (publisher.split()[0],)
        for site in sites:
            rows.append(ProtocolRow(key.replace("<site>", site), site, kind))
    return rows


def uncovered(rows: list[ProtocolRow], grants: tuple[KeyGrant, ...] = KEY_SPACE) -> list[ProtocolRow]:
    """The protocol rows no grant covers with the same key, writer and kind."""
    have = {(g.key, g.writer, g.kind) for g in grants}
    return [row for row in rows if (row.key, row.publisher, row.kind) not in have]
