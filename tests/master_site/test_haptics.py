"""The master port in interface units: feedback -> force on the handle."""

from dataclasses import replace

import pytest

from master_site.haptics import MasterHaptics
from telecath.core.coupling import DEFAULT_PARAMS, CouplingKind, PortPacket, packet_to_wire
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
    h.render(7, Forces.ZERO, wire, Joints.ZERO, DT, (1.0, 1.0, 1.0), (False,) * 3, sent=(0.0, Joints.ZERO))
    assert h.coupling.states[0].peer_e_in == pytest.approx(1e-3)
    # the same feedback (seq 7) seen again on the next tick is not a new packet: an older packet
    # with smaller values would be ignored anyway, but a repeated one must not be re-applied either
    before = h.coupling.states[0]
    h.render(7, Forces.ZERO, wire, Joints.ZERO, DT, (1.0, 1.0, 1.0), (False,) * 3, sent=(DT, Joints.ZERO))
    assert h.coupling.states[0].peer_e_in == before.peer_e_in


def _booked_energy(h: MasterHaptics, positions, device_velocity: Joints, force: Forces, clutched=(False,) * 3):
    """Render ``force`` as feedback while the positions sent go through ``positions`` (one per tick);
    the T port's booked net energy (J: in minus out) after them."""
    for k, q in enumerate(positions):
        h.render(k + 1, force, None, device_velocity, DT, (1.0, 1.0, 1.0), clutched, sent=(k * DT, q))
    state = h.coupling.states[0]
    return state.e_in - state.e_out


def test_tdpa_books_the_slope_of_the_positions_sent_not_the_devices_velocity():
    """T's law books over 60 ms (book_window_s): a handle sent along a 10 mm/s ramp against a -1 N
    feedback force books the ramp's power, whatever the device's own velocity estimate says."""
    ramp = [Joints(10.0 * k * DT, 0.0, 0.0) for k in range(200)]
    assert MasterHaptics("tdpa").coupling.params[0].book_window_s == pytest.approx(0.060)

    def undamped(book_window_s):  # the damper acts on the device's velocity, which differs between the two
        t = replace(DEFAULT_PARAMS[0].tdpa, master_damping=0.0, book_window_s=book_window_s)
        return MasterHaptics("tdpa", (replace(DEFAULT_PARAMS[0], tdpa=t), *DEFAULT_PARAMS[1:]))

    booked = _booked_energy(undamped(0.060), ramp, Joints.ZERO, Forces(-1.0, 0.0, 0.0))
    exact = _booked_energy(undamped(0.0), ramp, Joints(10.0, 0.0, 0.0), Forces(-1.0, 0.0, 0.0))
    assert booked > 1e-4  # the hand pushed along the ramp against the force: energy in
    assert booked == pytest.approx(exact, rel=0.02)  # as if the device had read the ramp's true velocity
    clutched = MasterHaptics("tdpa")
    assert _booked_energy(clutched, ramp, Joints.ZERO, Forces(-1.0, 0.0, 0.0), (True, True, True)) == 0.0


def test_a_reindex_moves_the_booked_positions_without_a_jump():
    h = MasterHaptics("tdpa")
    ramp = [Joints(10.0 * k * DT, 0.0, 0.0) for k in range(100)]
    _booked_energy(h, ramp, Joints.ZERO, Forces.ZERO)
    h.shift(Joints(-3.0, 0.0, 0.0))  # the mapping moved by -3 mm
    fit = h._booked[0]
    assert fit.update(100 * DT, (ramp[-1].T_mm * 1e-3 + 10e-6 - 3e-3,))[0] == pytest.approx(0.010, rel=1e-6)


def test_a_law_that_books_positions_needs_them():
    h = MasterHaptics("tdpa")
    with pytest.raises(ValueError, match="sent"):
        h.render(1, Forces.ZERO, None, Joints.ZERO, DT, (1.0, 1.0, 1.0), (False,) * 3)
    assert MasterHaptics("direct").render(1, Forces.ZERO, None, Joints.ZERO, DT, (1.0,) * 3, (False,) * 3) == \
        Forces.ZERO
