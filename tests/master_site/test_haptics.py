"""The master port in interface units: feedback -> force on the handle."""

import pytest

from master_site.haptics import MasterHaptics
from telecath.core.coupling import CouplingKind, PortPacket, packet_to_wire
from telecath.core.joints import Forces, Joints

DT = 1e-3


def test_direct_renders_the_follower_force_scaled_back_to_the_handle():
    h = MasterHaptics("direct")
    out = h.render(1, Forces(-2.0, -10.0, 5.0), None, Joints.ZERO, DT, (2.0, 1.0, 1.0), (False, False, False))
    # follower = 2 x master on T: the handle feels twice the force (same power at both ends)
    assert out.as_tuple() == pytest.approx((-4.0, -10.0, 5.0))


def test_a_clutched_dof_renders_nothing_and_no_feedback_renders_no_follower_force():
    h = MasterHaptics("direct")
    out = h.render(1, Forces(-2.0, -10.0, 5.0), None, Joints.ZERO, DT, (1.0, 1.0, 1.0), (True, True, False))
    assert out.as_tuple() == pytest.approx((0.0, 0.0, 5.0))
    assert h.render(None, None, None, Joints.ZERO, DT, (1.0, 1.0, 1.0), (False,) * 3).as_tuple() == (0.0, 0.0, 0.0)


def test_a_feedback_packet_is_folded_in_once():
    h = MasterHaptics("tdpa")
    wire = packet_to_wire(CouplingKind.TDPA, [PortPacket(0.0, 1e-3, 0.0, 0.0)] * 3)
    h.render(7, Forces.ZERO, wire, Joints.ZERO, DT, (1.0, 1.0, 1.0), (False,) * 3)
    assert h.coupling.states[0].peer_e_in == pytest.approx(1e-3)
    # the same feedback (seq 7) seen again on the next tick is not a new packet: an older packet
    # with smaller values would be ignored anyway, but a repeated one must not be re-applied either
    before = h.coupling.states[0]
    h.render(7, Forces.ZERO, wire, Joints.ZERO, DT, (1.0, 1.0, 1.0), (False,) * 3)
    assert h.coupling.states[0].peer_e_in == before.peer_e_in
