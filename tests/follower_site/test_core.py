"""FollowerCore without Zenoh: every transition of its table, every drop reason, HOLD entry and exit."""

import math

import msgspec
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from follower_site.core import TRANSITIONS, FollowerCore, FollowerCoreConfig, FollowerInbox, FollowerReading
from follower_site.safety import DROP_REASONS, SafetyConfig
from telecath.core.joints import Joints
from telecath.core.machine import IllegalTransition
from telecath.core.messages import PROTOCOL_VERSION, MasterCommand, Mode

HERE = Joints.ZERO


def cmd(seq, t, setpoint=HERE, session="s1", engaged=True, epoch=1, velocity=Joints.ZERO, version=PROTOCOL_VERSION,
        follower_id=""):
    return MasterCommand(session_id=session, seq=seq, t_send=t, setpoint=setpoint, velocity=velocity,
                         engaged=engaged, engage_epoch=epoch, version=version, follower_id=follower_id)


class Driver:
    """A core and the device position it sees; ``at(t, *commands)`` runs one tick at t."""

    def __init__(self, mechanism=False, instance_id="", **safety):
        self.core = FollowerCore(FollowerCoreConfig(safety=SafetyConfig(**safety)), mechanism=mechanism,
                                 instance_id=instance_id)
        self.measured = HERE
        self.faults: tuple[str, ...] = ()
        self.events = []

    def at(self, t, *commands, presence=(), measured=None):
        if measured is not None:
            self.measured = measured
        out = self.core.step(t, FollowerInbox([(c, t) for c in commands], presence),
                             FollowerReading(self.measured, mechanism_faults=self.faults))
        self.events += out.events
        return out

    @property
    def mode(self):
        return self.core.mode


def engaged(**safety) -> Driver:
    d = Driver(**safety)
    out = d.at(0.0, cmd(1, 0.0))
    assert d.mode == Mode.ENGAGED and out.device.servo == HERE
    return d


def test_the_table_names_every_mode_and_fault_is_final():
    assert set(TRANSITIONS) == set(Mode)
    assert TRANSITIONS[Mode.FAULT] == frozenset()
    assert Mode.IDLE not in set().union(*TRANSITIONS.values())  # nothing returns to IDLE


def test_first_engaging_command_binds_the_session_and_emits_an_event():
    d = engaged()
    assert d.core.bound_session == "s1" and d.core.engage_epoch == 1
    (event,) = d.events
    assert (event.from_mode, event.to_mode, event.reason) == ("IDLE", "ENGAGED", "engage:epoch 1")
    assert event.session_id == "s1" and event.engage_epoch == 1 and event.t == 0.0


def test_idle_ignores_non_engaging_commands():
    d = Driver()
    out = d.at(0.0, cmd(1, 0.0, engaged=False))
    assert d.mode == Mode.IDLE and out.device.servo is None and not out.device.hold
    assert d.core.gate.drops == {"not_engaged": 1}


def test_each_bad_command_is_dropped_by_reason_and_never_servoed():
    d = engaged()
    cases = [
        (cmd(2, 0.001, version=99), "version"),
        (cmd(2, 0.001, setpoint=Joints(math.nan, 0, 0)), "not_finite"),
        (cmd(2, 0.001, velocity=Joints(0, math.inf, 0)), "not_finite"),
        (cmd(2, 0.001, session="intruder"), "wrong_session"),
        (cmd(1, 0.001), "stale_seq"),
        (cmd(2, 0.001, setpoint=Joints(0, 0, 90.0)), "out_of_range"),
        (cmd(2, 0.001, velocity=Joints(1000.0, 0, 0)), "over_speed"),
        (cmd(2, 0.001, setpoint=Joints(0.9, 0, 0)), "over_speed"),  # 0.9 mm in 1 ms = 900 mm/s
        (cmd(2, 0.001, setpoint=Joints(5.0, 0, 0), epoch=2), "jump"),
    ]
    for command, reason in cases:
        before = dict(d.core.gate.drops)
        out = d.at(0.001, command)
        assert out.device.servo is None, (command, reason)
        assert d.core.gate.drops[reason] == before.get(reason, 0) + 1, (command, reason)
    assert d.mode == Mode.ENGAGED and d.core.applied_seq == 1


