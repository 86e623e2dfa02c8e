"""Energy bookkeeping of the coupling laws, passivity under random delay and loss, and the laws'
protocol and registry."""

import inspect
import itertools
import math
import random
from dataclasses import replace

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from telecath.core.coupling import (
    COUPLING_KINDS,
    COUPLING_LAWS,
    DEFAULT_PARAMS,
    CouplingKind,
    CouplingLaw,
    DirectCoupling,
    DirectParams,
    DofParams,
    FollowerCoupling,
    MasterCoupling,
    PortPacket,
    PortState,
    TdpaCoupling,
    TdpaParams,
    WaveCoupling,
    WaveParams,
    coupling_law,
    master_damping,
    stopping_travel,
    tank_size,
)

DT = 1e-3
P = DEFAULT_PARAMS[0]  # translation
WAVE = WaveCoupling(P.wave)
TDPA = TdpaCoupling(P.tdpa)


def run_two_port(kind, velocities, delays_m2f, delays_f2m, wall=0.002, k=1000.0, servo_lag_ticks=None,
                 coulomb=0.0):
    """A 1-DOF master port driven by a velocity sequence, a follower port against a spring wall,
    packets delayed by the given numbers of ticks (None: lost). The follower's servo is ideal
    (the tool is where it was commanded) or, with ``servo_lag_ticks``, a first-order lag of that
    time constant that ignores the load (a stiff, non-backdrivable servo: an active element).
    ``coulomb``: insertion friction (N), regularized over 1 mm/s as in sim.tissue.
    Returns the per-tick observers [(master state, follower state)]."""
    alpha = None if servo_lag_ticks is None else 1.0 - math.exp(-1.0 / servo_lag_ticks)
    x_tool = 0.0
    m, f = PortState(), PortState()
    x_m = 0.0
    to_f: dict[int, list] = {}
    to_m: dict[int, list] = {}
    f_heard = None
    x_ref = 0.0
    x_f = 0.0
    history = []
    law = coupling_law(kind, P)
    for n, v in enumerate(velocities):
        incoming_m = to_m.pop(n, [None])[-1]
        if incoming_m is not None:
            f_heard, pkt_m = incoming_m
        else:
            pkt_m = None
        m, _force, out_m = law.master_step(m, v, f_heard, pkt_m, DT)
        x_m += v * DT
        d = delays_m2f[n % len(delays_m2f)]
        if d is not None:
            to_f.setdefault(n + d, []).append((x_m, out_m))
        incoming_f = to_f.pop(n, [None])[-1]
        pkt_f = None
        if incoming_f is not None:
            x_ref, pkt_f = incoming_f
        x_before = x_tool
        if alpha is None:
            x_tool = x_f
        else:
            x_tool += alpha * (x_f - x_tool)
        f_env = -k * (x_tool - wall) if x_tool > wall else 0.0
        f_env -= coulomb * math.tanh((x_tool - x_before) / DT / 1e-3)
        f, x_f, out_f = law.follower_step(f, x_ref, f_env, pkt_f, DT,
                                          None if alpha is None else x_tool, 1.0 if alpha is None else alpha)
        d = delays_f2m[n % len(delays_f2m)]
        if d is not None:
            to_m.setdefault(n + d, []).append((f_env, out_f))
        history.append((m, f))
    return history


def push_and_wiggle(n=3000, seed=0):
    rng = random.Random(seed)
    return [0.02 * math.sin(2 * math.pi * t * DT * 2.0) + 0.01 + rng.uniform(-0.005, 0.005) for t in range(n)]


def test_cumulative_energies_never_decrease():
    hist = run_two_port(CouplingKind.TDPA, push_and_wiggle(), [50], [50])
    for a, b in itertools.pairwise(hist):
        for s0, s1 in zip(a, b):
            assert s1.e_in >= s0.e_in and s1.e_out >= s0.e_out
            assert s1.peer_e_in >= s0.peer_e_in and s1.peer_e_out >= s0.peer_e_out


def test_direct_coupling_creates_energy_under_delay_and_the_observer_shows_it():
    hist = run_two_port(CouplingKind.DIRECT, push_and_wiggle(), [100], [100])
    assert min(min(m.observed_net, f.observed_net) for m, f in hist) < -1e-4


