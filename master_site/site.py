"""The master control loop: handle -> indexed, scaled setpoint -> follower; feedback -> reaction.

Engaging (pedal pressed) re-indexes the mapping so the first setpoint equals where the
follower is: the follower never jumps. When the follower reports HOLD on our current
engage epoch, the master disengages and, with ``auto_reengage_s`` set (simulated
operator), presses the pedal again after that delay with a new epoch.
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass

from master_site import mapping
from master_site.device import MasterDevice
from master_site.haptics import MasterHaptics
from telecath.coupling import DEFAULT_PARAMS, packet_to_wire
from telecath.joints import FORCE_NAMES, Forces, Joints
from telecath.loop import LoopTimer, Periodic, StopFlag, elapsed_tick, run_fixed_rate
from telecath.messages import Feedback, FollowerState, MasterCommand, Mode
from telecath.site_runtime import SiteRuntime, new_session_id


MASTER_TRACE_FIELDS = ("t", "handle_T", "handle_true_T", "setpoint_T", "render_T", "render_R", "render_B",
                       "w_net_T", "w_net_R", "w_net_B", "w_split_T", "w_split_R", "w_split_B", "engaged")


def master_trace_row(now: float, handle_T: float, handle_true_T: float, setpoint_T: float, force: Forces,
                     states, engaged: bool) -> tuple:
    """One row of :data:`MASTER_TRACE_FIELDS` (mm, N/mN·m, J); ``states``: the coupling's port states."""
    return (now, handle_T, handle_true_T, setpoint_T, *force.as_tuple(), *(s.observed_net for s in states),
            *(s.observed_split for s in states), 1.0 if engaged else 0.0)


@dataclass(frozen=True)
class MasterConfig:
    rate_hz: float = 1000.0
    heartbeat_hz: float = 100.0
    status_hz: float = 20.0
    scale: Joints = Joints(1.0, 1.0, 1.0)  # follower = scale * master (per DOF), 1:1 by default
    auto_reengage_s: float | None = 0.25
    feedback_timeout_s: float = 0.2  # older feedback renders no force
    record_step_times: bool = False
    coupling: str = "direct"  # telecath.coupling.CouplingKind: direct | wave | tdpa
    coupling_params: tuple = DEFAULT_PARAMS
    pedal_dofs: tuple[bool, bool, bool] = mapping.PEDAL_DOFS_DEFAULT  # DOFs the pedal clutches (T, R)
    record_trace: bool = False  # keep a per-tick trace (experiments)
    rate_limit: bool = False  # limit the setpoint rate to what the follower accepts (mapping.FOLLOWER_SPEED)


