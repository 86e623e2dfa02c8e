"""MasterCore without Zenoh: engage and indexing, clutch, follower HOLD and loss, every transition."""

import msgspec
import pytest

from master_site.core import TRANSITIONS, MasterCore, MasterCoreConfig, MasterInbox, MasterMode, MasterReading
from master_site.device import MasterDevice
from master_site.sim_device import ScriptedMasterDevice
from sim.scripted import motion_by_name
from telecath.core.errors import UserError
from telecath.core.joints import Forces, Joints
from telecath.core.messages import Feedback, Mode

SID = "m1"


class Driver:
    """A core, a hand-positioned handle and a follower that answers by hand."""

    def __init__(self, **config):
        config.setdefault("scale", Joints(2.0, 1.0, 1.0))
        config.setdefault("auto_reengage_s", 0.5)
        self.core = MasterCore(SID, MasterCoreConfig(**config))
        self.handle = Joints.ZERO
        self.pedal = True
        self.fb_seq = 0
        self.events = []

    def feedback(self, measured=Joints.ZERO, mode=Mode.ENGAGED, epoch=None, session=SID, follower_id="f1"):
        self.fb_seq += 1
        epoch = self.core.engage_epoch if epoch is None else epoch
        return Feedback(session_id=session, seq=self.fb_seq, t_send=0.0, force=Forces(1.0, 0.0, 0.0),
                        measured=measured, mode=mode, engage_epoch=epoch, follower_id=follower_id)

    def at(self, t, *feedback, rtt=None, presence=()):
        out = self.core.step(t, MasterInbox([(fb, t) for fb in feedback], rtt, presence),
                             MasterReading(self.handle, pedal=self.pedal))
        self.events += out.events
        return out

    @property
    def mode(self):
        return self.core.mode

    def engaged(self, measured=Joints.ZERO):
        self.at(0.0, self.feedback(measured, Mode.IDLE, epoch=0))
        out = self.at(0.001, self.feedback(measured, Mode.ENGAGED, epoch=1))
        assert self.mode == MasterMode.ENGAGED
        return out


def test_the_table_names_every_mode():
    assert set(TRANSITIONS) == set(MasterMode)
    assert MasterMode.IDLE not in set().union(*TRANSITIONS.values())


def test_sim_device_implements_protocol():
    assert isinstance(ScriptedMasterDevice(motion_by_name("sweep")), MasterDevice)
    with pytest.raises(UserError, match="--operator"):
        motion_by_name("nope")


def test_does_not_engage_before_hearing_from_the_follower():
    d = Driver()
    out = d.at(0.0)
    assert out.command.engaged is False and d.mode == MasterMode.IDLE and out.force == Forces.ZERO


def test_engage_indexes_so_the_follower_does_not_jump_then_waits_for_its_confirmation():
    d = Driver()
    d.handle = Joints(10.0, 5.0, 0.0)
    first = d.at(0.0, d.feedback(Joints(30.0, -20.0, 4.0), Mode.IDLE, epoch=0)).command
    assert d.mode == MasterMode.ENGAGING
    assert first.engaged and first.engage_epoch == 1 and first.setpoint == Joints(30.0, -20.0, 4.0)
    d.handle = Joints(11.0, 6.0, 1.0)  # +1 on each master DOF; T is scaled ×2
    out = d.at(0.001, d.feedback(Joints(30.0, -20.0, 4.0), Mode.ENGAGED, epoch=1))
    assert d.mode == MasterMode.ENGAGED
    assert out.command.setpoint == Joints(32.0, -19.0, 5.0)
    # Power-consistent: follower = 2 x master in T, so 1 N at the follower is felt as 2 N.
    assert out.force == Forces(2.0, 0.0, 0.0)
    assert [(e.from_mode, e.to_mode, e.reason) for e in d.events] == [
        ("IDLE", "ENGAGING", "pedal_pressed"), ("ENGAGING", "ENGAGED", "follower_engaged")]


