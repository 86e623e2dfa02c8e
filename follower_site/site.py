"""The follower control loop: validated master setpoints -> device, feedback and state out.

Zenoh callbacks only append to a bounded mailbox; every decision (validation, mode,
watchdog) happens on the loop thread in :class:`FollowerSafety`.
"""

from __future__ import annotations

import math
import threading
from collections import deque
from dataclasses import dataclass

import zenoh

from follower_site.device import FollowerDevice, MechanismReporting
from follower_site.safety import FollowerSafety, SafetyConfig
from telecath import keys
from telecath.joints import DOF_NAMES, FORCE_NAMES, Joints
from telecath.loop import LoopTimer, Periodic, StopFlag, run_fixed_rate
from telecath.messages import FeederState, Feedback, FollowerState, MasterCommand, Mode
from telecath.site_runtime import SiteRuntime

MAILBOX_SIZE = 256


@dataclass(frozen=True)
class FollowerConfig:
    rate_hz: float = 1000.0
    state_hz: float = 50.0
    heartbeat_hz: float = 100.0
    status_hz: float = 20.0
    safety: SafetyConfig = SafetyConfig()
    record_apply_times: bool = False  # keep (seq, t_applied) of every command (latency benchmark)
    alive_grace_s: float = 1.0  # a master that sent a valid command this recently counts as alive