def test_tdpa_observers_stay_non_negative_where_direct_goes_negative():
    hist = run_two_port(CouplingKind.TDPA, push_and_wiggle(), [100], [100])
    assert min(min(m.observed_split, f.observed_split) for m, f in hist) >= -1e-12
    assert min(min(m.observed_net, f.observed_net) for m, f in hist) >= -1e-12
    assert sum(m.dissipated + f.dissipated for m, f in hist[-1:]) > 0  # the controllers had work to do


def test_wave_identity_and_matched_termination():
    b = P.wave.impedance
    s, f, pkt = WAVE.master_step(PortState(), 0.01, None, PortPacket(0.3, 0, 0, 10.0), DT)
    # the energy the port booked equals the wave-domain balance (u^2 - w^2)/2 dt
    assert s.e_in - s.e_out == pytest.approx((pkt.wave ** 2 - 0.3 ** 2) / 2 * DT, rel=1e-9, abs=1e-15)
    assert f == pytest.approx(math.sqrt(2 * b) * 0.3 - b * 0.01)
    # matched follower: the returned wave is the measured force over sqrt(2b), whatever arrived
    _, _, back = WAVE.follower_step(PortState(), 0.0, -0.5, PortPacket(0.2, 0, 0, 10.0), DT)
    assert back.wave == pytest.approx(-0.5 / math.sqrt(2 * b))


def test_wave_hold_never_uses_more_energy_than_the_peer_sent():
    s = PortState()
    s, _, _ = WAVE.master_step(s, 0.0, None, PortPacket(1.0, 0, 0, 0.5 * 1.0 * DT * 3), DT)
    for _ in range(10):  # nothing new arrives: the last wave is held only while the budget lasts
        s, _, _ = WAVE.master_step(s, 0.0, None, None, DT)
    assert s.wave_used <= s.peer_wave_energy + 1e-15
    assert s.wave_used == pytest.approx(s.peer_wave_energy)


def test_old_packets_cannot_lower_what_was_heard():
    s = PortState(peer_e_in=2.0, peer_e_out=1.0, peer_wave_energy=3.0)
    s2, _, _ = TDPA.master_step(s, 0.0, None, PortPacket(0.0, 1.0, 0.5, 1.0), DT)
    assert (s2.peer_e_in, s2.peer_e_out, s2.peer_wave_energy) == (2.0, 1.0, 3.0)


def test_params_are_checked():
    with pytest.raises(ValueError, match="impedance"):
        WaveParams(impedance=0.0)
    with pytest.raises(ValueError, match="drift_cutoff_force"):
        WaveParams(drift_cutoff_force=-1.0)
    with pytest.raises(ValueError, match="master_damping"):
        TdpaParams(master_damping=-1.0)
    with pytest.raises(ValueError, match="tank_rtt"):
        TdpaParams(tank_rtt=0.0)
    with pytest.raises(ValueError, match="push_cutoff_force"):
        TdpaParams(push_cutoff_force=math.nan)


delays = st.lists(st.one_of(st.none(), st.integers(min_value=0, max_value=300)), min_size=1, max_size=40)


@settings(max_examples=25, deadline=None)
@given(kind=st.sampled_from([CouplingKind.TDPA, CouplingKind.WAVE]), m2f=delays, f2m=delays,
       seed=st.integers(min_value=0, max_value=10_000), k=st.floats(min_value=100.0, max_value=2000.0))
def test_passive_under_random_delay_loss_and_reordering(kind, m2f, f2m, seed, k):
    """Delays vary per packet (so packets reorder), some are lost: the observers stay >= 0."""
    hist = run_two_port(kind, push_and_wiggle(n=1500, seed=seed), m2f, f2m, k=k)
    worst = min(min(m.observed_net, f.observed_net) for m, f in hist)
    assert worst >= -1e-12
    if kind is CouplingKind.TDPA:
        assert min(min(m.observed_split, f.observed_split) for m, f in hist) >= -1e-12