def test_stale_feedback_does_not_index_an_engage():
    d = Driver()
    d.core.step(0.0, MasterInbox([(d.feedback(), 0.0)]), MasterReading(Joints.ZERO, pedal=False))
    d.at(0.3)  # the feedback is 0.3 s old: older than feedback_timeout_s
    assert d.mode == MasterMode.IDLE


def test_feedback_bound_to_another_master_indexes_an_engage_but_never_confirms_it():
    """A new master after a crash: the follower HOLDs, still bound to the dead master's id."""
    d = Driver()
    out = d.at(0.0, d.feedback(Joints(3.0, 0, 0), Mode.HOLD, epoch=1, session="dead-master"))
    assert d.mode == MasterMode.ENGAGING and out.command.engaged and out.command.setpoint == Joints(3.0, 0, 0)
    out = d.at(0.001, d.feedback(Joints(3.0, 0, 0), Mode.HOLD, epoch=1, session="dead-master"))
    assert d.mode == MasterMode.ENGAGING and out.force == Forces.ZERO  # its HOLD and force are not ours
    d.at(0.002, d.feedback(Joints(3.0, 0, 0), Mode.ENGAGED, epoch=1))
    assert d.mode == MasterMode.ENGAGED


def test_pedal_up_indexes_translation_and_rotation_while_the_knob_follows():
    d = Driver()
    d.engaged()
    d.pedal = False
    d.handle = Joints(20.0, 10.0, 3.0)  # move the handle while T and R are clutched
    out = d.at(0.002, d.feedback())
    assert out.command.engaged and out.command.clutch and d.mode == MasterMode.ENGAGED
    assert out.command.setpoint == Joints(0.0, 0.0, 3.0)
    assert out.force.T_n == 0.0  # a clutched DOF renders nothing
    d.pedal = True
    d.at(0.003, d.feedback())
    d.handle = Joints(21.0, 11.0, 3.0)
    out = d.at(0.004, d.feedback())
    assert out.command.engaged and not out.command.clutch and out.command.engage_epoch == 1
    assert out.command.setpoint == Joints(2.0, 1.0, 3.0)  # continues from where it was held: no jump


def test_pedal_clutching_every_dof_disengages_and_reengages_with_a_new_epoch():
    d = Driver(scale=Joints(1.0, 1.0, 1.0), pedal_dofs=(True, True, True))
    d.engaged()
    d.pedal = False
    d.handle = Joints(20.0, 0.0, 0.0)
    out = d.at(0.002, d.feedback())
    assert d.mode == MasterMode.CLUTCH and out.command.engaged is False and out.command.clutch
    assert out.force == Forces.ZERO
    d.pedal = True
    out = d.at(0.003, d.feedback())
    assert d.mode == MasterMode.ENGAGING
    assert out.command.engaged and out.command.engage_epoch == 2 and out.command.setpoint == Joints.ZERO


def test_scale_changes_while_running_without_a_jump():
    d = Driver()
    d.engaged()
    d.handle = Joints(1.0, 0.0, 0.0)
    assert d.at(0.002, d.feedback()).command.setpoint.T_mm == 2.0
    d.core.set_scale(0, 0.5)
    assert d.at(0.003, d.feedback()).command.setpoint.T_mm == 2.0
    d.handle = Joints(3.0, 0.0, 0.0)
    assert d.at(0.004, d.feedback()).command.setpoint.T_mm == 3.0


def test_follower_hold_on_our_epoch_disengages_then_reengages_with_a_new_epoch():
    d = Driver()
    d.engaged()
    out = d.at(0.1, d.feedback(Joints(1.0, 0, 0), Mode.HOLD, epoch=1))
    assert d.mode == MasterMode.FOLLOWER_HOLD and out.command.engaged is False
    assert d.at(0.3, d.feedback(Joints(1.0, 0, 0), Mode.HOLD, epoch=1)).command.engaged is False  # auto_reengage_s
    out = d.at(0.61, d.feedback(Joints(1.0, 0, 0), Mode.HOLD, epoch=1))
    assert out.command.engaged and out.command.engage_epoch == 2 and out.command.setpoint == Joints(1.0, 0, 0)
    assert d.events[-1].reason == "reengage"
    # A HOLD report still carrying the old epoch does not disengage again.
    assert d.at(0.62, d.feedback(Joints(1.0, 0, 0), Mode.HOLD, epoch=1)).command.engaged


