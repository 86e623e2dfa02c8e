"""The key space: ``telecath/<session>/<site>/<stream>``.

``session`` is the experiment/deployment name chosen with ``--session`` (e.g. ``lab1``);
it is not the random ``session_id`` inside messages, which changes every master run.
"""

from __future__ import annotations

import re

from telecath.core.errors import UserError

ROOT = "telecath"
SITES = ("master", "follower")
_NAME = re.compile(r"^[A-Za-z0-9_.-]+$")


def check_session_name(name: str, what: str = "--session") -> str:
    if not _NAME.match(name or ""):
        raise UserError(f"{what}: {name!r} is not a valid session name (letters, digits, '_', '-', '.')")
    return name


def stream_key(session: str, site: str, stream: str) -> str:
    return f"{ROOT}/{session}/{site}/{stream}"


def status_key(session: str, site: str) -> str:
    return stream_key(session, site, "status")


def liveliness_key(session: str, site: str, session_id: str) -> str:
    """Liveliness token of one run of a site; the run's ``session_id`` is the last chunk."""
    return f"{ROOT}/{session}/{site}/alive/{session_id}"


def liveliness_pattern(session: str, site: str) -> str:
    return f"{ROOT}/{session}/{site}/alive/*"


def session_pattern(session: str) -> str:
    return f"{ROOT}/{session}/**"


def shape_key(session: str) -> str:
    """The follower's catheter centerline for observers (``CatheterShape``, docs/protocol.md)."""
    return stream_key(session, "follower", "shape")


TRACKER = "tracker"  # the tip tracker's "site" chunk (sim/tracker.py; a device bridge publishes there too)


def tracker_key(session: str) -> str:
    """The tip tracker's measurements (``TrackerSample``, docs/protocol.md)."""
    return stream_key(session, TRACKER, "tip")