def test_tdpa_books_the_power_at_the_tool_not_the_command():
    """Behind a lagging servo the commanded motion leads the tool: booking f_s times the commanded
    step would count the servo's own work as energy from the environment. The port books
    f_s times the measured step (force at the step's end), so its net is the environment's
    energy exchange (the mean force over each step: exact for the spring)."""
    law = TdpaCoupling(replace(P.tdpa, tank_max=0.0, tank_min=0.0))
    f = PortState(peer_e_in=1.0)  # plenty of budget: the controller stays out of the way
    x_tool, k, wall, alpha = 0.0, 1000.0, 0.0005, 1.0 - math.exp(-1.0 / 20)
    true_in = commanded_in = 0.0
    f_prev = x_cmd_prev = 0.0
    for n in range(4000):
        x_ref = 0.002 * math.sin(2 * math.pi * 1.5 * n * DT) + 0.001
        x_before = x_tool
        f, x_cmd, _ = law.follower_step(f, x_ref, f_prev, None, DT, x_tool, alpha)
        commanded_in += f_prev * (x_cmd - x_cmd_prev)  # the force now times the commanded step
        x_cmd_prev = x_cmd
        x_tool += alpha * (x_cmd - x_tool)
        f_env = -k * (x_tool - wall) if x_tool > wall else 0.0
        true_in += 0.5 * (f_prev + f_env) * (x_tool - x_before)  # exact for the spring
        f_prev = f_env
    f, _, _ = law.follower_step(f, x_ref, f_prev, None, DT, x_tool, alpha)  # books the last step
    booked = f.e_in - f.e_out
    assert abs(true_in) < 1e-5  # the spring stores and returns: ~0 J net over whole cycles
    assert booked == pytest.approx(true_in, abs=1e-9)
    assert commanded_in > true_in + 1e-4  # the lag would have looked like an energy source


@settings(max_examples=15, deadline=None)
@given(m2f=delays, f2m=delays, seed=st.integers(min_value=0, max_value=10_000),
       k=st.floats(min_value=100.0, max_value=2000.0), lag=st.integers(min_value=2, max_value=40),
       coulomb=st.sampled_from([0.0, 0.02]))
def test_tdpa_stays_passive_behind_a_lagging_servo(m2f, f2m, seed, k, lag, coulomb):
    """With the servo's response and the environment's bounds (stiffness, friction reversals) the
    follower's controller plans each tick so that the observers never dip below zero."""
    hist = run_two_port(CouplingKind.TDPA, push_and_wiggle(n=1500, seed=seed), m2f, f2m, k=k,
                        servo_lag_ticks=lag, coulomb=coulomb)
    assert min(min(m.observed_split, f.observed_split) for m, f in hist) >= -1e-12
    assert min(min(m.observed_net, f.observed_net) for m, f in hist) >= -1e-12


def test_tdpa_drift_correction_does_not_push_into_a_wall():
    """In contact, drift (the master ahead of the follower) is not corrected by pushing deeper:
    the follower keeps moving with the master, so the wall's energy can flow back when the
    master retreats. In free space the same drift is corrected."""
    state = PortState(peer_e_in=1.0, x=0.010, x_ref_prev=0.013, x_meas_prev=0.010)
    _, x, _ = TDPA.follower_step(state, 0.013, -1.0, None, DT, 0.010)
    assert x == pytest.approx(0.010, abs=1e-9)
    _, x, _ = TDPA.follower_step(state, 0.013, 0.0, None, DT, 0.010)
    assert x == pytest.approx(0.010 + P.tdpa.drift_speed_max * DT)
    # a drift that retreats from the wall is always corrected
    state = replace(state, x_ref_prev=0.008)
    _, x, _ = TDPA.follower_step(state, 0.008, -1.0, None, DT, 0.010)
    assert x == pytest.approx(0.010 - P.tdpa.drift_speed_max * DT)


def test_tank_bound_dissipates_budget_above_it_for_good():
    law = TdpaCoupling(replace(P.tdpa, tank_max=1e-4, tank_min=1e-4, master_damping=0.0, force_rate=0.0))
    state = PortState(peer_e_in=5e-4)
    # the master's force would hand the operator 1e-3 J this tick; only the tank's 1e-4 J may go
    s, f, _ = law.master_step(state, -1.0, -1.0, None, DT)
    assert s.burned == pytest.approx(4e-4)
    assert s.e_out == pytest.approx(1e-4)
    assert f * -1.0 * DT == pytest.approx(1e-4)  # the force was scaled to the tank's content
    assert s.observed_split == pytest.approx(0.0, abs=1e-15)
    # new energy from the peer refills the tank only up to its bound; burned never decreases
    s2, _, _ = law.master_step(s, 0.0, 0.0, PortPacket(0.0, 2e-3, 0.0, 0.0), DT)
    assert s2.burned >= s.burned
    assert s2.observed_split == pytest.approx(1e-4)