class MasterSite:
    def __init__(self, runtime: SiteRuntime, device: MasterDevice, config: MasterConfig = MasterConfig(),
                 session_id: str | None = None):
        self.rt = runtime
        self.device = device
        self.config = config
        self.session_id = session_id or new_session_id()
        self.timer = LoopTimer(config.rate_hz, clock=runtime.clock)
        self.seq = 0
        self.engage_epoch = 0
        self.engaged = False
        self.mapping_config = mapping.MappingConfig(scale=config.scale, pedal_dofs=config.pedal_dofs,
                                                    max_speed=mapping.FOLLOWER_SPEED if config.rate_limit else None)
        self.mapping = mapping.initial_state(self.mapping_config)
        self.haptics = MasterHaptics(config.coupling, config.coupling_params)
        self.coupling = self.haptics.coupling
        self.trace: list[tuple] = []
        self.setpoint = Joints()
        self._reengage_at: float | None = None
        self._latest_feedback: tuple[Feedback, float] | None = None
        self._latest_state: tuple[FollowerState, float] | None = None
        self.feedback_seen_at: deque[tuple[int, float]] = deque(maxlen=100000)
        self._fb_lock = threading.Lock()
        self.engage_events: list[dict] = []
        self.step_events: list[dict] = []
        self._last_handle: Joints | None = None
        self._last_tick_at: float | None = None
        self._tick_dt = self.timer.period

        link = runtime.link
        self.command_pub = link.publisher("command")
        link.subscribe("follower", "feedback", self._on_feedback, stats_filter=self._is_ours)
        link.subscribe("follower", "state", self._on_state, stats_filter=self._is_ours)
        link.subscribe("follower", "heartbeat", runtime.on_peer_heartbeat)
        runtime.declare_alive(self.session_id)
        runtime.status_extra = self._status_extra

    def _is_ours(self, message) -> bool:
        return message.session_id in (self.session_id, "")

    def _on_feedback(self, fb: Feedback, t_recv: float) -> None:
        current = self._latest_feedback
        if current is None or fb.seq > current[0].seq or fb.session_id != current[0].session_id:
            self._latest_feedback = (fb, t_recv)
        if self.config.record_step_times:
            self.feedback_seen_at.append((fb.command_seq, t_recv))

    def _on_state(self, state: FollowerState, t_recv: float) -> None:
        self._latest_state = (state, t_recv)

    # ------------------------------------------------------------------ loop
    def run(self, stop: StopFlag, duration_s: float | None = None) -> None:
        run_fixed_rate(self.timer, stop, self.tick, [
            Periodic(self.config.heartbeat_hz, lambda now: self.rt.send_heartbeat(self.session_id, now)),
            Periodic(self.config.status_hz, self._update_live),
        ], duration_s)

    def tick(self, now: float) -> None:
        device, cfg = self.device, self.config
        self._tick_dt = elapsed_tick(self._last_tick_at, now, self.timer.period)  # for the coupling
        self._last_tick_at = now
        device.update(now)
        handle = device.measured_js()
        pedal = device.pedal_pressed()
        latest = self._latest_feedback
        fb = latest[0] if latest is not None and latest[0].session_id in (self.session_id, "") else None

        all_clutch = all(cfg.pedal_dofs)
        if self.engaged:
            if not pedal and all_clutch:
                self.engaged = False
            elif fb is not None and fb.mode == Mode.HOLD and fb.engage_epoch == self.engage_epoch:
                self.engaged = False
                self.engage_events.append({"t": now, "event": "follower_hold", "epoch": self.engage_epoch})
                if cfg.auto_reengage_s is not None:
                    self._reengage_at = now + cfg.auto_reengage_s
        elif pedal and fb is not None and (self._reengage_at is None or now >= self._reengage_at):
            # Index: the first engaged setpoint is exactly where the follower is.
            self.engage_epoch += 1
            self.mapping = mapping.engage(self.mapping_config, self.mapping, handle, fb.measured)
            self.engaged = True
            self._reengage_at = None
            self.engage_events.append({"t": now, "event": "engage", "epoch": self.engage_epoch})

        if self.engaged:
            self.mapping, self.setpoint, velocity, port_velocity = mapping.step(
                self.mapping_config, self.mapping, handle, device.measured_jv(), pedal, self.timer.period)
        else:
            velocity = port_velocity = Joints()
        self.seq += 1
        if cfg.record_step_times and self._last_handle is not None and handle != self._last_handle:
            self.step_events.append({"seq": self.seq, "t_sent": now})
        self._last_handle = handle
        self.command_pub.put(MasterCommand(
            session_id=self.session_id, seq=self.seq, t_send=now, setpoint=self.setpoint, velocity=velocity,
            engaged=self.engaged, clutch=not pedal, engage_epoch=self.engage_epoch,
            coupling=packet_to_wire(self.coupling.kind, self.coupling.packets),
        ))
        fresh = fb is not None and now - latest[1] <= cfg.feedback_timeout_s
        device.servo_jf(self._render(fb if fresh else None, port_velocity))
        if cfg.record_trace:
            self._record(now, handle)

    def _render(self, fb: Feedback | None, velocity: Joints) -> Forces:
        """The coupling's master port: feedback -> reaction on the handle (power-consistent with the scale).

        ``velocity``: the device's (filtered) velocity mapped to the follower's frame."""
        if not self.engaged:
            return Forces()
        return self.haptics.render(None if fb is None else fb.seq, None if fb is None else fb.force,
                                   None if fb is None else fb.coupling, velocity, self._tick_dt,
                                   self.mapping.scale.as_tuple(), self.mapping.clutched,
                                   self.rt.heartbeat.rtt.smoothed_s)

    def set_scale(self, dof: int, value: float) -> None:
        """Change one DOF's mapping scale while running; the setpoint does not jump."""
        self.mapping = mapping.set_scale(self.mapping, self.device.measured_js(), dof, value)

    def _record(self, now: float, handle: Joints) -> None:
        dev = self.device
        true = dev.true_js().T_mm if hasattr(dev, "true_js") else handle.T_mm
        self.trace.append(master_trace_row(now, handle.T_mm, true, self.setpoint.T_mm,
                                           getattr(dev, "last_force", Forces()), self.coupling.states, self.engaged))

    def mode(self) -> Mode:
        if self.engaged:
            return Mode.ENGAGED
        if self.engage_epoch == 0:
            return Mode.IDLE  # never engaged: waiting for the follower or the pedal
        if self._reengage_at is not None:
            return Mode.HOLD  # the follower held on our epoch; re-engage pending
        return Mode.CLUTCH

    def _update_live(self, now: float) -> None:
        latest = self._latest_feedback
        self.rt.live = {
            "mode": self.mode().value,
            "session_id": self.session_id,
            "engage_epoch": self.engage_epoch,
            "handle": self.device.measured_js().as_dict(),
            "setpoint": self.setpoint.as_dict(),
            "follower_measured": latest[0].measured.as_dict() if latest else None,
            "follower_mode": latest[0].mode.value if latest else None,
            "force": dict(zip(FORCE_NAMES, latest[0].force.as_tuple())) if latest else None,
            "feedback_age_s": round(now - latest[1], 4) if latest else None,
        }

    def _status_extra(self) -> dict:
        return {"loop": self.timer.summary(), "seq": self.seq}

    def summary(self) -> dict:
        status = self.rt.status()
        status["engage_events"] = self.engage_events
        if self.config.record_step_times:
            status["step_events"] = self.step_events
            status["feedback_seen_at"] = list(self.feedback_seen_at)
        return status

    def close(self) -> None:
        self.device.close()
