"""Typed publishers and subscribers over one Zenoh session, with QoS per stream,
impairment on the receive path and link statistics.

Receive path of every stream: Zenoh callback (bytes) -> :class:`ImpairedInlet`
(delay, jitter, loss, duplication) -> typed decode -> :class:`StreamStats` -> the
site's handler, which only drops the message into a mailbox.
"""

from __future__ import annotations

import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass

import msgspec
import zenoh

from telecath.core import keys
from telecath.core.messages import decoder_for, encode
from telecath.core.status import StreamStatus
from transport.impairment import DelayLine, ImpairedInlet, ImpairmentProfile
from transport.stats import StreamStats


@dataclass(frozen=True)
class StreamQoS:
    express: bool
    priority: zenoh.Priority
    congestion: zenoh.CongestionControl
    reliability: zenoh.Reliability


# Control streams: a late setpoint is worthless, so never queue or block for it.
CONTROL = StreamQoS(True, zenoh.Priority.REAL_TIME, zenoh.CongestionControl.DROP, zenoh.Reliability.BEST_EFFORT)
# Events (mode changes, faults) and observer streams: reliable on the link, but a congested
# queue drops rather than blocks: the control loop that publishes them never waits.
EVENTS = StreamQoS(False, zenoh.Priority.INTERACTIVE_HIGH, zenoh.CongestionControl.DROP, zenoh.Reliability.RELIABLE)

STREAM_QOS: dict[str, StreamQoS] = {
    "command": CONTROL,
    "feedback": CONTROL,
    "heartbeat": CONTROL,
    "state": EVENTS,
    "tip": EVENTS,
    "shape": EVENTS,
    "event": EVENTS,
}


# The largest site message is a few hundred bytes (FollowerState with a feeder): anything far larger
# on a site's key is garbage or a flood, dropped in the callback before it is copied or decoded.
MAX_PAYLOAD_BYTES = 64 * 1024


def direction_between(sender_site: str, receiver_site: str) -> str:
    if (sender_site, receiver_site) == ("master", "follower"):
        return "master_to_follower"
    if (sender_site, receiver_site) == ("follower", "master"):
        return "follower_to_master"
    raise ValueError(f"no direction from {sender_site!r} to {receiver_site!r}")


class DropCounter:
    """Thread-safe counts of dropped messages by reason."""

    def __init__(self):
        self._lock = threading.Lock()
        self._counts: Counter[str] = Counter()

    def add(self, reason: str, n: int = 1) -> None:
        with self._lock:
            self._counts[reason] += n

    def as_dict(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counts)

    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())


class TypedPublisher:
    def __init__(self, publisher: zenoh.Publisher, key: str):
        self._publisher = publisher
        self.key = key
        self.sent = 0

    def put(self, message: msgspec.Struct) -> None:
        self._publisher.put(encode(message))
        self.sent += 1

    def put_bytes(self, payload: bytes) -> None:
        self._publisher.put(payload)
        self.sent += 1


class TypedSubscriber:
    """One impaired, decoded, accounted stream from a peer site."""

    def __init__(self, link: "SiteLink", peer_site: str, stream: str,
                 handler: Callable[[object, float], None],
                 stats_filter: Callable[[object], bool] | None):
        self.stream = stream
        self.peer_site = peer_site
        self.direction = direction_between(peer_site, link.site)
        self.key = keys.stream_key(link.session_name, peer_site, stream)
        self.stats = StreamStats()
        self._decoder = decoder_for(stream)
        self._handler = handler
        self._stats_filter = stats_filter
        self._drops = link.drops
        self._clock = link.clock
        spec = link.profile.spec_for(self.direction, stream)
        self.inlet = ImpairedInlet(spec, link.profile.seed_for(self.direction, stream), self._deliver,
                                   link.delay_line, clock=link.clock)
        self._sub = link.session.declare_subscriber(self.key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        if len(sample.payload) > MAX_PAYLOAD_BYTES:  # never copied, never decoded
            self._drops.add(f"{self.stream}:oversize")
            return
        self.inlet.push(sample.payload.to_bytes())

    def _deliver(self, payload: bytes) -> None:
        now = self._clock()
        try:
            message = self._decoder.decode(payload)
        except (msgspec.DecodeError, msgspec.ValidationError):
            self._drops.add(f"{self.stream}:decode")
            return
        if self._stats_filter is not None and self._stats_filter(message):
            self.stats.observe(message.seq, message.t_send, now)
        self._handler(message, now)

    def undeclare(self) -> None:
        self._sub.undeclare()


class SiteLink:
    """Everything one site publishes and subscribes, over one Zenoh session.

    The delay line (for impairment) is shared by all subscribers of the site.
    """

    def __init__(self, session: zenoh.Session, session_name: str, site: str,
                 profile: ImpairmentProfile | None = None, clock: Callable[[], float] = time.monotonic):
        self.session = session
        self.session_name = session_name
        self.site = site
        self.profile = profile or ImpairmentProfile()
        self.clock = clock
        self.drops = DropCounter()
        self.delay_line = None if self.profile.is_zero() else DelayLine(
            clock, on_drop=lambda: self.drops.add("impairment:delay_line_full"))
        self.subscribers: dict[str, TypedSubscriber] = {}
        self._closables: list = []

    def publisher(self, stream: str) -> TypedPublisher:
        qos = STREAM_QOS[stream]
        key = keys.stream_key(self.session_name, self.site, stream)
        pub = self.session.declare_publisher(
            key, congestion_control=qos.congestion, priority=qos.priority, express=qos.express,
            reliability=qos.reliability,
        )
        self._closables.append(pub)
        return TypedPublisher(pub, key)

    def subscribe(self, peer_site: str, stream: str, handler: Callable[[object, float], None],
                  stats_filter: Callable[[object], bool] | None = lambda _m: True) -> TypedSubscriber:
        """stats_filter: which decoded messages count in the stream's statistics on arrival; None: none
        do (the consumer observes those it validated: ``subscriber.stats.observe``)."""
        sub = TypedSubscriber(self, peer_site, stream, handler, stats_filter)
        self.subscribers[f"{peer_site}/{stream}"] = sub
        self._closables.append(sub)
        return sub

    def stats_snapshot(self) -> dict[str, StreamStatus]:
        now = self.clock()
        return {
            name: StreamStatus(**sub.stats.snapshot(now), impairment=sub.inlet.spec.describe(),
                               impairment_dropped=sub.inlet.dropped_by_impairment)
            for name, sub in self.subscribers.items()
        }

    def close(self) -> None:
        for item in reversed(self._closables):
            try:
                item.undeclare()
            except Exception:
                pass
        self._closables.clear()
        if self.delay_line is not None:
            self.delay_line.close()