def test_tank_bound_never_costs_passivity():
    hist = run_two_port(CouplingKind.TDPA, push_and_wiggle(), [80], [80], servo_lag_ticks=20, coulomb=0.02)
    assert min(min(m.observed_split, f.observed_split) for m, f in hist) >= -1e-12
    assert min(min(m.observed_net, f.observed_net) for m, f in hist) >= -1e-12
    assert hist[-1][0].burned + hist[-1][1].burned > 0  # the bound was reached


def run_braking_follower(params: TdpaParams, decel=1.0, coulomb=0.1, n=1200):
    """Zero delay (one tick each way), a master that moves at 10 mm/s and stops at once, a follower
    whose reference tracks its setpoint speed- and acceleration-limited (``decel``, m/s^2: as the
    mechanism's sequencer does) against Coulomb friction. Returns [(master state, follower state)]."""
    law = TdpaCoupling(params)
    m, f = PortState(), PortState()
    x_m = x_dev = v_dev = x_cmd = 0.0
    to_f, to_m, f_heard, history = None, None, None, []
    for i in range(n):
        v = 0.01 if 100 <= i < 600 else 0.0
        m, _force, out_m = law.master_step(m, v, f_heard, to_m, DT)
        x_m += v * DT
        x_before = x_dev
        e = x_cmd - x_dev
        v_des = math.copysign(min(0.04, math.sqrt(2.0 * decel * abs(e))), e)
        v_dev += max(-decel * DT, min(decel * DT, v_des - v_dev))
        x_dev += v_dev * DT
        f_env = -coulomb * math.tanh((x_dev - x_before) / DT / 1e-3)
        f, x_cmd, out_f = law.follower_step(f, x_m, f_env, to_f, DT, x_dev, 0.4)
        to_f, to_m, f_heard = out_m, out_f, f_env
        history.append((m, f))
    return history


def test_tdpa_stays_passive_with_a_braking_device_and_follows_it():
    """A device that brakes along its reference runs on after a cut: the controller keeps that stop's
    energy in reserve (``brake_decel``), so the observers stay non-negative, and the follower still
    follows the master's 5 mm."""
    params = replace(P.tdpa, force_jump_bound=0.3, push_cutoff_force=0.3, brake_decel=1.0, brake_lag_s=0.004)
    hist = run_braking_follower(params)
    assert min(min(m.observed_net, f.observed_net) for m, f in hist) >= -1e-12
    assert min(f.observed_split for _m, f in hist) >= -1e-12
    assert hist[-1][1].x_meas_prev == pytest.approx(0.005, abs=5e-4)


def test_a_cut_sends_a_braking_device_to_where_it_stops_not_back():
    """Out of budget while moving at 20 mm/s: a servo that stops where commanded is sent to where it
    is; a device braking at 1 m/s^2 to where its braking takes it (2e-4 m on), since a setpoint short of
    that would make it brake past and come back against the friction, and the stop's energy is kept."""
    state = PortState(peer_e_in=1e-6, x=0.0105, x_ref_prev=0.0105, x_meas_prev=0.00998)
    plain = TdpaCoupling(replace(P.tdpa, tank_max=0.0, tank_min=0.0))
    _, x, _ = plain.follower_step(state, 0.0105, -0.1, None, DT, 0.010, 0.4)
    assert x == pytest.approx(0.010)
    braking = TdpaCoupling(replace(P.tdpa, tank_max=0.0, tank_min=0.0, brake_decel=1.0, brake_lag_s=0.004))
    _, x, _ = braking.follower_step(state, 0.0105, -0.1, None, DT, 0.010, 0.4)
    assert x == pytest.approx(0.010 + 0.02 ** 2 / 2.0)
    # a stop point once sent stays put: never past the last command
    _, x, _ = braking.follower_step(replace(state, x=0.0101), 0.0105, -0.1, None, DT, 0.010, 0.4)
    assert x == pytest.approx(0.0101)


