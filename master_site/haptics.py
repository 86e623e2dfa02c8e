"""The master's side of the haptic loop: the master port of the bilateral coupling in interface
units, shared by :class:`master_site.site.MasterSite` and the lockstep simulation
(:mod:`telecath.experiments.lockstep`)."""

from __future__ import annotations

from typing import TYPE_CHECKING

from master_site.encoder import EncoderFit
from telecath.core.coupling import DEFAULT_PARAMS, FORCE_SI, POSITION_SI, MasterCoupling, packet_from_wire
from telecath.core.joints import Forces, Joints
from telecath.core.messages import CouplingPacket

if TYPE_CHECKING:  # annotations only: the core imports this module
    from master_site.core import MasterCore
    from master_site.device import MasterDevice


class MasterHaptics:
    """Master port for three DOFs: follower feedback -> reaction on the handle."""

    def __init__(self, kind: str = "direct", params=DEFAULT_PARAMS):
        self.coupling = MasterCoupling(kind, params)
        self._fb_seq_used: int | None = None
        # per DOF, the positions sent, where the law books their slope (TdpaParams.book_window_s)
        self._booked = [EncoderFit(w) if (w := getattr(p, "book_window_s", 0.0)) > 0 else None
                        for p in self.coupling.params]

    def start(self) -> None:
        """A new engaged spell: the positions sent before it are not this motion's."""
        for fit in self._booked:
            if fit is not None:
                fit.reset()

    def shift(self, offset: Joints) -> None:
        """The positions sent were re-indexed by ``offset`` (interface units): the same motion, no jump."""
        for fit, d, si in zip(self._booked, offset.as_tuple(), POSITION_SI):
            if fit is not None:
                fit.shift((d * si,))

    def render(self, fb_seq: int | None, fb_force: Forces | None, fb_packet: CouplingPacket | None,
               velocity: Joints, dt: float, scale: tuple[float, float, float],
               clutched: tuple[bool, bool, bool], rtt_s: float | None = None,
               sent: tuple[float, Joints] | None = None) -> Forces:
        """The force on the handle this tick (N, mN·m).

        fb_seq, fb_force, fb_packet: the newest fresh feedback (None: none, or too old; renders
        no follower force); its coupling packet is used once, on the first tick it is seen.
        velocity: the handle's (filtered) velocity mapped to the follower's frame (mm/s, deg/s).
        scale: follower = scale x master per DOF; the force is scaled back so that the power
        at the handle equals the power at the port. A clutched DOF renders nothing.
        rtt_s: the measured round-trip time to the follower (s; None: not known yet).
        sent: (now s, the positions sent this tick, follower frame); needed where a DOF's law books
        their slope (``book_window_s``).
        """
        incoming = None
        if fb_seq is not None and fb_seq != self._fb_seq_used:
            self._fb_seq_used = fb_seq
            incoming = packet_from_wire(fb_packet)
        v = [a * b for a, b in zip(velocity.as_tuple(), POSITION_SI)]
        f_fb = None if fb_force is None else [a * b for a, b in zip(fb_force.as_tuple(), FORCE_SI)]
        f = self.coupling.step(self._booked_velocity(v, sent, clutched), f_fb, incoming, dt, v_smooth=v,
                               rtt_s=rtt_s)
        return Forces(*(0.0 if clutched[i] else f[i] * scale[i] / FORCE_SI[i] for i in range(3)))

    def _booked_velocity(self, v: list[float], sent: tuple[float, Joints] | None,
                         clutched: tuple[bool, bool, bool]) -> list[float]:
        """The velocity each DOF's observer books (SI): the slope of the positions sent where its law
        asks for it (0 while clutched), else the handle's ``v``."""
        if not any(self._booked):
            return v
        if sent is None:
            raise ValueError("render: sent=(now, positions) is needed where a law books the positions' slope")
        now, position = sent
        booked = list(v)
        for i, (fit, q, si) in enumerate(zip(self._booked, position.as_tuple(), POSITION_SI)):
            if fit is not None:
                slope = fit.update(now, (q * si,))[0]
                booked[i] = 0.0 if clutched[i] else slope
        return booked


MASTER_TRACE_FIELDS = ("t", "handle_T", "handle_true_T", "setpoint_T", "render_T", "render_R", "render_B",
                       "w_net_T", "w_net_R", "w_net_B", "w_split_T", "w_split_R", "w_split_B", "engaged")


def master_trace_row(now: float, handle_T: float, handle_true_T: float, setpoint_T: float, force: Forces,
                     states, engaged: bool) -> tuple:
    """One row of :data:`MASTER_TRACE_FIELDS` (mm, N/mN·m, J); ``states``: the coupling's port states."""
    return (now, handle_T, handle_true_T, setpoint_T, *force.as_tuple(), *(s.observed_net for s in states),
            *(s.observed_split for s in states), 1.0 if engaged else 0.0)

def trace_row(now: float, device: MasterDevice, core: MasterCore) -> tuple:
    """One row of :data:`MASTER_TRACE_FIELDS` after a tick: the handle (measured and, for a simulated
    device, true), the setpoint, the rendered force and the coupling's port states."""
    handle = device.measured_js().T_mm
    true = device.true_js().T_mm if hasattr(device, "true_js") else handle
    return master_trace_row(now, handle, true, core.setpoint.T_mm, getattr(device, "last_force", Forces.ZERO),
                            core.coupling.states, core.sending)

