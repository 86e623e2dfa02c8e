"""What both sites share around their control loop: Zenoh session, link, heartbeat,
liveliness token and the status queryable.

The loop only swaps a small ``live`` dict at a low rate; the status queryable composes
the full JSON snapshot (link statistics, drop counters, loop jitter) on Zenoh's
thread, so a status query never runs inside a control tick.
"""

from __future__ import annotations

import json
import secrets
import time
from collections.abc import Callable

import zenoh

from telecath.core import keys
from transport.heartbeat import HeartbeatExchange
from transport.impairment import ImpairmentProfile
from transport.link import SiteLink
from transport.session import TransportConfig, open_session


def new_session_id() -> str:
    """Random id of one run of the master (64 bits, hex)."""
    return secrets.token_hex(8)


class SiteRuntime:
    def __init__(self, site: str, session_name: str, transport: TransportConfig,
                 profile: ImpairmentProfile | None = None, clock: Callable[[], float] = time.monotonic):
        self.site = site
        self.session_name = keys.check_session_name(session_name)
        self.clock = clock
        self.zenoh: zenoh.Session = open_session(transport)
        self.transport = transport
        self.link = SiteLink(self.zenoh, self.session_name, site, profile, clock)
        self.heartbeat = HeartbeatExchange(site)
        self.heartbeat_pub = self.link.publisher("heartbeat")
        self.live: dict = {}
        self.status_extra: Callable[[], dict] = dict
        self._token = None
        self._status_key = keys.status_key(self.session_name, site)
        self._queryable = self.zenoh.declare_queryable(self._status_key, self._on_status)

    def declare_alive(self, session_id: str) -> None:
        """Declare (or move) this run's liveliness token."""
        if self._token is not None:
            self._token.undeclare()
        self._token = self.zenoh.liveliness().declare_token(keys.liveliness_key(self.session_name, self.site,
                                                                              session_id))

    def send_heartbeat(self, session_id: str, now: float) -> None:
        self.heartbeat_pub.put(self.heartbeat.outgoing(session_id, now))

    def on_peer_heartbeat(self, heartbeat, now: float) -> None:
        self.heartbeat.incoming(heartbeat, now)

    def status(self) -> dict:
        return {
            "site": self.site,
            "session": self.session_name,
            "t": self.clock(),
            **self.live,
            "link": self.link.stats_snapshot(),
            "rtt_ms": self.heartbeat.rtt.percentiles_ms(),
            "link_dropped": self.link.drops.as_dict(),
            **self.status_extra(),
        }

    def _on_status(self, query: zenoh.Query) -> None:
        try:
            payload = json.dumps(self.status(), default=_json_default)
        except Exception as exc:  # never let a status bug kill Zenoh's thread silently
            payload = json.dumps({"site": self.site, "error": repr(exc)})
        # Reply on our own key, not the query's: a wildcard query (``telecath/<s>/*/status``) would
        # otherwise get both sites' replies on one key, and Zenoh's consolidation keeps only one.
        query.reply(self._status_key, payload.encode())

    def close(self) -> None:
        for item in (self._queryable, self._token):
            if item is not None:
                try:
                    item.undeclare()
                except Exception:
                    pass
        self.link.close()
        self.zenoh.close()


def _json_default(obj):
    if hasattr(obj, "as_dict"):
        return obj.as_dict()
    if hasattr(obj, "value"):
        return obj.value
    raise TypeError(f"not JSON serializable: {type(obj).__name__}")