def test_stale_commands_are_dropped_relative_to_the_freshest():
    d = Driver(max_age_s=0.1)
    d.core.step(0.5, FollowerInbox([(cmd(1, 0.0), 0.5)]), FollowerReading(HERE))
    # Constant 500 ms transit is not staleness: the reference is the freshest transit seen.
    for seq in range(2, 50):
        out = d.core.step(seq * 0.001 + 0.5, FollowerInbox([(cmd(seq, seq * 0.001), seq * 0.001 + 0.5)]),
                          FollowerReading(HERE))
        assert out.device.servo == HERE
    d.core.step(0.7, FollowerInbox([(cmd(50, 0.050), 0.7)]), FollowerReading(HERE))
    assert d.core.gate.drops == {"stale": 1}


def test_watchdog_holds_then_only_a_new_epoch_leaves_hold():
    d = engaged(watchdog_s=0.1)
    assert d.at(0.05).device.hold is False
    out = d.at(0.1001)
    assert d.mode == Mode.HOLD and out.device.hold and d.core.hold_since == 0.1001 and d.core.hold_reason == "watchdog"
    # Late commands of the old epoch never move it again.
    assert d.at(0.2, cmd(2, 0.19)).device.servo is None
    assert d.core.gate.drops["needs_reengage"] == 1 and d.mode == Mode.HOLD
    # Re-engage with a new epoch, near the current position: accepted, and it engages where it stands.
    out = d.at(0.3, cmd(3, 0.3, setpoint=Joints(0.2, 0, 0), epoch=2))
    assert d.mode == Mode.ENGAGED and out.device.servo == HERE and d.core.hold_since is None
    assert [e.reason for e in d.events] == ["engage:epoch 1", "watchdog", "engage:epoch 2"]


def test_reengage_far_from_the_current_position_is_refused():
    d = engaged(watchdog_s=0.1)
    d.at(0.2)
    assert d.mode == Mode.HOLD
    d.at(0.3, cmd(2, 0.3, setpoint=Joints(30.0, 0, 0), epoch=2))
    assert d.mode == Mode.HOLD and d.core.gate.drops["jump"] == 1


def test_clutch_stops_the_device_and_a_new_engage_resumes():
    d = engaged()
    out = d.at(0.001, cmd(2, 0.001, engaged=False))
    assert d.mode == Mode.CLUTCH and out.device.hold and out.device.servo is None
    out = d.at(0.002, cmd(3, 0.002, epoch=2))
    assert d.mode == Mode.ENGAGED and out.device.servo == HERE


def test_clutch_and_engaged_both_fall_to_hold_on_the_watchdog():
    d = engaged(watchdog_s=0.1)
    d.at(0.001, cmd(2, 0.001, engaged=False))
    d.at(0.2)
    assert d.mode == Mode.HOLD and d.events[-1].from_mode == "CLUTCH"


def test_the_bound_master_going_holds_at_once_and_a_new_master_may_then_bind():
    d = Driver()
    d.at(0.0, cmd(1, 0.0), presence=[("s1", True)])
    d.at(0.001, cmd(1, 0.001, session="s2"))
    assert d.core.gate.drops["wrong_session"] == 1
    out = d.at(0.002, presence=[("s1", False)])
    assert d.mode == Mode.HOLD and d.core.hold_reason == "master_gone" and out.device.hold
    d.at(1.5, cmd(1, 1.5, session="s2", epoch=1))  # past the alive grace of s1's last command
    assert d.mode == Mode.ENGAGED and d.core.bound_session == "s2"


def test_an_unbound_masters_token_going_does_not_hold():
    d = engaged()
    d.at(0.001, cmd(2, 0.001), presence=[("other", True)])
    d.at(0.002, cmd(3, 0.002), presence=[("other", False)])
    assert d.mode == Mode.ENGAGED


def test_presence_memory_is_bounded():
    d = Driver()
    d.at(0.0, presence=[(f"m{i}", True) for i in range(1000)])
    assert len(d.core._alive) <= 64


