"""The catheter model in the follower: shipped map vs. the rod model, the 250 Hz sampler, the tip message."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from follower_site import catheter_sim
from follower_site.catheter_sim import CatheterSim
from sim import tip_map_data
from sim.catheter.kinematics import CatheterKinematics, pose_from_rod, rod_solution
from sim.catheter.knob import knob_step
from sim.catheter.runtime import TipMap
from telecath.core.errors import UserError
from telecath.core.joints import Joints
from telecath.core.messages import STREAM_TYPES, TipState, decoder_for, encode


@pytest.fixture(scope="module")
def shipped():
    return TipMap.load(tip_map_data.default_map_path())


@pytest.mark.parametrize("marker_g", [0.0, *tip_map_data.SHIPPED_MARKER_G])
def test_shipped_maps_match_the_model_fingerprint(marker_g):
    path = tip_map_data.default_map_path(marker_g)
    assert path.is_file(), f"{path} is missing: run python -m sim.tip_map_data"
    assert tip_map_data.stored_fingerprint(path) == tip_map_data.fingerprint(CatheterKinematics(), marker_g=marker_g), (
        "the shipped tip map is stale: regenerate it with `python -m sim.tip_map_data`")
    tip_map, info = tip_map_data.load_default_tip_map(marker_g=marker_g)
    assert info["source"] == "shipped" and info["marker_g"] == marker_g


@pytest.mark.parametrize("angle_index, roll_index", [(72, 0), (100, 9), (40, 20), (140, 35), (0, 17)])
def test_shipped_map_agrees_with_a_freshly_solved_rod(shipped, angle_index, roll_index):
    kin = CatheterKinematics()
    angle = float(shipped.tip_angles_deg[angle_index])
    roll = float(shipped.rolls_deg[roll_index])
    sol = rod_solution(kin.params, kin.frame, roll, angle, gravity=True)
    pose = pose_from_rod(kin.frame, 0.0, roll, sol.tip_position, sol.tip_rotation)
    position, direction = shipped.tip_at(0.0, roll, angle)
    # the map's columns are warm-started, a fresh solve is cold: both converge to the same shape
    assert np.allclose(position, pose.position_cm, atol=1e-5)
    assert np.allclose(direction, pose.direction / np.linalg.norm(pose.direction), atol=1e-6)  # tip_at normalizes


def test_a_stale_map_is_not_used(monkeypatch):
    calls = []
    monkeypatch.setattr(tip_map_data, "fingerprint", lambda kin, *a, **k: "something-else")
    monkeypatch.setattr(tip_map_data, "generate_default",
                        lambda kin=None, marker_g=0.0: (calls.append(marker_g) or "fresh", "x"))
    tip_map, info = tip_map_data.load_default_tip_map()
    assert calls == [0.0] and tip_map == "fresh" and info["source"] == "generated"


def test_the_marker_map_agrees_with_a_rod_carrying_the_marker():
    kin = CatheterKinematics()
    marked = TipMap.load(tip_map_data.default_map_path(2.0))
    bare = TipMap.load(tip_map_data.default_map_path(0.0))
    force = tip_map_data.marker_force_world_n(kin, 2.0)
    assert force == pytest.approx((0.0, 0.0, -2e-3 * 9.81))
    angle, roll = float(marked.tip_angles_deg[90]), float(marked.rolls_deg[9])
    sol = rod_solution(kin.params, kin.frame, roll, angle, gravity=True, tip_force_world_n=force)
    pose = pose_from_rod(kin.frame, 0.0, roll, sol.tip_position, sol.tip_rotation)
    assert np.allclose(marked.tip_at(0.0, roll, angle)[0], pose.position_cm, atol=1e-5)
    # 2 g at the tip of the straight horizontal section: about F L^3 / (3 EI) = 6.5 mm of sag
    sag_cm = bare.tip_at(0.0, 0.0, 0.0)[0][2] - marked.tip_at(0.0, 0.0, 0.0)[0][2]
    assert 0.5 < sag_cm < 0.8


def test_check_command_reports_the_shipped_map(capsys):
    assert tip_map_data.main(["--check"]) == 0
    assert "up to date" in capsys.readouterr().out


def test_sampler_runs_at_its_rate_on_an_absolute_schedule(shipped):
    sim = CatheterSim(shipped, rate_hz=250.0)
    steps = sum(sim.maybe_step(k * 1e-3, Joints.ZERO) for k in range(1000))
    assert steps == 250
    # after a long stall it resynchronizes instead of bursting
    assert sim.maybe_step(5.0, Joints.ZERO) and not sim.maybe_step(5.001, Joints.ZERO)


def test_tip_follows_the_knob_hysteresis_like_the_map_query(shipped):
    sim = CatheterSim(shipped)
    state = shipped.kinematics.knob.initial_state()
    knob = list(np.linspace(0, 30, 31)) + list(np.linspace(30, 0, 31))
    for b in knob:
        joints = Joints(20.0, 45.0, float(b))
        sim.step(joints)
        expected, direction, state = shipped.query(20.0, 45.0, float(b), state)
        assert np.allclose(sim.position_cm, expected)
    # back at B = 0 the tip stays bent (the knob's hysteresis), as the knob model says
    residual, _ = knob_step(shipped.kinematics.knob, sim.knob_state, 0.0)
    assert sim.tip_angle_deg == pytest.approx(residual)
    assert abs(sim.tip_angle_deg) > 1.0


def test_tip_message_round_trips_on_its_stream(shipped):
    sim = CatheterSim(shipped)
    sim.step(Joints(10.0, 0.0, 20.0))
    message = sim.message("abc", 7, 12.5, command_seq=99)
    assert STREAM_TYPES["tip"] is TipState
    decoded = decoder_for("tip").decode(encode(message))
    assert decoded.command_seq == 99 and decoded.measured == Joints(10.0, 0.0, 20.0)
    assert np.allclose(decoded.position_cm, sim.position_cm)
    assert sim.status()["rate_hz"] == 250.0 and sim.summary()["steps"] == 1


def test_from_args_options():
    assert catheter_sim.from_args(argparse.Namespace(tip_rate="0", tip_map=None)) is None
    sim = catheter_sim.from_args(argparse.Namespace(tip_rate="100", tip_map=None))
    assert sim.rate_hz == 100 and sim.map_info["source"] == "shipped"
    marked = catheter_sim.from_args(argparse.Namespace(tip_rate="250", tip_map=None, marker_g="2"))
    assert marked.map_info["marker_g"] == 2.0 and marked.map_info["path"].endswith("tip_map_marker_2g.npz")
    with pytest.raises(UserError, match="--marker-g"):
        catheter_sim.from_args(argparse.Namespace(tip_rate="250", tip_map=None, marker_g="80"))
    with pytest.raises(UserError, match="--tip-map"):
        catheter_sim.from_args(argparse.Namespace(tip_rate="250", tip_map="/nonexistent/map.npz"))
    with pytest.raises(UserError, match="--tip-rate"):
        catheter_sim.from_args(argparse.Namespace(tip_rate="-1", tip_map=None))
    with pytest.raises(ValueError):
        CatheterSim(None, rate_hz=0)


def test_the_shaft_transmission_sits_between_measured_joints_and_the_map(shipped):
    from sim.catheter.transmission import TransmissionParams

    sim = CatheterSim(shipped, transmission=TransmissionParams.of(4.0, 10.0))
    for t in np.linspace(0.0, 30.0, 61):
        sim.step(Joints(float(t), float(t), 20.0))
    assert (sim.shaft_T_mm, sim.shaft_R_deg) == pytest.approx((28.0, 25.0))  # trailing by half the play
    expected, _ = shipped.tip_at(28.0, 25.0, sim.tip_angle_deg)
    assert np.allclose(sim.position_cm, expected)
    assert sim.joints == Joints(30.0, 30.0, 20.0)  # the stream still reports the handler's joints
    assert sim.summary()["transmission"]["rotation_play_deg"] == 10.0
    assert CatheterSim(shipped).transmission.is_rigid


def test_from_args_shaft_play():
    sim = catheter_sim.from_args(argparse.Namespace(tip_rate="250", tip_map=None))
    assert sim.transmission.translation.full_play == catheter_sim.DEFAULT_SHAFT_PLAY_T_MM
    assert sim.transmission.rotation.full_play == catheter_sim.DEFAULT_SHAFT_PLAY_R_DEG
    rigid = catheter_sim.from_args(argparse.Namespace(tip_rate="250", tip_map=None, shaft_play_t="0", shaft_play_r="0"))
    assert rigid.transmission.is_rigid
    for bad in ("-1", "x", "500"):
        with pytest.raises(UserError, match="--shaft-play"):
            catheter_sim.from_args(argparse.Namespace(tip_rate="250", tip_map=None, shaft_play_t=bad))
