"""What both sites share around their control loop: Zenoh session, link, heartbeat,
liveliness token and the status queryable.

The loop only swaps its typed status snapshot (``live``, a :class:`telecath.core.status.SiteStatus`)
at a low rate; the status queryable adds the link statistics and loop jitter and encodes the JSON
on Zenoh's thread, so a status query never runs inside a control tick.
"""

from __future__ import annotations

import json
import secrets
import time
from collections.abc import Callable

import msgspec
import zenoh

from telecath.core import keys
from telecath.core.status import LoopStatus, RttStatus, SiteStatus, encode_json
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
        self.live: SiteStatus | None = None
        self.loop_status: Callable[[], LoopStatus] = LoopStatus
        self._token = None
        self._status_key = keys.status_key(self.session_name, site)
        self._queryable = self.zenoh.declare_queryable(self._status_key, self._on_status)

    def declare_alive(self, session_id: str) -> None:
        """Declare (or move) this run's liveliness token."""
        if self._token is not None:
            self._token.undeclare()
        self._token = self.zenoh.liveliness().declare_token(keys.liveliness_key(self.session_name, self.site,
                                                                              session_id))

    def leave(self) -> None:
        """Undeclare this run's liveliness token: the peer sees this site gone at once (a run that ended
        on purpose), while the summary and trace are still being written."""
        if self._token is not None:
            token, self._token = self._token, None
            try:
                token.undeclare()
            except Exception:
                pass

    def send_heartbeat(self, session_id: str, now: float) -> None:
        self.heartbeat_pub.put(self.heartbeat.outgoing(session_id, now))

    def on_peer_heartbeat(self, heartbeat, now: float) -> None:
        self.heartbeat.incoming(heartbeat, now)

    def status(self) -> SiteStatus | None:
        """The loop's latest snapshot with the link, round trip and loop figures of now (None before one)."""
        live = self.live
        if live is None:
            return None
        return msgspec.structs.replace(live, t=self.clock(), loop=self.loop_status(), link=self.link.stats_snapshot(),
                                       rtt_ms=RttStatus(**self.heartbeat.rtt.percentiles_ms()),
                                       link_dropped=self.link.drops.as_dict())

    def _on_status(self, query: zenoh.Query) -> None:
        try:
            status = self.status()
            payload = encode_json(status) if status is not None else None
        except Exception as exc:  # never let a status bug kill Zenoh's thread silently
            payload = json.dumps({"site": self.site, "error": repr(exc)}).encode()
        if payload is None:
            return  # not started yet: no reply rather than an incomplete one
        # Reply on our own key, not the query's: a wildcard query (``telecath/<s>/*/status``) would
        # otherwise get both sites' replies on one key, and Zenoh's consolidation keeps only one.
        query.reply(self._status_key, payload)

    def close(self) -> None:
        self.leave()
        if self._queryable is not None:
            try:
                self._queryable.undeclare()
            except Exception:
                pass
        self.link.close()
        self.zenoh.close()