def test_without_auto_reengage_leaving_follower_hold_needs_the_pedal_pressed_again():
    d = Driver(auto_reengage_s=None)
    d.engaged()
    d.at(0.1, d.feedback(mode=Mode.HOLD, epoch=1))
    for k in range(1, 50):  # the pedal stays down: no new engage, however long
        assert not d.at(0.1 + k * 0.01, d.feedback(mode=Mode.HOLD, epoch=1)).command.engaged
    d.pedal = False
    d.at(0.7, d.feedback(mode=Mode.HOLD, epoch=1))
    d.pedal = True
    assert d.at(0.71, d.feedback(mode=Mode.HOLD, epoch=1)).command.engage_epoch == 2
    assert d.mode == MasterMode.ENGAGING


def test_an_unconfirmed_engage_times_out_after_a_second_plus_the_round_trip():
    d = Driver()
    d.at(0.0, d.feedback(mode=Mode.IDLE, epoch=0))
    for k in range(1, 12):  # the follower keeps answering IDLE (it dropped the engage)
        d.at(k * 0.1, d.feedback(mode=Mode.IDLE, epoch=0), rtt=0.2)
    assert d.mode == MasterMode.ENGAGING  # 1.1 s: within 1 s plus the 0.2 s round trip
    d.at(1.25, d.feedback(mode=Mode.IDLE, epoch=0), rtt=0.2)
    assert d.mode == MasterMode.FOLLOWER_HOLD and d.events[-1].reason == "engage_timeout"


def test_silence_loses_the_follower_and_its_return_needs_a_new_engage():
    d = Driver()
    d.engaged()
    out = d.at(0.21)
    assert d.mode == MasterMode.ENGAGED and out.force == Forces.ZERO  # too old to render, not yet lost
    out = d.at(0.3)
    assert d.mode == MasterMode.FOLLOWER_LOST and not out.command.engaged
    d.at(0.7, d.feedback(mode=Mode.HOLD))
    assert d.mode == MasterMode.FOLLOWER_HOLD and d.events[-1].reason == "follower_back"
    d.at(1.3, d.feedback(mode=Mode.HOLD))  # auto re-engage 0.5 s later, with a new epoch
    assert d.mode == MasterMode.ENGAGING and d.core.engage_epoch == 2


def test_after_a_loss_the_master_indexes_only_on_feedback_of_a_follower_at_rest():
    """A healed partition delivers what the follower sent before its watchdog HOLD (ENGAGED, still
    moving) with fresh arrival times; newer feedback may come late on a loaded link. Indexing on the
    old content would engage 0.8 mm from where the follower holds."""
    d = Driver(scale=Joints(1.0, 1.0, 1.0))
    d.engaged()
    d.at(0.3)
    assert d.mode == MasterMode.FOLLOWER_LOST
    d.at(1.3, d.feedback(Joints(0.2, 0, 0), Mode.ENGAGED, epoch=1))  # sent before the HOLD, arrives now
    assert d.mode == MasterMode.FOLLOWER_HOLD
    for k in range(1, 80):  # well past auto_reengage_s: more of the backlog, nothing newer
        assert not d.at(1.3 + k * 0.01, d.feedback(Joints(0.2 + k * 0.01, 0, 0), Mode.ENGAGED, epoch=1)).command.engaged
    assert d.mode == MasterMode.FOLLOWER_HOLD
    out = d.at(2.11, d.feedback(Joints(1.0, 0, 0), Mode.HOLD, epoch=1))
    assert d.mode == MasterMode.ENGAGING and out.command.setpoint == Joints(1.0, 0, 0)


def test_sequence_numbers_increase_by_one():
    d = Driver()
    assert [d.at(k * 0.001).command.seq for k in range(5)] == [1, 2, 3, 4, 5]


