"""The master's side of the haptic loop: the master port of the bilateral coupling in interface
units, shared by :class:`master_site.site.MasterSite` and the lockstep simulation
(:mod:`sim.contact_loop`)."""

from __future__ import annotations

from telecath.coupling import DEFAULT_PARAMS, FORCE_SI, POSITION_SI, MasterCoupling, packet_from_wire
from telecath.joints import Forces, Joints
from telecath.messages import CouplingPacket


class MasterHaptics:
    """Master port for three DOFs: follower feedback -> reaction on the handle."""

    def __init__(self, kind: str = "direct", params=DEFAULT_PARAMS):
        self.coupling = MasterCoupling(kind, params)
        self._fb_seq_used: int | None = None

    def render(self, fb_seq: int | None, fb_force: Forces | None, fb_packet: CouplingPacket | None,
               velocity: Joints, dt: float, scale: tuple[float, float, float],
               clutched: tuple[bool, bool, bool], rtt_s: float | None = None) -> Forces:
        """The force on the handle this tick (N, mN·m).

        fb_seq, fb_force, fb_packet: the newest fresh feedback (None: none, or too old; renders
        no follower force); its coupling packet is used once, on the first tick it is seen.
        velocity: the handle's (filtered) velocity mapped to the follower's frame (mm/s, deg/s).
        scale: follower = scale x master per DOF; the force is scaled back so that the power
        at the handle equals the power at the port. A clutched DOF renders nothing.
        rtt_s: the measured round-trip time to the follower (s; None: not known yet).
        """
        incoming = None
        if fb_seq is not None and fb_seq != self._fb_seq_used:
            self._fb_seq_used = fb_seq
            incoming = packet_from_wire(fb_packet)
        v = [a * b for a, b in zip(velocity.as_tuple(), POSITION_SI)]
        f_fb = None if fb_force is None else [a * b for a, b in zip(fb_force.as_tuple(), FORCE_SI)]
        f = self.coupling.step(v, f_fb, incoming, dt, rtt_s=rtt_s)
        return Forces(*(0.0 if clutched[i] else f[i] * scale[i] / FORCE_SI[i] for i in range(3)))
