"""Read-only observation of a session: status queries, never a publication on control keys."""

from __future__ import annotations

import threading

import msgspec

from telecath.core import keys
from telecath.core.status import AnyStatus, MasterStatus, decode_status
from transport.session import TransportConfig, open_session


class Observer:
    """Queries ``telecath/<session>/*/status`` and keeps the latest snapshot per site."""

    def __init__(self, session: str, connect: str | None = None, transport: TransportConfig | None = None,
                 query_timeout_s: float = 0.5):
        self.session = session
        transport = transport or TransportConfig(mode="peer", connect=(connect,) if connect else ())
        self._zenoh = open_session(transport)
        self._timeout = query_timeout_s
        self.latest: dict[str, AnyStatus] = {}
        self.undecodable = 0  # replies that were not a site status (counted, never shown as one)
        self._pace = threading.Event()

    def poll(self) -> dict[str, AnyStatus]:
        selector = f"{keys.ROOT}/{self.session}/*/status"
        for reply in self._zenoh.get(selector, timeout=self._timeout):
            if reply.ok is None:
                continue
            try:
                status = decode_status(reply.ok.payload.to_bytes())
            except (msgspec.DecodeError, msgspec.ValidationError):
                self.undecodable += 1
                continue
            self.latest["master" if isinstance(status, MasterStatus) else "follower"] = status
        return self.latest

    def wait_next(self, period_s: float) -> None:
        """Pace the polling loop (nothing to synchronize with: queries are stateless)."""
        self._pace.wait(period_s)

    def close(self) -> None:
        self._zenoh.close()

