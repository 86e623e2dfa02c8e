"""The master site: Zenoh in and out, the fixed-rate runner and device I/O around the core.

Every decision (engage and indexing, clutch, follower HOLD and loss, the coupling's master port)
is made by :class:`master_site.core.MasterCore`; this adapter reads the device, hands the core
what arrived, publishes its command and events and drives the handle's motors.
"""

from __future__ import annotations

from collections import deque

import msgspec
import zenoh
from dataclasses import dataclass

from master_site.core import MasterCore, MasterCoreConfig, MasterInbox
from master_site.device import MasterDevice
from master_site.device_io import read_master
from master_site.haptics import trace_row
from telecath.core import keys
from telecath.core.joints import Joints
from telecath.core.loop import LoopTimer, Periodic, StopFlag, run_fixed_rate
from telecath.core.messages import Feedback
from telecath.core.status import (EngageEvent, LoopStatus, MasterStatus, MasterSummary, NamedForces, NamedJoints,
                                  device_link_status)
from transport.mailbox import Mailbox
from transport.runtime import SiteRuntime, new_session_id

MAILBOX_SIZE = 256
EVENTS_KEPT = 100  # the newest engage / follower-hold events kept for the summary

@dataclass(frozen=True)
class MasterConfig:
    core: MasterCoreConfig = MasterCoreConfig()
    heartbeat_hz: float = 100.0
    status_hz: float = 20.0
    record_step_times: bool = False
    record_trace: bool = False  # keep a per-tick trace (experiments)

    @property
    def rate_hz(self) -> float:
        return self.core.rate_hz


class MasterSite:
    """Zenoh in and out, the fixed-rate runner and device I/O around a :class:`MasterCore`."""

    def __init__(self, runtime: SiteRuntime, device: MasterDevice, config: MasterConfig = MasterConfig(),
                 session_id: str | None = None):
        self.rt = runtime
        self.device = device
        self.config = config
        self.core = MasterCore(session_id or new_session_id(), config.core)
        self.session_id = self.core.session_id
        self.timer = LoopTimer(config.rate_hz, clock=runtime.clock)
        self.trace: list[tuple] = []
        self._feedback: Mailbox[tuple[Feedback, float]] = Mailbox(
            MAILBOX_SIZE, lambda: runtime.link.drops.add("feedback:mailbox_full"))
        self.feedback_seen_at: deque[tuple[int, float]] = deque(maxlen=100000)
        self.engage_events: deque[EngageEvent] = deque(maxlen=EVENTS_KEPT)
        self.step_events: list[dict] = []
        self._last_handle: Joints | None = None

        link = runtime.link
        self.command_pub = link.publisher("command")
        self.event_pub = link.publisher("event")
        link.subscribe("follower", "feedback", self._on_feedback, stats_filter=self._is_ours)
        link.subscribe("follower", "heartbeat", self._on_heartbeat, stats_filter=self._heartbeat_counts)
        self._follower_presence: Mailbox[bool] = Mailbox(MAILBOX_SIZE)
        self._liveliness_sub = runtime.zenoh.liveliness().declare_subscriber(
            keys.liveliness_pattern(runtime.session_name, "follower"), self._on_follower_liveliness, history=True)
        runtime.declare_alive(self.session_id)
        runtime.loop_status = lambda: LoopStatus(**self.timer.summary())

    def _is_ours(self, message: Feedback) -> bool:
        """Feedback that counts in the link statistics: bound to us (or to nobody) and usable."""
        return message.session_id in (self.session_id, "") and message.is_finite()

    def _heartbeat_counts(self, heartbeat) -> bool:
        return self.core.heartbeat_counts(heartbeat.session_id)

    def _on_heartbeat(self, heartbeat, t_recv: float) -> None:
        if self._heartbeat_counts(heartbeat):
            self.rt.on_peer_heartbeat(heartbeat, t_recv)

    def _on_feedback(self, fb: Feedback, t_recv: float) -> None:
        self._feedback.put((fb, t_recv))
        if self.config.record_step_times:
            self.feedback_seen_at.append((fb.command_seq, t_recv))

    def _on_follower_liveliness(self, sample: zenoh.Sample) -> None:
        self._follower_presence.put(sample.kind == zenoh.SampleKind.PUT)

    # ------------------------------------------------------------------ loop
    def run(self, stop: StopFlag, duration_s: float | None = None) -> None:
        run_fixed_rate(self.timer, stop, self.tick, [
            Periodic(self.config.heartbeat_hz, lambda now: self.rt.send_heartbeat(self.session_id, now)),
            Periodic(self.config.status_hz, self._update_live),
        ], duration_s)

    def tick(self, now: float) -> None:
        device = self.device
        device.update(now)
        reading = read_master(device)
        out = self.core.step(now, MasterInbox(self._feedback.drain(), self.rt.heartbeat.rtt.smoothed_s,
                                              self._follower_presence.drain()), reading)
        self.command_pub.put(out.command)
        device.servo_jf(out.force)
        for event in out.events:
            self.event_pub.put(event)
            if event.to_mode in ("ENGAGING", "FOLLOWER_HOLD"):
                name = "engage" if event.to_mode == "ENGAGING" else event.reason
                self.engage_events.append(EngageEvent(now, name, event.engage_epoch))
        if self.config.record_step_times:
            self._record_step(now, reading.handle, out.command.seq)
        if self.config.record_trace:
            self.trace.append(trace_row(now, device, self.core))

    def _record_step(self, now: float, handle: Joints, seq: int) -> None:
        if self._last_handle is not None and handle != self._last_handle:
            self.step_events.append({"seq": seq, "t_sent": now})
        self._last_handle = handle

    def set_scale(self, dof: int, value: float) -> None:
        """Change one DOF's mapping scale while running; the setpoint does not jump."""
        self.core.set_scale(dof, value)

    def _update_live(self, now: float) -> None:
        self.rt.live = self.snapshot(now)

    def snapshot(self, now: float) -> MasterStatus:
        """The core's and the handle's state now (the runtime adds link and loop figures)."""
        core, latest = self.core, self.core.feedback
        fb = latest[0] if latest is not None else None
        return MasterStatus(
            session=self.rt.session_name, t=now, mode=core.mode.value, mode_since=core.machine.since,
            mode_reason=core.machine.reason, engage_epoch=core.engage_epoch, session_id=self.session_id,
            handle=NamedJoints.of(self.device.measured_js()), setpoint=NamedJoints.of(core.setpoint),
            follower_measured=NamedJoints.of(fb.measured) if fb is not None else None,
            follower_mode=fb.mode.value if fb is not None else None,
            force=NamedForces.of(fb.force) if fb is not None else None,
            feedback_age_s=round(now - latest[1], 4) if latest is not None else None, seq=core.seq,
            dropped=dict(core.dropped), alarms=list(core.alarms), device_link=device_link_status(self.device, now),
            control=core.config.control)

    def summary(self) -> MasterSummary:
        self.rt.live = self.snapshot(self.rt.clock())
        record = self.config.record_step_times
        return MasterSummary(**msgspec.structs.asdict(self.rt.status()), engage_events=list(self.engage_events),
                             step_events=self.step_events if record else None,
                             feedback_seen_at=list(self.feedback_seen_at) if record else None)

    def close(self) -> None:
        try:
            self._liveliness_sub.undeclare()
        except Exception:
            pass
        self.device.close()

