import math

import msgspec
import pytest

from telecath.core.joints import Forces, Joints
from telecath.core.messages import (
    PROTOCOL_VERSION,
    STREAM_TYPES,
    CatheterShape,
    Feedback,
    FollowerState,
    Heartbeat,
    MasterCommand,
    Mode,
    TipState,
    Transition,
    decoder_for,
    encode,
)


def test_every_stream_round_trips():
    samples = {
        "command": MasterCommand(session_id="ab", seq=3, t_send=1.5, setpoint=Joints(1, 2, 3),
                                 velocity=Joints(0.1, 0.2, 0.3), engaged=True, clutch=False, engage_epoch=2),
        "state": FollowerState(session_id="ab", seq=1, t_send=2.0, mode=Mode.HOLD, measured=Joints(1, 2, 3),
                               commanded=Joints(1, 2, 3), faults=["limit_switch"], hold_since=1.9),
        "feedback": Feedback(session_id="ab", seq=9, t_send=3.0, force=Forces(0.1, 2.0, 3.0),
                             measured=Joints(4, 5, 6), command_seq=8, mode=Mode.ENGAGED),
        "heartbeat": Heartbeat(site="master", session_id="ab", seq=1, t_send=4.0, echo_t_send=3.9,
                               echo_hold_s=0.001),
        "tip": TipState(session_id="ab", seq=5, t_send=5.0, position_cm=(24.5, -3.6, 38.8), direction=(0.0, 1.0, 0.0),
                        tip_angle_deg=12.5, measured=Joints(1, 2, 3), command_seq=4),
        "event": Transition(site="follower", seq=2, t=6.0, from_mode="ENGAGED", to_mode="HOLD", reason="watchdog",
                            engage_epoch=3, session_id="ab"),
        "shape": CatheterShape(session_id="ab", seq=7, t_send=7.0, points_cm=[(16.5, -3.6, 38.8), (24.5, -3.6, 38.8)],
                               measured=Joints(1, 2, 3), command_seq=6, wall_T_mm=10.0),
    }
    assert set(samples) == set(STREAM_TYPES)
    for stream, message in samples.items():
        decoded = decoder_for(stream).decode(encode(message))
        assert decoded == message
        assert decoded.version == PROTOCOL_VERSION


def test_nan_survives_the_wire_so_the_follower_can_reject_it():
    message = MasterCommand(session_id="a", seq=1, t_send=0.0, setpoint=Joints(math.nan, 0, 0))
    assert math.isnan(decoder_for("command").decode(encode(message)).setpoint.T_mm)


def test_wrong_schema_is_a_validation_error():
    heartbeat = encode(Heartbeat(site="master", session_id="a", seq=1, t_send=0.0))
    with pytest.raises(msgspec.ValidationError):
        decoder_for("command").decode(heartbeat)
    with pytest.raises(msgspec.DecodeError):
        decoder_for("command").decode(b"\xc1\xc1")


def test_old_senders_without_newer_fields_still_decode():
    """Schema evolution: fields appended with defaults may be absent on the wire."""
    old = msgspec.msgpack.encode({"session_id": "a", "seq": 1, "t_send": 0.0, "setpoint": [1.0, 2.0, 3.0]})
    decoded = decoder_for("command").decode(old)
    assert decoded.engage_epoch == 0 and decoded.engaged is False and decoded.velocity == Joints.ZERO


@pytest.mark.parametrize("stream, field", [("command", "setpoint"), ("command", "velocity"),
                                           ("feedback", "measured"), ("feedback", "force")])
def test_a_joint_array_of_the_wrong_length_is_a_decode_error(stream, field):
    """A 2-element setpoint once decoded as valid (the third DOF silently 0)."""
    fields = {"session_id": "a", "seq": 1, "t_send": 0.0, "setpoint": [1.0, 2.0, 3.0], "measured": [1.0, 2.0, 3.0],
              "force": [0.0, 0.0, 0.0]}
    for bad in ([1.0, 2.0], [1.0, 2.0, 3.0, 4.0], []):
        with pytest.raises(msgspec.ValidationError):
            decoder_for(stream).decode(msgspec.msgpack.encode({**fields, field: bad}))