# ----------------------------------------------------------------------------- lifecycle (issue 13)
def test_commands_name_the_follower_instance_they_were_indexed_against():
    d = Driver()
    out = d.engaged()
    assert out.command.follower_id == "f1"


def test_a_restarted_follower_is_noticed_and_needs_a_new_engage():
    d = Driver()
    d.engaged()
    d.fb_seq = 0  # the new process counts from 1 again
    out = d.at(0.01, d.feedback(mode=Mode.IDLE, epoch=0, session="", follower_id="f2"))
    assert d.mode == MasterMode.FOLLOWER_HOLD and d.events[-1].reason == "follower_restarted"
    assert not out.command.engaged
    out = d.at(0.52, d.feedback(mode=Mode.IDLE, epoch=0, session="", follower_id="f2"))
    assert d.mode == MasterMode.ENGAGING and out.command.follower_id == "f2" and out.command.engage_epoch == 2


def test_the_follower_token_going_loses_the_follower_at_once():
    d = Driver()
    d.engaged()
    out = d.at(0.002, d.feedback(), presence=[False])
    assert d.mode == MasterMode.FOLLOWER_LOST and d.events[-1].reason == "follower_gone" and not out.command.engaged


def test_feedback_older_than_a_quarter_second_loses_the_follower():
    d = Driver()
    d.engaged()
    d.at(0.25)
    assert d.mode == MasterMode.ENGAGED
    d.at(0.26)
    assert d.mode == MasterMode.FOLLOWER_LOST


@pytest.mark.parametrize("field", ["force", "measured", "coupling", "t_send"])
def test_non_finite_feedback_is_ignored_and_counted(field):
    import math

    import msgspec

    from telecath.core.messages import CouplingPacket

    d = Driver()
    d.engaged()
    good = d.core.feedback[0]
    bad_value = {"force": Forces(math.nan, 0, 0), "measured": Joints(0, math.inf, 0),
                 "coupling": CouplingPacket(kind="tdpa", wave=(math.nan, 0, 0)), "t_send": math.nan}[field]
    bad = msgspec.structs.replace(d.feedback(), **{field: bad_value})
    out = d.at(0.002, bad)
    assert d.core.feedback[0] is good and d.core.dropped == {"feedback:not_finite": 1}
    assert all(math.isfinite(v) for v in out.force.as_tuple())


def test_the_master_raises_an_alarm_when_the_follower_applies_commands_it_never_sent():
    """A forger with our session id (seq far ahead): the follower reports applying a seq we never sent."""
    d = Driver()
    d.engaged()
    assert d.core.alarms == []
    fb = d.feedback()
    import msgspec

    d.at(0.002, msgspec.structs.replace(fb, command_seq=2**63))
    assert d.core.alarms == ["foreign_commands"]
    d.at(0.003, d.feedback())  # latched: it stays until the operator has seen it (a restart)
    assert d.core.alarms == ["foreign_commands"]


def test_feedback_bound_to_another_master_raises_no_alarm():
    d = Driver()
    fb = d.feedback(Joints.ZERO, Mode.HOLD, epoch=1, session="dead-master")
    import msgspec

    d.at(0.0, msgspec.structs.replace(fb, command_seq=10**6))
    assert d.core.alarms == []


def test_only_heartbeats_of_a_follower_bound_to_us_or_unbound_count():
    d = Driver()
    assert d.core.heartbeat_counts(SID) and d.core.heartbeat_counts("")
    assert not d.core.heartbeat_counts("another-master")


def test_a_vanished_follower_stays_lost_until_it_is_heard_again():
    """The dead follower's last feedback, still 'fresh', once flipped LOST to FOLLOWER_HOLD a tick later."""
    d = Driver()
    d.engaged()
    d.at(0.002, d.feedback(), presence=[False])
    assert d.mode == MasterMode.FOLLOWER_LOST
    d.at(0.003)
    d.at(0.05)
    assert d.mode == MasterMode.FOLLOWER_LOST
    d.at(0.06, d.feedback(mode=Mode.IDLE, epoch=0, session="", follower_id="f2"), presence=[True])
    assert d.mode == MasterMode.FOLLOWER_HOLD and d.events[-1].reason == "follower_back"


