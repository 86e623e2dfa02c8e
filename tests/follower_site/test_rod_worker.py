"""The live rod model (follower_site/rod_worker.py): inline and worker-process stepping, the tip-map
fallback that status counts, and the mechanism's sensed loads through it."""

import time

import pytest

from follower_site.rod_worker import SOURCE_ROD_MODEL, SOURCE_TIP_MAP, InlineRod, RodWorkerProcess
from follower_site.vessel_device import live_catheter, vessel_environment, vessel_mechanism
from telecath.core.joints import Joints


def test_inline_rod_steps_every_dt_of_the_callers_clock():
    env = vessel_environment(10.0, 1000.0)
    rod = InlineRod(env.wall)
    for i in range(21):
        rod.put(i * 1e-3, 0.0, 0.0, 0.0, 0.0)
    assert rod.steps == 5  # t = 0, 5, 10, 15, 20 ms
    sample = rod.latest()
    assert sample["sim_time_s"] == pytest.approx(0.025)
    assert sample.nodes_m().shape == (rod.nodes, 3)


def test_live_catheter_uses_the_rod_when_fresh_and_falls_back_to_the_tip_map_counted():
    catheter = live_catheter(vessel_environment(10.0, 1000.0), rod="inline")
    q = Joints(0.0, 0.0, 0.0)
    for i in range(20):
        catheter.loads(i * 1e-3, q, Joints.ZERO)
    assert catheter.source == SOURCE_ROD_MODEL
    assert catheter.centerline_cm().shape == (catheter.node_count, 3)
    catheter.rod.error = "forced"  # a worker that stopped converging
    catheter.loads(0.021, q, Joints.ZERO)
    assert catheter.source == SOURCE_TIP_MAP
    status = catheter.status()
    assert status["fallbacks"] == 1 and status["fallback_ticks"] >= 1
    assert status["rod_error"] == "forced"
    assert catheter.centerline_cm() is None


def test_the_mechanism_senses_the_wall_through_its_load_cell():
    """Tip map only (fast): the handler driven 2 mm past the wall reads about -2 N on the load cell."""
    device = vessel_mechanism(live_catheter(vessel_environment(3.0, 1000.0), rod="off"))
    t = 0.0
    for target in [i * 0.02 for i in range(251)] + [5.0] * 1500:
        t += 1e-3
        device.update(t)
        device.servo_jp(Joints(target, 0.0, 0.0))
        device.write(t)
    assert device.measured_js().T_mm == pytest.approx(5.0, abs=0.05)
    assert device.true_jf().T_n == pytest.approx(-2.0, abs=0.1)
    assert device.measured_jf().T_n == pytest.approx(device.true_jf().T_n, abs=0.02)
    assert min(device.force_jump_bounds()) >= 0


def test_worker_process_steps_in_real_time_without_the_caller_waiting():
    env = vessel_environment(10.0, 1000.0)
    worker = RodWorkerProcess(env.wall)
    try:
        start = time.monotonic()
        worst_call = 0.0
        sample = None
        while time.monotonic() - start < 30.0:
            t0 = time.perf_counter()
            worker.put(time.monotonic(), 0.0, 0.0, 10.0, 0.0)
            sample = worker.latest()
            worst_call = max(worst_call, time.perf_counter() - t0)
            if sample is not None and sample["sim_time_s"] >= 0.5:
                break
            time.sleep(0.001)
        assert sample is not None and sample["sim_time_s"] >= 0.5, "the worker produced no samples in 30 s"
        assert worker.error is None
        assert sample["realtime_factor"] > 0  # its own figure; the rate under load belongs in benchmarks/
        assert sample["tip_angle_deg"] == 10.0
        assert worst_call < 0.05  # put/latest copy a few hundred numbers: they never wait for the worker
    finally:
        worker.close()