def test_a_mechanism_fault_holds_and_a_reengage_resumes_the_mechanism():
    d = Driver(mechanism=True)
    d.at(0.0, cmd(1, 0.0))
    d.faults = ("limit:handler_front",)
    out = d.at(0.001, cmd(2, 0.001))
    assert d.mode == Mode.HOLD and d.core.hold_reason == "feeder:limit:handler_front" and out.device.hold
    assert d.core.faults == ["limit:handler_front"] and out.device.servo is None
    out = d.at(0.002, cmd(3, 0.002, epoch=2))  # the reading still shows the fault the resume clears
    assert d.mode == Mode.ENGAGED and out.device.resume and out.device.servo == HERE and d.core.faults == []
    d.faults = ()
    assert d.at(0.003, cmd(4, 0.003, epoch=2)).device.resume is False and d.mode == Mode.ENGAGED


def test_a_fault_latched_on_the_reengage_tick_wins_over_the_resume():
    d = Driver(mechanism=True)
    d.at(0.0, cmd(1, 0.0))
    d.faults = ("limit:handler_front",)
    d.at(0.001, cmd(2, 0.001))
    d.faults = ("limit:handler_front", "desync:translation")
    out = d.at(0.002, cmd(3, 0.002, epoch=2))
    assert d.mode == Mode.HOLD and not out.device.resume and d.core.hold_reason == "feeder:desync:translation"


def test_a_mechanism_fault_while_idle_holds():
    d = Driver(mechanism=True)
    d.faults = ("not_loaded",)
    d.at(0.0)
    assert d.mode == Mode.HOLD and d.events[-1].from_mode == "IDLE"


@pytest.mark.parametrize("start", ["idle", "engaged", "clutch", "hold"])
def test_a_non_finite_reading_is_a_fault_that_nothing_leaves(start):
    d = Driver(watchdog_s=0.1)
    if start != "idle":
        d.at(0.0, cmd(1, 0.0))
    if start == "clutch":
        d.at(0.001, cmd(2, 0.001, engaged=False))
    if start == "hold":
        d.at(0.2)
    out = d.at(0.3, measured=Joints(math.nan, 0, 0))
    assert d.mode == Mode.FAULT and d.events[-1].reason == "sensor:not_finite" and out.device.servo is None
    d.measured = HERE
    out = d.at(0.4, cmd(10, 0.4, epoch=9))
    assert d.mode == Mode.FAULT and out.device.servo is None and d.core.gate.drops["fault"] == 1


def test_an_illegal_transition_is_a_bug_not_a_state():
    d = Driver()
    with pytest.raises(IllegalTransition):
        d.core.machine.go(0.0, Mode.CLUTCH, "test")


def test_every_drop_reason_is_documented():
    import pathlib

    doc = (pathlib.Path(__file__).parents[2] / "docs" / "protocol.md").read_text()
    missing = [r for r in DROP_REASONS if f"`{r}`" not in doc]
    assert not missing, f"docs/protocol.md lacks drop reasons {missing}"


def test_hold_events_are_bounded_but_all_counted():
    d = Driver(watchdog_s=0.01)
    d.core.hold_events = d.core.hold_events.__class__(maxlen=3)
    t = 0.0
    for epoch in range(1, 10):
        d.at(t, cmd(epoch, t, epoch=epoch))
        t += 0.02
        d.at(t)
        t += 0.001
    assert d.core.holds == 9 and len(d.core.hold_events) == 3


finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False)
anyfloat = st.floats(allow_nan=True, allow_infinity=True)
joints = st.builds(Joints, anyfloat, anyfloat, anyfloat)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(st.sampled_from(["s1", "intruder"]), st.integers(-5, 5), joints, joints,
                          st.booleans(), st.integers(0, 3), finite), max_size=30))
