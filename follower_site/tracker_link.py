"""The follower site's tip tracker on Zenoh: a :class:`sim.tracker.TrackerSource` polled in the loop,
its samples published on ``telecath/<s>/tracker/tip`` (docs/protocol.md) and handed to the core.

The controller reads the samples in process (no network between tracker and controller: the
loop is closed at the bedside); the publication is for observers (recorder, dashboard) and for a
second follower process. QoS is the observer streams' (reliable, drops on congestion: the loop
never waits on it).
"""

from __future__ import annotations

from collections.abc import Sequence

from sim.tracker import TrackerSource
from telecath.core import keys
from telecath.core.messages import TrackerSample, encode
from transport.link import EVENTS


class TrackerLink:
    """One tracker source and its publisher. ``step(now, tip_cm)`` once per follower tick: the true
    tip (cm, (3,); a device bridge ignores it) in, the samples delivered by ``now`` out, published."""

    def __init__(self, zenoh_session, session_name: str, source: TrackerSource):
        self.source = source
        self.key = keys.tracker_key(session_name)
        self._publisher = zenoh_session.declare_publisher(
            self.key, congestion_control=EVENTS.congestion, priority=EVENTS.priority, express=EVENTS.express,
            reliability=EVENTS.reliability)
        self.published = 0
        self.last: TrackerSample | None = None

    def step(self, now: float, tip_cm: Sequence[float] | None) -> list[TrackerSample]:
        if tip_cm is not None:
            self.source.observe(now, tip_cm)
        samples = self.source.poll(now)
        for sample in samples:
            self._publisher.put(encode(sample))
        self.published += len(samples)
        if samples:
            self.last = samples[-1]
        return samples

    def status(self) -> dict:
        """For the follower's status: the source's own counts, what was published, the newest sample."""
        described = getattr(self.source, "status", None)
        out = dict(described()) if callable(described) else {}
        out["published"] = self.published
        out["last_t_measured"] = self.last.t_measured if self.last is not None else None
        return out

    def close(self) -> None:
        self._publisher.undeclare()


__all__ = ["TrackerLink"]