def test_stopping_travel():
    p = replace(P.tdpa, brake_decel=2.0, brake_lag_s=0.003)
    assert stopping_travel(p, 0.02) == pytest.approx(0.02 ** 2 / 4.0 + 0.02 * 0.003)
    assert stopping_travel(p, -0.02) == stopping_travel(p, 0.02)
    assert stopping_travel(replace(p, brake_decel=0.0), 0.02) == 0.0  # a servo that stops where commanded


def test_master_damping_acts_only_while_the_follower_is_short():
    """With damping_fill the master's damper acts in proportion to how far the follower's budget, as
    estimated at the master, is below the fill level: the handle renders the follower's force alone
    while the follower has energy."""
    p = replace(P.tdpa, damping_fill=0.5, force_rate=0.0)
    law = TdpaCoupling(p)
    rtt = 0.001
    level = 0.5 * tank_size(p, rtt)
    full = PortState(e_in=2 * level, e_in_lagged=2 * level)  # the follower heard it all and spent nothing
    _, f, _ = law.master_step(full, 0.005, -0.1, None, DT, rtt_s=rtt)
    assert f == pytest.approx(-0.1)
    empty = PortState(e_in=2 * level, e_in_lagged=2 * level, peer_e_out=2 * level)  # it spent all of it
    _, f, _ = law.master_step(empty, 0.005, -0.1, None, DT, rtt_s=rtt)
    assert f == pytest.approx(-0.1 - p.master_damping * 0.005)
    # a long round trip: more energy in flight than the level holds, so the estimate is not trusted
    flight = PortState(e_in=1.0, e_in_lagged=0.0)
    _, f, _ = law.master_step(flight, 0.005, -0.1, None, DT, rtt_s=1.0)
    assert f == pytest.approx(-0.1 - p.master_damping * 0.005)


def test_master_damping_rises_with_the_round_trip_to_its_long_value():
    p = replace(P.tdpa, master_damping=5.0, master_damping_long=25.0, damping_rtt=1.0)
    assert master_damping(p, 0.0) == 5.0
    assert master_damping(p, 0.5) == pytest.approx(15.0)
    assert master_damping(p, 2.0) == 25.0
    assert master_damping(p, None) == 25.0  # not measured yet: the cautious value
    assert master_damping(replace(p, master_damping_long=0.0), 2.0) == 5.0


def test_the_packet_counts_the_tank_bounds_dissipation_as_energy_out():
    state = PortState(e_in=1e-3, e_out=2e-4, burned=3e-4)
    assert state.packet().e_out == pytest.approx(5e-4)
    assert state.packet().e_in == 1e-3


def test_tank_size_falls_with_the_round_trip_time():
    p = replace(P.tdpa, tank_max=3e-4, tank_min=3e-5, tank_rtt=0.01)
    assert tank_size(p, 0.0) == pytest.approx(3e-4)
    assert tank_size(p, 0.01) == pytest.approx(3e-5 + 2.7e-4 / math.e)
    assert tank_size(p, 1.0) == pytest.approx(3e-5)
    assert tank_size(p, None) == pytest.approx(3e-5)  # not measured yet: the cautious size
    assert tank_size(replace(p, tank_max=0.0, tank_min=0.0), 0.0) == 0.0  # unbounded
    with pytest.raises(ValueError, match="tank_min"):
        TdpaParams(tank_max=1e-5, tank_min=1e-4)


# ---------------------------------------------------------------------------- the protocol and the registry
LAWS = (DirectCoupling, WaveCoupling, TdpaCoupling)