def test_no_command_sequence_ever_yields_an_unsafe_setpoint(commands):
    """Whatever arrives, a servoed setpoint is finite, in range, from the bound session and newer:
    a higher seq on the same engage epoch, or a newer epoch (which re-bases the seq)."""
    config = SafetyConfig()
    d = engaged()
    last = (d.core.engage_epoch, d.core.gate.last_seq)
    t = 0.0
    for session, dseq, setpoint, velocity, engaged_, epoch, dt in commands:
        t += abs(dt) % 0.05
        seq = max(0, d.core.gate.last_seq + dseq)
        out = d.at(t, cmd(seq, t, setpoint, session, engaged_, epoch, velocity))
        if out.device.servo is not None:
            sp = out.device.servo
            assert sp.is_finite()
            assert config.limits.position_violation(sp) is None
            assert (epoch, seq) > last
            assert session == d.core.bound_session
            last = (epoch, seq)


# ----------------------------------------------------------------------------- lifecycle (issue 13)
def test_a_restarted_follower_acts_only_on_an_engage_made_against_itself():
    """The master kept sending engaged commands indexed against the previous follower process."""
    d = Driver(instance_id="f-new")
    out = d.at(0.0, cmd(500, 0.0, epoch=3, follower_id="f-old"))
    assert d.mode == Mode.IDLE and out.device.servo is None and d.core.gate.drops == {"other_follower": 1}
    assert out.feedback.follower_id == "f-new"
    d.at(0.01, cmd(501, 0.01, epoch=4, follower_id="f-new"))
    assert d.mode == Mode.ENGAGED and d.core.engage_epoch == 4


def test_a_new_master_binds_at_once_when_the_old_ones_token_is_gone():
    d = Driver()
    d.at(0.0, cmd(1, 0.0), presence=[("s1", True)])
    d.at(0.01, presence=[("s1", False)])
    assert d.mode == Mode.HOLD
    d.at(0.02, cmd(1, 0.02, session="s2"))  # well within s1's alive grace: its token is gone, it is gone
    assert d.mode == Mode.ENGAGED and d.core.bound_session == "s2"


def test_a_squatted_token_does_not_keep_a_silent_master_bound():
    d = Driver(watchdog_s=0.1)
    d.at(0.0, cmd(1, 0.0), presence=[("s1", True)])
    d.at(0.2)
    assert d.mode == Mode.HOLD and d.core.hold_reason == "watchdog"
    d.at(0.5, cmd(1, 0.5, session="s2"))
    assert d.core.gate.drops["wrong_session"] == 1  # s1 may just be slow: within the grace
    d.at(1.2, cmd(2, 1.2, session="s2"))  # s1's token is still there, but it has been silent for 1.2 s
    assert d.mode == Mode.ENGAGED and d.core.bound_session == "s2"


def test_a_new_master_never_takes_over_a_following_follower():
    d = Driver()
    d.at(0.0, cmd(1, 0.0), presence=[("s1", True)])
    d.at(0.01, cmd(1, 0.01, session="s2"), presence=[("s1", False)])  # same tick: token goes, s2 knocks
    assert d.core.bound_session == "s1" and d.core.gate.drops["wrong_session"] == 1 and d.mode == Mode.HOLD
    d.at(0.02, cmd(2, 0.02, session="s2"))
    assert d.core.bound_session == "s2" and d.mode == Mode.ENGAGED


# ----------------------------------------------------------------------------- receiver-side time (issue 13)
@pytest.mark.parametrize("t_send", [math.inf, -math.inf])
def test_an_infinite_send_time_is_not_finite(t_send):
    d = engaged()
    d.at(0.001, cmd(2, t_send))
    assert d.core.gate.drops["not_finite"] == 1


def test_a_send_time_from_the_future_is_dropped_and_leaves_the_freshness_reference_alone():
    """One command with t_send = 1e6 once made the follower drop every real command as stale for 10 s."""
    d = engaged(max_age_s=0.1)
    d.at(0.001, cmd(2, 1e6))
    assert d.core.gate.drops["future"] == 1
    for seq in range(3, 50):
        t = seq * 0.001
        assert d.at(t, cmd(seq, t)).device.servo == HERE, seq
    assert "stale" not in d.core.gate.drops and d.mode == Mode.ENGAGED