def test_a_closed_loop_engage_indexes_on_the_setpoint_the_follower_tracks():
    """In closed control the follower's joints are the controller's, not the setpoint whose tip target it
    tracks; indexing on them would move the tip target by the controller's corrections."""
    tracked, corrected = Joints(10.0, 20.0, 30.0), Joints(15.0, 30.0, 30.0)
    for control, index in (("closed", tracked), ("open", corrected)):
        d = Driver(scale=Joints(1.0, 1.0, 1.0), control=control)
        fb = msgspec.structs.replace(d.feedback(corrected, Mode.HOLD, epoch=0), tip_setpoint=tracked)
        out = d.at(0.0, fb)
        assert d.mode == MasterMode.ENGAGING and out.command.setpoint == index, control


def test_the_master_reindexes_once_by_the_engage_offset_the_follower_reports():
    """The follower engaged on a later command (the first ones lost while the hand moved 0.3 mm) and
    follows our setpoints less that offset: the mapping moves by it once, and the commands say so."""
    d = Driver(scale=Joints(1.0, 1.0, 1.0))
    d.engaged(Joints(5.0, 0, 0))
    d.handle = Joints(0.3, 0.0, 0.0)
    assert d.at(0.002, d.feedback(Joints(5.0, 0, 0))).command.setpoint == Joints(5.3, 0, 0)
    offset = Joints(0.25, 0, 0)
    fb = msgspec.structs.replace(d.feedback(Joints(5.05, 0, 0)), engage_seq=2, engage_offset=offset)
    out = d.at(0.003, fb)
    assert out.command.setpoint == Joints(5.05, 0, 0) and out.command.engage_seq == 2
    d.handle = Joints(0.4, 0.0, 0.0)
    out = d.at(0.004, msgspec.structs.replace(d.feedback(Joints(5.1, 0, 0)), engage_seq=2, engage_offset=offset))
    assert out.command.setpoint.T_mm == pytest.approx(5.15) and out.command.engage_seq == 2  # once, not again
    assert d.core.alarms == []


def test_an_engage_offset_of_another_epoch_or_master_moves_nothing():
    d = Driver(scale=Joints(1.0, 1.0, 1.0))
    d.engaged()
    for fb in (msgspec.structs.replace(d.feedback(epoch=0), engage_seq=1, engage_offset=Joints(0.5, 0, 0)),
               msgspec.structs.replace(d.feedback(session="m0"), engage_seq=1, engage_offset=Joints(0.5, 0, 0))):
        out = d.at(0.002, fb)
        assert out.command.setpoint == Joints.ZERO and out.command.engage_seq == 0


def test_a_new_epoch_starts_without_a_reindex():
    d = Driver(scale=Joints(1.0, 1.0, 1.0))
    d.engaged()
    d.at(0.002, msgspec.structs.replace(d.feedback(), engage_seq=2, engage_offset=Joints(0.5, 0, 0)))
    d.at(0.1, d.feedback(Joints(1.5, 0, 0), Mode.HOLD))
    out = d.at(0.61, d.feedback(Joints(1.5, 0, 0), Mode.HOLD, epoch=1))
    assert out.command.engage_epoch == 2 and out.command.engage_seq == 0 and out.command.setpoint == Joints(1.5, 0, 0)


def test_an_engage_offset_past_the_followers_engage_jump_is_refused_and_counted_once():
    d = Driver(scale=Joints(1.0, 1.0, 1.0))
    d.engaged(Joints(50.0, 0, 0))
    for t in (0.002, 0.003):
        out = d.at(t, msgspec.structs.replace(d.feedback(Joints(50.0, 0, 0)), engage_seq=2,
                                              engage_offset=Joints(40.0, 0, 0)))
        assert out.command.setpoint == Joints(50.0, 0, 0) and out.command.engage_seq == 0
    assert d.core.dropped == {"feedback:engage_offset": 1}
