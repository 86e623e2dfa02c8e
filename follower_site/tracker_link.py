"""The follower site's tip tracker on Zenoh: a :class:`sim.tracker.TrackerSource` polled in the loop,
its samples published on ``telecath/<s>/tracker/tip`` (docs/protocol.md) and handed to the core.

The controller reads the samples in process (no network between tracker and controller: the
loop is closed at the bedside); the publication is for observers (recorder, dashboard) and for a
second follower process. QoS is the observer streams' (reliable, drops on congestion: the loop
never waits on it).

While the tracker delivers (a sample measured within ``alive_timeout_s``), a liveliness token
``telecath/<s>/tracker/alive/<id>`` is declared, so the master and observers see the tracker is
alive without decoding its stream; it is undeclared when the samples stop and declared again when
they come back (:meth:`TrackerLink.update_liveliness`, at the status rate, not every tick).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence

from sim.tracker import TrackerSource
from telecath.core import keys
from telecath.core.messages import TrackerSample, encode
from telecath.core.status import TrackerStatus
from transport.link import EVENTS

ALIVE_TIMEOUT_S = 0.15  # = follower_site.tip_control.TipControlConfig.tracker_timeout_s: fresh enough to close the loop
RATE_WINDOW_SAMPLES = 512  # delivery times kept for the measured rate (250 Hz for 2 s)


class TrackerLink:
    """One tracker source and its publisher. ``step(now, tip_cm)`` once per follower tick: the true
    tip (cm, (3,); a device bridge ignores it) in, the samples delivered by ``now`` out, published.
    ``token_id``: the last chunk of the liveliness token (the follower process's id)."""

    def __init__(self, zenoh_session, session_name: str, source: TrackerSource, token_id: str = "tracker",
                 alive_timeout_s: float = ALIVE_TIMEOUT_S):
        self.source = source
        self.key = keys.tracker_key(session_name)
        self.token_key = keys.liveliness_key(session_name, keys.TRACKER, token_id)
        self.alive_timeout_s = alive_timeout_s
        self._zenoh = zenoh_session
        self._publisher = zenoh_session.declare_publisher(
            self.key, congestion_control=EVENTS.congestion, priority=EVENTS.priority, express=EVENTS.express,
            reliability=EVENTS.reliability)
        self._token = None
        self._delivered_at: deque[float] = deque(maxlen=RATE_WINDOW_SAMPLES)
        self.published = 0
        self.last: TrackerSample | None = None
        self.silenced = False
        self.silenced_samples = 0  # delivered by the source after :meth:`silence`, thrown away

    def silence(self) -> None:
        """From now on the tracker delivers nothing (a pulled cable; ``telecath demo --fault stop-tracker``).
        Only sets a flag: safe from a signal handler."""
        self.silenced = True

    def step(self, now: float, tip_cm: Sequence[float] | None) -> list[TrackerSample]:
        if tip_cm is not None:
            self.source.observe(now, tip_cm)
        samples = self.source.poll(now)
        if self.silenced:
            self.silenced_samples += len(samples)
            return []
        for sample in samples:
            self._publisher.put(encode(sample))
            self._delivered_at.append(now)
        self.published += len(samples)
        if samples:
            self.last = samples[-1]
        return samples

    def fresh(self, now: float) -> bool:
        """A sample measured within ``alive_timeout_s`` of ``now`` arrived."""
        return self.last is not None and now - self.last.t_measured <= self.alive_timeout_s

    def update_liveliness(self, now: float) -> None:
        """Declare the token while the samples are fresh, undeclare it when they stop."""
        fresh = self.fresh(now)
        if fresh and self._token is None:
            self._token = self._zenoh.liveliness().declare_token(self.token_key)
        elif not fresh and self._token is not None:
            self._token.undeclare()
            self._token = None

    def snapshot(self, now: float) -> TrackerStatus:
        """The tracker's figures for the follower's status at ``now``."""
        counts = self.status()
        recent = sum(1 for t in self._delivered_at if t > now - 1.0)
        return TrackerStatus(
            source=str(counts.get("source", "")), rate_hz=counts.get("rate_hz"), latency_ms=counts.get("latency_ms"),
            noise_mm=counts.get("noise_mm"), samples=int(counts.get("samples", self.published)),
            delivered=self.published, dropped=int(counts.get("dropped", 0)) + self.silenced_samples,
            published=self.published, measured_rate_hz=float(recent),
            age_ms=round((now - self.last.t_measured) * 1e3, 1) if self.last is not None else None,
            alive=self._token is not None)

    def status(self) -> dict:
        """For the follower's status: the source's own counts, what was published, the newest sample."""
        described = getattr(self.source, "status", None)
        out = dict(described()) if callable(described) else {}
        out["published"] = self.published
        out["last_t_measured"] = self.last.t_measured if self.last is not None else None
        return out

    def close(self) -> None:
        if self._token is not None:
            self._token.undeclare()
            self._token = None
        self._publisher.undeclare()


__all__ = ["TrackerLink"]