def test_a_sender_cannot_buy_itself_a_long_interval_for_a_jump():
    """0 -> 100 mm "in 10 s" by a t_send 10 s ahead once passed the implied-speed check (10 mm/s): a
    send interval longer than the arrival interval plus max_age is a send time from the future."""
    d = engaged(max_age_s=0.1)
    out = d.at(0.001, cmd(2, 10.0, setpoint=Joints(100.0, 0, 0)))
    assert out.device.servo is None and d.core.applied_seq == 1 and d.core.gate.drops == {"future": 1}


def test_a_seq_far_ahead_cannot_lock_the_master_out_a_new_epoch_rebases():
    """A seq of 2^63 with the bound session id once locked the real master out for good."""
    d = engaged(watchdog_s=0.1)
    d.at(0.001, cmd(2**63, 0.001))  # forged (or corrupt): accepted, it is the bound session's newest
    for seq in range(3, 10):
        d.at(seq * 0.001, cmd(seq, seq * 0.001))
    assert d.core.gate.drops["stale_seq"] == 7
    d.at(0.2)
    assert d.mode == Mode.HOLD  # the real commands stopped counting: the watchdog held
    out = d.at(0.25, cmd(10, 0.25, epoch=2))  # the master re-engages on a new epoch
    assert d.mode == Mode.ENGAGED and out.device.servo == HERE
    assert d.at(0.251, cmd(11, 0.251, epoch=2)).device.servo == HERE


def test_a_nan_in_a_coupling_packet_never_reaches_the_servo():
    from telecath.core.messages import CouplingPacket

    d = engaged()
    bad = CouplingPacket(kind="tdpa", e_in=(math.nan, 0.0, 0.0))
    c = cmd(2, 0.001)
    import msgspec

    d.at(0.001, msgspec.structs.replace(c, coupling=bad))
    assert d.core.gate.drops["not_finite"] == 1 and d.core.applied_seq == 1


def test_only_commands_that_pass_the_gate_are_reported_for_the_link_statistics():
    """Packets that failed validation once counted in link loss and reordering."""
    d = engaged()
    good = cmd(2, 0.001)
    out = d.at(0.001, cmd(2, 0.001, setpoint=Joints(math.nan, 0, 0)), cmd(10**9, 0.001, session="intruder"), good,
               cmd(1, 0.001))
    assert out.accepted == [(good, 0.001)]


def test_only_the_bound_masters_heartbeats_count():
    d = Driver()
    assert d.core.heartbeat_counts("anyone")  # unbound: the next master's round trip is useful
    d.at(0.0, cmd(1, 0.0))
    assert d.core.heartbeat_counts("s1") and not d.core.heartbeat_counts("intruder")


def test_a_command_that_arrives_after_the_watchdog_expired_finds_the_follower_in_hold():
    """A follower process frozen 150 ms woke, took the fresh command first and never HOLD-ed."""
    d = engaged(watchdog_s=0.1)
    out = d.at(0.15, cmd(2, 0.15, setpoint=Joints(0.5, 0, 0)))  # the first tick after the freeze
    assert d.mode == Mode.HOLD and d.core.hold_reason == "watchdog" and out.device.servo is None
    assert d.core.gate.drops["needs_reengage"] == 1


def closed_cmd(seq, t, setpoint, epoch=1):
    return msgspec.structs.replace(cmd(seq, t, setpoint=setpoint, epoch=epoch), control="closed",
                                   tip_target_cm=(1.0, 2.0, 3.0))


