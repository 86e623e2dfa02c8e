"""Round-trip time without synchronized clocks, from mutually echoed heartbeats.

Each side sends ``Heartbeat(t_send=now, echo_t_send=<peer's last t_send>,
echo_hold_s=<how long we held it>)``. When our own ``t_send`` comes back echoed,
``rtt = now - echo_t_send - echo_hold_s`` is measured entirely on our clock.
"""

from __future__ import annotations

import math
import threading

from telecath.core.messages import Heartbeat
from transport.stats import RttWindow


MAX_RTT_S = 60.0  # a longer round trip is no measurement (an echo of a time we never sent)


class HeartbeatExchange:
    """Builds outgoing heartbeats and measures RTT from incoming ones (thread-safe)."""

    def __init__(self, site: str, rtt_window: int = 2000):
        self.site = site
        self.rtt = RttWindow(rtt_window)
        self._lock = threading.Lock()
        self._peer_t_send: float | None = None
        self._peer_received_at = 0.0
        self._seq = 0
        self.last_peer_heartbeat_at: float | None = None

    def outgoing(self, session_id: str, now: float) -> Heartbeat:
        with self._lock:
            self._seq += 1
            echo, hold = self._peer_t_send, 0.0
            if echo is not None:
                hold = now - self._peer_received_at
            return Heartbeat(site=self.site, session_id=session_id, seq=self._seq, t_send=now,
                             echo_t_send=echo, echo_hold_s=hold)

    def incoming(self, heartbeat: Heartbeat, now: float) -> float | None:
        """Account a peer heartbeat; returns the RTT sample (s) it yields, if any."""
        if heartbeat.site == self.site:
            return None
        if not math.isfinite(heartbeat.t_send):
            return None
        with self._lock:
            if self._peer_t_send is None or heartbeat.t_send > self._peer_t_send:
                self._peer_t_send = heartbeat.t_send
                self._peer_received_at = now
            self.last_peer_heartbeat_at = now
        if heartbeat.echo_t_send is None:
            return None
        rtt = now - heartbeat.echo_t_send - heartbeat.echo_hold_s
        # An echo of a time we never sent, a negative hold or a non-finite field: foreign or corrupt.
        if not (0.0 <= rtt <= MAX_RTT_S and 0.0 <= heartbeat.echo_hold_s):
            return None
        self.rtt.add(rtt)
        return rtt
