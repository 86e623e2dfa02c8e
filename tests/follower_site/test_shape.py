"""The follower's centerline stream: the tip-map shape against the rod statics, and its publisher."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from follower_site.catheter_sim import CatheterSim
from follower_site.shape import ShapePublisher, TipMapShape, hermite_centerline_cm, rod_nodes_to_world_cm, wall_of
from sim.catheter.kinematics import rod_solution
from sim.catheter.rod import DEFAULT_STATIC_INTERVALS
from sim.tip_map_data import load_default_tip_map
from telecath.core.joints import Joints
from telecath.core.messages import decoder_for
from transport.link import SiteLink


@pytest.fixture(scope="module")
def tip_map():
    return load_default_tip_map()[0]


def test_no_centerline_before_the_first_step_then_the_statics_node_count(tip_map):
    sim = CatheterSim(tip_map)
    shape = TipMapShape(sim)
    assert shape.centerline_cm() is None
    sim.step(Joints(0.0, 0.0, 0.0))
    points = shape.centerline_cm()
    assert points.shape == (DEFAULT_STATIC_INTERVALS + 1, 3)


def test_straight_catheter_lies_on_the_insertion_axis_from_the_base_to_the_tip(tip_map):
    sim = CatheterSim(tip_map)
    sim.step(Joints(12.0, 0.0, 0.0))
    points = TipMapShape(sim).centerline_cm()
    frame = tip_map.kinematics.frame
    np.testing.assert_allclose(points[0], frame.base_origin_cm(sim.shaft_T_mm), atol=1e-9)
    np.testing.assert_allclose(points[-1], sim.position_cm, atol=1e-9)
    # gravity sags the straight section a little: the tip is below the axis, never beside it
    steps = np.linalg.norm(np.diff(points, axis=0), axis=1)
    assert steps.sum() == pytest.approx(100 * tip_map.kinematics.params.length_m, rel=0.01)
    assert np.ptp(steps) < 0.05 * steps.mean()


@pytest.mark.parametrize("joints", [(5.0, 0.0, 20.0), (5.0, 90.0, 35.0), (20.0, 200.0, -30.0), (0.0, 300.0, 50.0)])
def test_centerline_follows_the_rod_statics_within_a_millimetre(tip_map, joints):
    """Every node of the solved rod (with gravity) lies within 1 mm of the published curve (measured: 0.2 mm
    at 95 deg, 0.75 mm at 180 deg of bending of the 8 cm section), and its ends are the map's base and tip."""
    sim = CatheterSim(tip_map)
    sim.step(Joints(*joints))
    points = TipMapShape(sim).centerline_cm()
    kin = tip_map.kinematics
    solution = rod_solution(kin.params, kin.frame, sim.shaft_R_deg, sim.tip_angle_deg, gravity=True)
    rod = rod_nodes_to_world_cm(kin.frame, sim.shaft_T_mm, sim.shaft_R_deg, solution.position)
    np.testing.assert_allclose(points[-1], sim.position_cm, atol=1e-9)
    assert np.linalg.norm(rod[-1] - points[-1]) < 0.05  # the map itself interpolates the tip (cm)
    dense = hermite_centerline_cm(points[0], np.array(kin.frame.insertion_axis), points[-1], sim.direction,
                                  100 * kin.params.length_m, 500)
    distance_cm = np.min(np.linalg.norm(rod[:, None, :] - dense[None], axis=2), axis=1)
    assert distance_cm.max() < 0.1, (sim.tip_angle_deg, distance_cm.max())


class _Wall:
    position_mm = 12.5


class _ContactDevice:
    class environment:
        wall = _Wall()


def test_wall_of_reads_a_contact_device_and_nothing_else():
    assert wall_of(_ContactDevice()) == 12.5
    assert wall_of(object()) is None


def test_publisher_sends_typed_shapes_that_decode(zenoh_pair, tip_map):
    follower, observer = zenoh_pair
    link = SiteLink(follower, "t1", "follower")
    sim = CatheterSim(tip_map)
    publisher = ShapePublisher(link, TipMapShape(sim), wall_T_mm=10.0)
    received: list[bytes] = []
    arrived = threading.Event()

    def on_sample(sample):
        received.append(sample.payload.to_bytes())
        arrived.set()

    sub = observer.declare_subscriber("telecath/t1/follower/shape", on_sample)
    try:
        assert publisher.put("sid", 1.0, Joints.ZERO, 0) is False  # no step yet: nothing sent
        sim.step(Joints(3.0, 10.0, 15.0))
        for _ in range(200):  # until the subscription has propagated (generous: a loaded machine)
            publisher.put("sid", 1.0, sim.joints, 7)
            if arrived.wait(0.05):
                break
        assert received, "no shape arrived in 10 s"
        shape = decoder_for("shape").decode(received[0])
        assert len(shape.points_cm) == DEFAULT_STATIC_INTERVALS + 1
        assert shape.source == "tip_map" and shape.command_seq == 7 and shape.wall_T_mm == 10.0
        np.testing.assert_allclose(shape.points_cm[-1], sim.position_cm, atol=1e-3)
    finally:
        sub.undeclare()
        link.close()