class FollowerSite:
    def __init__(self, runtime: SiteRuntime, device: FollowerDevice, config: FollowerConfig = FollowerConfig(),
                 haptics=None, catheter=None):
        self.rt = runtime
        self.catheter = catheter  # follower_site.catheter_sim.CatheterSim: the simulated tip (None: no tip stream)
        self.haptics = haptics  # follower_site.haptics.FollowerHaptics: coupling port (None: setpoints as sent)
        self.device = device
        self.config = config
        self.safety = FollowerSafety(config.safety, master_alive=self._master_alive)
        self._mailbox: deque[tuple[MasterCommand, float]] = deque()
        self._mailbox_lock = threading.Lock()
        self._alive_masters: set[str] = set()
        self._seen_masters: set[str] = set()  # tokens ever seen: absence of one of these means gone
        self.timer = LoopTimer(config.rate_hz, clock=runtime.clock)
        self._seq = {"state": 0, "feedback": 0}
        self.applied_seq = 0
        self.apply_times: list[tuple[int, float]] = []
        self._err_sq = [0.0, 0.0, 0.0]
        self._err_n = 0
        self.hold_events: list[dict] = []
        self._hold_position: Joints | None = None
        self.max_move_in_hold = Joints()
        self._now = 0.0
        # a device with a feeder (follower_site.mechanism_device) reports its phase and faults
        self._mechanism = device if isinstance(device, MechanismReporting) else None
        self._mech_faults_seen = 0

        link = runtime.link
        link.subscribe("master", "command", self._on_command, stats_filter=self._is_bound_or_first)
        link.subscribe("master", "heartbeat", runtime.on_peer_heartbeat)
        self.state_pub = link.publisher("state")
        self.feedback_pub = link.publisher("feedback")
        self.tip_pub = None
        if catheter is not None:
            from follower_site.catheter_sim import TipPublisher

            self.tip_pub = TipPublisher(link)
        self._liveliness_sub = runtime.zenoh.liveliness().declare_subscriber(
            keys.liveliness_pattern(runtime.session_name, "master"), self._on_master_liveliness, history=True)
        runtime.declare_alive("follower")
        runtime.status_extra = self._status_extra

    # -------------------------------------------------------------- callbacks (Zenoh threads)
    def _on_command(self, cmd: MasterCommand, t_recv: float) -> None:
        with self._mailbox_lock:
            if len(self._mailbox) >= MAILBOX_SIZE:
                self.rt.link.drops.add("command:mailbox_full")
                self._mailbox.popleft()
            self._mailbox.append((cmd, t_recv))

    def _is_bound_or_first(self, cmd: MasterCommand) -> bool:
        bound = self.safety.bound_session
        return bound is None or cmd.session_id == bound

    def _on_master_liveliness(self, sample: zenoh.Sample) -> None:
        session_id = str(sample.key_expr).rsplit("/", 1)[-1]
        if sample.kind == zenoh.SampleKind.PUT:
            self._alive_masters.add(session_id)
            self._seen_masters.add(session_id)
        else:
            self._alive_masters.discard(session_id)

    def _master_alive(self, session_id: str) -> bool:
        if session_id in self._alive_masters:
            return True
        last = self.safety.last_valid_at
        return last is not None and self._now - last < self.config.alive_grace_s

    # -------------------------------------------------------------- loop
    def run(self, stop: StopFlag, duration_s: float | None = None) -> None:
        cfg = self.config
        run_fixed_rate(self.timer, stop, self._tick_and_tip, [
            Periodic(cfg.state_hz, self._publish_state),
            Periodic(cfg.heartbeat_hz, lambda now: self.rt.send_heartbeat(self.safety.bound_session or "", now)),
            Periodic(cfg.status_hz, self._update_live),
        ], duration_s)

    def _tick_and_tip(self, now: float) -> None:
        self._now = now
        self.tick(now)
        if self.catheter is not None and self.catheter.maybe_step(now, self.device.measured_js()):
            self.tip_pub.put(self.catheter, self.safety.bound_session or "", now, self.applied_seq)

    def tick(self, now: float) -> None:
        device, safety = self.device, self.safety
        device.update(now)
        measured = device.measured_js()
        with self._mailbox_lock:
            items = list(self._mailbox)
            self._mailbox.clear()
        mode_before = safety.mode
        setpoint = None
        coupling_in = None
        for cmd, t_recv in items:
            decision = safety.on_command(cmd, t_recv, measured)
            if decision.action == "apply":
                setpoint = decision.setpoint
                coupling_in = cmd.coupling
                self.applied_seq = cmd.seq
                if self.config.record_apply_times:
                    self.apply_times.append((cmd.seq, now))
        if self.safety.bound_session is not None and self.safety.mode in (Mode.ENGAGED, Mode.CLUTCH):
            bound = self.safety.bound_session
            if bound in self._seen_masters and bound not in self._alive_masters:
                self._enter_hold(now, "master_gone", measured)
        if safety.on_tick(now).action == "hold":
            self._enter_hold(now, safety.hold_reason or "watchdog", measured, already=True)
        if self.haptics is not None:
            setpoint = self.haptics.step(now, safety.mode, safety.bound_session, safety.engage_epoch, setpoint,
                                         coupling_in, measured, device.measured_jf(),
                                         self.rt.heartbeat.rtt.smoothed_s)
        if self._mechanism is not None:
            self._check_mechanism(now, measured, mode_before)
        if safety.mode == Mode.ENGAGED and setpoint is not None:
            device.servo_jp(setpoint)
        elif safety.mode == Mode.CLUTCH and mode_before == Mode.ENGAGED:
            device.hold()
        if safety.mode == Mode.ENGAGED:
            err = (device.setpoint_js() - measured).as_tuple()
            for i in range(3):
                self._err_sq[i] += err[i] * err[i]
            self._err_n += 1
        elif safety.mode == Mode.HOLD and self._hold_position is not None:
            moved = measured - self._hold_position
            self.max_move_in_hold = Joints.of(max(abs(a), b) for a, b in
                                              zip(moved.as_tuple(), self.max_move_in_hold.as_tuple()))
        self._seq["feedback"] += 1
        self.feedback_pub.put(Feedback(
            session_id=safety.bound_session or "", seq=self._seq["feedback"], t_send=now,
            force=device.measured_jf(), measured=measured, command_seq=self.applied_seq, mode=safety.mode,
            engage_epoch=safety.engage_epoch, coupling=self.haptics.packet() if self.haptics is not None else None,
        ))

    def _check_mechanism(self, now: float, measured: Joints, mode_before: Mode) -> None:
        """A new feeder fault (limit switch, gripper timeout, desync) -> HOLD; a re-engage resumes it."""
        faults = self._mechanism.faults()
        if len(faults) > self._mech_faults_seen:
            self._mech_faults_seen = len(faults)
            self.safety.faults = list(faults)
            self._enter_hold(now, f"feeder:{faults[-1]}", measured)
        elif self.safety.mode == Mode.ENGAGED and mode_before != Mode.ENGAGED:
            self._mechanism.resume()
            self._mech_faults_seen = 0
            self.safety.faults = []

    def _enter_hold(self, now: float, reason: str, measured: Joints, already: bool = False) -> None:
        if not already:
            self.safety.enter_hold(now, reason)
        self.device.hold()
        self._hold_position = measured
        self.max_move_in_hold = Joints()
        self.hold_events.append({"t": now, "reason": reason, "at": measured.as_dict()})

    def _publish_state(self, now: float) -> None:
        self._seq["state"] += 1
        s = self.safety
        self.state_pub.put(FollowerState(
            session_id=s.bound_session or "", seq=self._seq["state"], t_send=now, mode=s.mode,
            measured=self.device.measured_js(), commanded=self.device.setpoint_js(),
            last_command_seq=self.applied_seq, engage_epoch=s.engage_epoch, faults=list(s.faults),
            hold_since=s.hold_since, feeder=self._feeder_state(),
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
        s = self.safety
        self.rt.live = {
            "mode": s.mode.value,
            "bound_session_id": s.bound_session,
            "engage_epoch": s.engage_epoch,
            "measured": self.device.measured_js().as_dict(),
            "commanded": self.device.setpoint_js().as_dict(),
            "force": dict(zip(FORCE_NAMES, self.device.measured_jf().as_tuple())),
            "hold_since": s.hold_since,
            "hold_reason": s.hold_reason,
        }
        if self.catheter is not None:
            self.rt.live["tip"] = self.catheter.status()
        if self._mechanism is not None:
            self.rt.live["feeder"] = self._mechanism.feeder_status()
            self.rt.live["faults"] = list(self.safety.faults)

    # -------------------------------------------------------------- reporting
    def tracking_error_rms(self) -> dict[str, float | None]:
        if self._err_n == 0:
            return {name: None for name in DOF_NAMES}
        return {name: round(math.sqrt(v / self._err_n), 5) for name, v in zip(DOF_NAMES, self._err_sq)}

    def _status_extra(self) -> dict:
        return {
            "loop": self.timer.summary(),
            "dropped": dict(self.safety.drops),
            "accepted": self.safety.accepted,
            "tracking_error_rms": self.tracking_error_rms(),
        }

    def summary(self) -> dict:
        status = self.rt.status()
        status.update({
            "mode": self.safety.mode.value,
            "hold_events": self.hold_events,
            "max_move_in_hold": self.max_move_in_hold.as_dict(),
            "measured": self.device.measured_js().as_dict(),
        })
        if self._mechanism is not None:
            status["feeder"] = self._mechanism.feeder_summary()
        if self.config.record_apply_times:
            status["apply_times"] = self.apply_times
        if self.catheter is not None:
            status["catheter"] = self.catheter.summary()
        return status

    def close(self) -> None:
        if self.tip_pub is not None:
            self.tip_pub.close()
        try:
            self._liveliness_sub.undeclare()
        except Exception:
            pass
        self.device.close()