def test_a_closed_loop_reengage_is_checked_against_the_tracked_setpoint_not_the_joints():
    """In closed control the joints hold the controller's corrections (up to 6 mm / 14 deg off the
    setpoint): an engage at the joints would move the tip target by that much; one at the tracked
    setpoint leaves it where the tip is."""
    d = Driver(watchdog_s=0.1)
    tracked, corrected = Joints(10.0, 20.0, 30.0), Joints(15.0, 30.0, 30.0)
    d.at(0.0, closed_cmd(1, 0.0, tracked), measured=tracked)
    out = d.at(0.05, closed_cmd(2, 0.05, tracked), measured=corrected)
    assert d.mode == Mode.ENGAGED and out.feedback.tip_setpoint == tracked
    d.at(0.2)
    assert d.mode == Mode.HOLD and d.at(0.21).feedback.tip_setpoint == tracked  # still said in HOLD
    d.at(0.3, closed_cmd(3, 0.3, corrected, epoch=2))
    assert d.mode == Mode.HOLD and d.core.gate.drops["jump"] == 1
    d.at(0.31, closed_cmd(4, 0.31, tracked, epoch=2))
    assert d.mode == Mode.ENGAGED
    # an open-loop command is the joints' again, and the feedback stops naming a tracked setpoint
    assert d.at(0.32, cmd(5, 0.32, setpoint=tracked, epoch=2)).feedback.tip_setpoint is None


# ----------------------------------------------------------------------------- engage offset (issue 13, item 8)
def test_an_engage_on_a_later_command_servos_where_it_stands_and_follows_less_the_offset_until_reindexed():
    """The first engaging commands were lost while the hand moved 0.3 mm: no step, the follower keeps the
    difference, reports it, and drops it on the first command re-indexed for its engage."""
    d = Driver()
    out = d.at(0.0, cmd(7, 0.0, setpoint=Joints(0.3, 0.6, 0)))
    assert d.mode == Mode.ENGAGED and out.device.servo == HERE
    assert out.feedback.engage_seq == 7 and out.feedback.engage_offset == Joints(0.3, 0.6, 0)
    out = d.at(0.001, cmd(8, 0.001, setpoint=Joints(0.31, 0.6, 0)))
    assert out.device.servo.T_mm == pytest.approx(0.01) and out.device.servo.R_deg == 0.0
    reindexed = msgspec.structs.replace(cmd(9, 0.002, setpoint=Joints(0.02, 0.0, 0)), engage_seq=7)
    out = d.at(0.002, reindexed)
    assert out.device.servo == Joints(0.02, 0.0, 0) and out.feedback.engage_offset is None
    assert out.feedback.engage_seq == 7 and d.core.gate.drops == {}
    assert d.at(0.003, cmd(10, 0.003, setpoint=Joints(0.03, 0, 0))).device.servo == Joints(0.03, 0, 0)


def test_a_setpoint_less_the_engage_offset_stops_at_the_joint_limits_and_is_speed_checked():
    d = Driver()
    d.at(0.0, cmd(1, 0.0, setpoint=Joints(0.5, 0, 0)))  # engaged at T = 0 (the lower limit), offset 0.5
    out = d.at(0.001, cmd(2, 0.001, setpoint=Joints(0.4, 0, 0)))  # T = -0.1 for the follower: at the edge
    assert out.device.servo == HERE and d.core.gate.drops == {}
    out = d.at(0.002, cmd(3, 0.002, setpoint=Joints(0.51, 0, 0)))
    assert out.device.servo.T_mm == pytest.approx(0.01)
    out = d.at(0.003, cmd(4, 0.003, setpoint=Joints(0.51, 0, 0.5)))  # 0.5 deg in 1 ms: 500 deg/s
    assert out.device.servo is None and d.core.gate.drops == {"over_speed": 1}
    out = d.at(0.004, cmd(5, 0.004, setpoint=Joints(-0.1, 0, 0)))  # out of range as sent: refused
    assert out.device.servo is None and d.core.gate.drops["out_of_range"] == 1


def test_an_engage_at_the_followers_position_takes_no_offset_and_a_closed_loop_one_none_either():
    d = engaged()
    assert d.at(0.001, cmd(2, 0.001)).feedback.engage_offset is None
    d = Driver()
    closed = msgspec.structs.replace(cmd(1, 0.0, setpoint=Joints(0.3, 0, 0)), control="closed",
                                     tip_target_cm=(1.0, 2.0, 3.0))
    out = d.at(0.0, closed)  # no tip controller: followed open loop, by its joint setpoint, as before
    assert d.mode == Mode.ENGAGED and out.device.servo == Joints(0.3, 0, 0) and out.feedback.engage_offset is None