def test_the_registry_has_one_law_per_kind():
    assert set(COUPLING_LAWS) == set(CouplingKind)
    assert tuple(k.value for k in COUPLING_LAWS) == COUPLING_KINDS
    for kind, law in COUPLING_LAWS.items():
        assert law.kind is kind
        assert isinstance(coupling_law(kind), law)
        assert isinstance(coupling_law(kind.value, DEFAULT_PARAMS[0]), law)  # by value, from a DofParams
    assert {law.params_type for law in LAWS} == {DirectParams, WaveParams, TdpaParams}
    custom = DofParams(wave=WaveParams(impedance=2.0), tdpa=TdpaParams(master_damping=3.0))
    for kind, law in COUPLING_LAWS.items():  # a DofParams holds each law's parameters, of the law's type
        assert isinstance(custom.of(kind), law.params_type)
        assert coupling_law(kind, custom).params is custom.of(kind)


@pytest.mark.parametrize("law", LAWS, ids=lambda law: law.kind.value)
def test_each_law_satisfies_the_protocol(law):
    instance = coupling_law(law.kind, DEFAULT_PARAMS[0])
    assert isinstance(instance, CouplingLaw)
    assert instance.kind is law.kind
    assert instance.params is DEFAULT_PARAMS[0].of(law.kind)
    for name in ("master_step", "follower_step", "follower_reset"):
        proto = inspect.signature(getattr(CouplingLaw, name))
        impl = inspect.signature(getattr(law, name))
        # same parameters, in the same order, with the same defaults (the ports call them positionally)
        assert [(p.name, p.default) for p in impl.parameters.values()] == \
            [(p.name, p.default) for p in proto.parameters.values()], name
    state, force, packet = instance.master_step(PortState(), 0.01, -0.1, PortPacket(0.1, 1e-3, 0.0, 1e-3), DT)
    assert isinstance(state, PortState) and isinstance(force, float) and isinstance(packet, PortPacket)
    state = instance.follower_reset(PortState(x=1.0, x_ref_prev=0.5, e_in=2.0), 0.002)
    assert (state.x, state.x_ref_prev, state.e_in) == (0.002, None, 2.0)  # no jump, energies kept
    state, x, packet = instance.follower_step(state, 0.003, -0.1, None, DT, 0.002, 0.05, 0.01)
    assert isinstance(state, PortState) and isinstance(x, float) and isinstance(packet, PortPacket)


def test_an_unknown_kind_is_a_clear_value_error():
    with pytest.raises(ValueError, match=r"unknown coupling kind 'springs': expected one of direct, wave, tdpa"):
        coupling_law("springs")
    with pytest.raises(ValueError, match="unknown coupling kind"):
        MasterCoupling("springs")
    with pytest.raises(ValueError, match="unknown coupling kind"):
        FollowerCoupling("springs")
    with pytest.raises(ValueError, match="unknown coupling kind"):
        DEFAULT_PARAMS[0].of("springs")


def test_a_law_takes_only_its_own_parameters():
    with pytest.raises(TypeError, match="TdpaParams"):
        TdpaCoupling(P.wave)
    with pytest.raises(TypeError, match="WaveParams"):
        coupling_law("wave", P.tdpa)
    assert coupling_law("tdpa", P.tdpa).params is P.tdpa
    assert DirectCoupling().params == DirectParams()


def test_the_ports_pick_the_law_once_per_dof():
    m = MasterCoupling("tdpa")
    assert m.kind is CouplingKind.TDPA
    assert all(isinstance(law, TdpaCoupling) for law in m.laws)
    assert m.params == tuple(p.tdpa for p in DEFAULT_PARAMS)
    f = FollowerCoupling(CouplingKind.WAVE, tuple(p.wave for p in DEFAULT_PARAMS))  # the law's own, per DOF
    assert f.params == tuple(p.wave for p in DEFAULT_PARAMS)
    with pytest.raises(ValueError, match="one per DOF"):
        MasterCoupling("direct", DEFAULT_PARAMS[:2])


def test_the_ports_step_each_dof_with_its_law():
    """The 3-DOF port gives what its laws give, DOF by DOF."""
    m = MasterCoupling("wave")
    pk = [PortPacket(0.1, 0.0, 0.0, 1e-3)] * 3
    forces = m.step([0.01, 0.1, 0.1], None, pk, DT)
    for i, p in enumerate(DEFAULT_PARAMS):
        state, f, packet = WaveCoupling(p.wave).master_step(PortState(), [0.01, 0.1, 0.1][i], None, pk[i], DT)
        assert (forces[i], m.states[i], m.packets[i]) == (f, state, packet)
