"""The follower site: Zenoh in and out, the fixed-rate runner and device I/O around the core.

Zenoh callbacks only append to bounded mailboxes; every decision (validation, mode, watchdog,
HOLD) is made on the loop thread by :class:`follower_site.core.FollowerCore`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import msgspec
import zenoh

from follower_site.device import FollowerDevice, MechanismReporting
from follower_site.catheter_sim import TipPublisher
from follower_site.core import FollowerCore, FollowerCoreConfig, FollowerInbox
from follower_site.device_io import follower_tick
from follower_site.report import follower_status, follower_summary
from follower_site.rod_worker import LiveCatheter, RodShape
from follower_site.shape import DEFAULT_SHAPE_HZ, ShapePublisher, TipMapShape, wall_of
from follower_site.tracker_link import TrackerLink
from telecath.core import keys
from telecath.core.loop import LoopTimer, Periodic, StopFlag, run_fixed_rate
from telecath.core.messages import FeederState, FollowerState, MasterCommand
from telecath.core.status import FollowerStatus, FollowerSummary, LoopStatus, TipControlStatus
from transport.mailbox import Mailbox
from transport.runtime import SiteRuntime, new_session_id

MAILBOX_SIZE = 256


@dataclass(frozen=True)
class FollowerConfig:
    rate_hz: float = 1000.0
    state_hz: float = 50.0
    heartbeat_hz: float = 100.0
    status_hz: float = 20.0
    shape_hz: float = DEFAULT_SHAPE_HZ  # the centerline for observers (follower_site/shape.py); needs a catheter
    core: FollowerCoreConfig = FollowerCoreConfig()
    record_apply_times: bool = False  # keep (seq, t_applied) of every command (latency benchmark)


class FollowerSite:
    """Zenoh in and out, the fixed-rate runner and device I/O around a :class:`FollowerCore`.

    Closed control (``--control closed``, docs/closed_loop.md): ``tip_control`` (a
    :class:`follower_site.tip_control.TipController`) runs in the core's tick, fed by ``tracker`` (a
    :class:`sim.tracker.TrackerSource`, polled every tick through a :class:`TrackerLink` that
    publishes its samples and liveliness); a simulated tracker observes ``catheter``'s true tip."""

    def __init__(self, runtime: SiteRuntime, device: FollowerDevice, config: FollowerConfig = FollowerConfig(),
                 haptics=None, catheter=None, tip_control=None, tracker=None):
        if (tip_control is None) != (tracker is None):
            raise ValueError("closed control needs both a tip controller and a tracker source")
        self.rt = runtime
        # follower_site.catheter_sim.CatheterSim, or rod_worker.LiveCatheter (the live rod in the vessel, stepped
        # by the device's update: the loop only reads its newest sample): the simulated tip (None: no tip stream)
        self.catheter = catheter
        self.device = device
        self.config = config
        # a device with a feeder (follower_site.mechanism_device) reports its phase and faults
        self._mechanism = device if isinstance(device, MechanismReporting) else None
        self.instance_id = new_session_id()  # this process: a restarted follower engages only on a new engage
        self.core = FollowerCore(config.core, haptics=haptics, mechanism=self._mechanism is not None,
                                 instance_id=self.instance_id, tip_control=tip_control)
        self.control = "open" if tip_control is None else "closed"
        self.tracker_link = None if tracker is None else TrackerLink(
            runtime.zenoh, runtime.session_name, tracker, token_id=self.instance_id,
            alive_timeout_s=tip_control.config.tracker_timeout_s)
        self._control_state = self.core.control
        self.fallbacks = 0  # closed -> fallback (open loop on the model)
        self.tracker_lost = 0  # HOLDs for tracker_lost
        self._mailbox: Mailbox[tuple[MasterCommand, float]] = Mailbox(
            MAILBOX_SIZE, lambda: runtime.link.drops.add("command:mailbox_full"))
        self._presence: Mailbox[tuple[str, bool]] = Mailbox(MAILBOX_SIZE)
        self.timer = LoopTimer(config.rate_hz, clock=runtime.clock)
        self._state_seq = 0
        self.apply_times: list[tuple[int, float]] = []

        link = runtime.link
        # link statistics count the commands that pass the gate, observed after each step
        self._command_sub = link.subscribe("master", "command", self._on_command, stats_filter=None)
        link.subscribe("master", "heartbeat", self._on_heartbeat, stats_filter=self._heartbeat_counts)
        self.state_pub = link.publisher("state")
        self.feedback_pub = link.publisher("feedback")
        self.event_pub = link.publisher("event")
        self.tip_pub = TipPublisher(link) if catheter is not None else None
        self.shape_pub = ShapePublisher(link, _shape_source(catheter), wall_of(device)) if catheter is not None else None
        self._liveliness_sub = runtime.zenoh.liveliness().declare_subscriber(
            keys.liveliness_pattern(runtime.session_name, "master"), self._on_master_liveliness, history=True)
        runtime.declare_alive(self.instance_id)
        runtime.loop_status = lambda: LoopStatus(**self.timer.summary())

    @property
    def haptics(self):
        return self.core.haptics

    # -------------------------------------------------------------- callbacks (Zenoh threads)
    def _on_command(self, cmd: MasterCommand, t_recv: float) -> None:
        self._mailbox.put((cmd, t_recv))

    def _heartbeat_counts(self, heartbeat) -> bool:
        return self.core.heartbeat_counts(heartbeat.session_id)

    def _on_heartbeat(self, heartbeat, t_recv: float) -> None:
        if self._heartbeat_counts(heartbeat):
            self.rt.on_peer_heartbeat(heartbeat, t_recv)

    def _on_master_liveliness(self, sample: zenoh.Sample) -> None:
        session_id = str(sample.key_expr).rsplit("/", 1)[-1]
        self._presence.put((session_id, sample.kind == zenoh.SampleKind.PUT))

    # -------------------------------------------------------------- loop
    def run(self, stop: StopFlag, duration_s: float | None = None) -> None:
        cfg = self.config
        run_fixed_rate(self.timer, stop, self._tick_and_tip, [
            Periodic(cfg.state_hz, self._publish_state),
            Periodic(cfg.heartbeat_hz, lambda now: self.rt.send_heartbeat(self.core.bound_session or "", now)),
            Periodic(cfg.status_hz, self._update_live),
            *([Periodic(cfg.status_hz, self.tracker_link.update_liveliness)] if self.tracker_link is not None else []),
            *([Periodic(cfg.shape_hz, self._publish_shape)] if self.shape_pub is not None else []),
        ], duration_s)

    def _tick_and_tip(self, now: float) -> None:
        self.tick(now)
        if self.catheter is not None and self.catheter.maybe_step(now, self.device.measured_js()):
            self.tip_pub.put(self.catheter, self.core.bound_session or "", now, self.core.applied_seq)

    def tick(self, now: float) -> None:
        applied_before = self.core.applied_seq
        samples = self.tracker_link.step(now, _true_tip(self.catheter)) if self.tracker_link is not None else ()
        out = follower_tick(self.core, self.device, now, FollowerInbox(
            self._mailbox.drain(), self._presence.drain(), self.rt.heartbeat.rtt.smoothed_s, samples))
        if self.tracker_link is not None:
            self._count_control(out.events)
        if self.config.record_apply_times and self.core.applied_seq != applied_before:
            self.apply_times.append((self.core.applied_seq, now))
        for cmd, t_recv in out.accepted:
            self._command_sub.stats.observe(cmd.seq, cmd.t_send, t_recv)
        self.feedback_pub.put(out.feedback)
        for event in out.events:
            self.event_pub.put(event)

    def stop_tracker(self) -> None:
        """The tracker goes silent for good (fault injection; safe from a signal handler)."""
        if self.tracker_link is not None:
            self.tracker_link.silence()

    def _count_control(self, events) -> None:
        state = self.core.control
        if state == "fallback" and self._control_state == "closed":
            self.fallbacks += 1
        self._control_state = state
        self.tracker_lost += sum(1 for e in events if e.to_mode == "HOLD" and e.reason == "tracker_lost")

    def _publish_shape(self, now: float) -> None:
        self.shape_pub.put(self.core.bound_session or "", now, self.catheter.joints, self.core.applied_seq)

    def _publish_state(self, now: float) -> None:
        self._state_seq += 1
        c = self.core
        self.state_pub.put(FollowerState(
            session_id=c.bound_session or "", seq=self._state_seq, t_send=now, mode=c.mode,
            measured=self.device.measured_js(), commanded=self.device.setpoint_js(),
            last_command_seq=c.applied_seq, engage_epoch=c.engage_epoch, faults=list(c.faults),
            hold_since=c.hold_since, feeder=self._feeder_state(), control=c.control,
        ))

    def _feeder_state(self) -> FeederState | None:
        if self._mechanism is None:
            return None
        f = self._mechanism.feeder_status()
        return FeederState(phase=f["phase"], cart_gripper=f["cart_gripper"], forward_gripper=f["forward_gripper"],
                           cart_mm=f["cart_mm"], feeder_R_deg=f["feeder_R_deg"], strain_mm=f["strain_mm"],
                           rotation_desync_deg=f["rotation_desync_deg"], strokes=f["strokes"],
                           regrips=f["regrips"], faults=list(f["faults"]))

    def _update_live(self, now: float) -> None:
        self.rt.live = self.snapshot(now)

    def snapshot(self, now: float) -> FollowerStatus:
        """The core's and the device's state now (the runtime adds link and loop figures)."""
        status = follower_status(self.rt.session_name, now, self.core, self.device, self.catheter)
        if self.tracker_link is None:
            return status
        return msgspec.structs.replace(status, control=self.control, tracker=self.tracker_link.snapshot(now),
                                       tip_control=self._tip_control_status(now))

    def _tip_control_status(self, now: float) -> TipControlStatus:
        controller, core, last = self.core.tip_control, self.core, self.tracker_link.last
        figures = controller.status()
        since = controller.fallback_since
        target = core.tip_target
        fresh = target is not None and self.tracker_link.fresh(now)
        error = round(math.dist(target, last.position_cm), 4) if fresh else None
        return TipControlStatus(
            state=core.control, tip_target_cm=target, error_cm=error, fallbacks=self.fallbacks,
            tracker_lost=self.tracker_lost, fallback_s=round(now - since, 3) if since is not None else None,
            samples_used=figures["samples_used"], samples_rejected=figures["samples_rejected"],
            bias_cm=tuple(figures["bias_cm"]))

    # -------------------------------------------------------------- reporting
    def summary(self) -> FollowerSummary:
        self.rt.live = self.snapshot(self.rt.clock())
        return follower_summary(self.rt.status(), self.core, self.device, self.catheter,
                                self.apply_times if self.config.record_apply_times else None)

    def close(self) -> None:
        if self.tip_pub is not None:
            self.tip_pub.close()
        if self.tracker_link is not None:
            self.tracker_link.close()
        try:
            self._liveliness_sub.undeclare()
        except Exception:
            pass
        self.device.close()


def _true_tip(catheter):
    """The simulated catheter's tip (world cm, (3,)) for a simulated tracker; None before its first step."""
    if catheter is None or catheter.steps == 0:
        return None
    if isinstance(catheter, LiveCatheter):
        return catheter.tip()[0]
    return catheter.position_cm


def _shape_source(catheter):
    """The centerline source: the live rod's nodes (the tip map's curve while it stands in), else the tip map's."""
    if isinstance(catheter, LiveCatheter):
        return RodShape(catheter, TipMapShape(catheter.map))
    return TipMapShape(catheter)
