"""Path experiments, pure parts: scenarios, timelines, error metrics, sweep parsing, analysis, reports."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

from sim.catheter.kinematics import CatheterKinematics
from sim.mocap import MocapFrames
from sim.scenario import ScenarioError, ScenarioMotion, builtin_names, load_scenario, minimum_duration, parse_scenario
from telecath.core.errors import UserError
from telecath.core.joints import JointLimits, Joints
from telecath.experiments import metrics, report
from telecath.experiments.paths import (
    RunData,
    _scenario_toml,
    analyze_run,
    cell_args,
    ideal_positions,
    parse_sweep,
    sweep_cells,
)

TINY = """
name = "tiny"
kind = "path"
repeat = 2
lead_in_s = 0.5
[[setup]]
to = [10, 0, 20]
[[cycle]]
to = [10, 90, 20]
[[cycle]]
to = [10, 0, 20]
[[teardown]]
to = [0, 0, 0]
"""


# ----------------------------------------------------------------------------- scenarios
def test_builtin_scenarios_are_the_papers_four():
    assert builtin_names() == ["approaching", "circular", "infinity", "spiral"]
    circular = load_scenario("circular")
    assert circular.repeat == 5 and circular.kind == "path"
    assert [s.to.as_tuple() for s in circular.setup] == [(55, 0, 0), (55, 0, 25)]
    assert [s.to.as_tuple() for s in circular.cycle] == [(55, 360, 25), (55, 0, 25)]
    spiral = load_scenario("spiral")
    assert [s.to.as_tuple() for s in spiral.cycle] == [(100, 360, 30), (55, 0, 30)]
    infinity = load_scenario("infinity")
    moves = [(b.to - a.to).as_tuple() for a, b in zip((infinity.setup[-1], *infinity.cycle), infinity.cycle)]
    assert moves[:4] == [(0, 90, 0), (0, 0, -60), (0, -90, 0), (0, 0, 30)]  # R +90, B -60, R -90, B +30
    assert moves[4:] == [tuple(-v for v in m) for m in reversed(moves[:4])]  # and back
    assert infinity.cycle[-1].to == infinity.setup[-1].to
    approaching = load_scenario("approaching")
    assert [p.as_tuple() for p in approaching.points()] == [(0, 0, 0), (55, 0, 25), (10, -90, 0), (0, 0, -50),
                                                            (20, 90, 0), (25, 90, 0)]
    assert [p.as_tuple() for p in approaching.points()] == [p for p, _, _ in report.PAPER_APPROACH]


def test_a_scenario_file_by_path(tmp_path):
    path = tmp_path / "mine.toml"
    path.write_text(TINY)
    assert load_scenario(str(path)).name == "tiny"
    with pytest.raises(ScenarioError, match="not found"):
        load_scenario(str(tmp_path / "missing.toml"))
    with pytest.raises(ScenarioError, match="unknown scenario 'nope'.*circular"):
        load_scenario("nope")


@pytest.mark.parametrize("text, message", [
    ("kind = 'path'\n[[cycle]]\nto = [0, 0, 0]", "name"),
    ("name = 'x'\nkind = 'loop'\n[[cycle]]\nto = [0, 0, 0]", "kind"),
    ("name = 'x'", "cycle: at least one"),
    ("name = 'x'\ncolour = 1\n[[cycle]]\nto = [0, 0, 0]", "unknown key 'colour'"),
    ("name = 'x'\n[[cycle]]\nto = [0, 0]", r"cycle\[0\].to"),
    ("name = 'x'\n[[cycle]]\nto = [0, 'a', 0]", r"cycle\[0\].to\[1\]"),
    ("name = 'x'\n[[cycle]]\ndwell_s = 1", r"cycle\[0\]: missing 'to'"),
    ("name = 'x'\n[[cycle]]\nto = [0, 0, 0]\ndwell_s = -1", r"cycle\[0\].dwell_s"),
    ("name = 'x'\nrepeat = 0\n[[cycle]]\nto = [0, 0, 0]", "repeat"),
    ("name = 'x'\nspeed_fraction = 1.5\n[[cycle]]\nto = [0, 0, 0]", "speed_fraction"),
    ("name = 'x'\n[[cycle]]\nto = [0, 0, 0]\npoint = true\ndwell_s = 1", "point"),
    ("name = 'x'\nkind = 'approach'\n[[cycle]]\nto = [0, 0, 0]", "point = true"),
    ("name = 'x'\nkind = 'approach'\n[[cycle]]\nto = [0, 0, 0]\npoint = true\ndwell_s = 0.1", "dwell of at least"),
    ("name = 'x'\n[mocap]\nzoom = 2\n[[cycle]]\nto = [0, 0, 0]", "mocap: unknown key 'zoom'"),
    ("name = 'x'\n[[cycle]\nto = [0, 0, 0]", "not valid TOML"),
])
def test_invalid_scenarios_name_file_and_field(text, message):
    with pytest.raises(ScenarioError, match=message) as info:
        parse_scenario(text, "bad.toml")
    assert str(info.value).startswith("bad.toml")
    assert isinstance(info.value, UserError)


def test_an_explicit_duration_faster_than_the_follower_allows_is_an_error():
    text = "name = 'x'\n[[cycle]]\nto = [0, 90, 0]\nduration_s = 1.0"
    with pytest.raises(ScenarioError, match=r"cycle\[0\].duration_s.*too fast.*at least"):
        ScenarioMotion(parse_scenario(text, "fast.toml"))
    slow = ScenarioMotion(parse_scenario("name = 'x'\n[[cycle]]\nto = [0, 90, 0]\nduration_s = 10.0", "s.toml"))
    assert slow.segments[0].duration_s == 10.0


# ----------------------------------------------------------------------------- timeline
def test_timeline_respects_the_speed_limits_given_at_run_time():
    scenario = parse_scenario(TINY, "tiny.toml")
    for limits in (JointLimits(), JointLimits(max_speed=Joints(10.0, 20.0, 40.0))):
        motion = ScenarioMotion(scenario, limits)
        allowed = [scenario.speed_fraction * v for v in limits.max_speed.as_tuple()]
        peak = motion.peak_speed().as_tuple()
        assert all(p <= a * (1 + 1e-6) for p, a in zip(peak, allowed))
        assert max(p / a for p, a in zip(peak, allowed)) > 0.99  # and uses them
    fast = ScenarioMotion(scenario, JointLimits(max_speed=Joints(30.0, 40.0, 80.0)))
    slow = ScenarioMotion(scenario, JointLimits(max_speed=Joints(30.0, 20.0, 80.0)))
    r_fast = fast.segments[1].duration_s - scenario.ramp_s
    assert slow.segments[1].duration_s - scenario.ramp_s == pytest.approx(2 * r_fast)


def test_timeline_passes_every_waypoint_and_starts_at_rest():
    scenario = parse_scenario(TINY, "tiny.toml")
    motion = ScenarioMotion(scenario)
    assert motion(0.0) == (Joints.ZERO, Joints.ZERO)
    assert motion(scenario.lead_in_s * 0.9)[0] == scenario.start
    assert [s.section for s in motion.segments] == ["setup", "cycle", "cycle", "cycle", "cycle", "teardown"]
    assert [s.repeat for s in motion.segments] == [-1, 0, 0, 1, 1, -1]
    for seg in motion.segments:
        position, velocity = motion(seg.t_move_end - 1e-9)
        assert np.allclose(position.as_tuple(), seg.end.as_tuple(), atol=1e-6)
        assert np.allclose(velocity.as_tuple(), 0.0, atol=1e-3)
    assert motion(motion.duration_s + 5)[0] == Joints.ZERO
    start, end = motion.cycle_window(1)
    assert start == motion.segments[3].t0 and end == motion.segments[4].t_end
    assert motion.segment_at(0.1) is None and motion.segment_at(motion.duration_s + 1) is None


def test_position_is_continuous_and_velocity_is_its_derivative():
    motion = ScenarioMotion(parse_scenario(TINY, "tiny.toml"))
    t = np.arange(0, motion.duration_s, 1e-3)
    q = np.array([motion(float(x))[0].as_tuple() for x in t])
    v = np.array([motion(float(x))[1].as_tuple() for x in t])
    step_limit = 0.9 * np.array(JointLimits().max_speed.as_tuple()) * 1e-3 * 1.001
    assert np.all(np.abs(np.diff(q, axis=0)) <= step_limit)  # no jumps at 1 ms
    assert np.allclose(np.gradient(q, t, axis=0)[5:-5], v[5:-5], atol=0.5)


def test_minimum_duration():
    assert minimum_duration(Joints(0, 0, 0), Joints(1, 1, 1), 0.5, 0.3) == 0.0
    assert minimum_duration(Joints(10, 90, 0), Joints(30, 40, 80), 0.9, 0.3) == pytest.approx(90 / 36 + 0.3)


def test_scenario_survives_its_toml_copy():
    for name in builtin_names():
        scenario = load_scenario(name).with_repeat(2)
        again = parse_scenario(_scenario_toml(scenario), scenario.source)
        assert ScenarioMotion(again).duration_s == pytest.approx(ScenarioMotion(scenario).duration_s)
        assert again.repeat == 2 and again.points() == scenario.points() and again.mocap == scenario.mocap


# ----------------------------------------------------------------------------- metrics
def test_mee_and_mae_by_hand():
    e = metrics.mee_mae(np.array([[3.0, 4.0], [0.0, -1.0]]))
    assert e["mee_cm"] == pytest.approx((5 + 1) / 2) and e["mae_cm"] == pytest.approx((7 + 1) / 2)
    assert metrics.mee_mae(np.zeros((0, 2))) == {"mee_cm": None, "mae_cm": None}


def test_time_aligned_errors_project_the_error_onto_each_plane():
    desired = np.random.default_rng(0).normal(size=(50, 3))
    e = metrics.time_aligned_errors(desired + [0.3, 0.4, 1.2], desired)
    assert e["x-y"]["mee_cm"] == pytest.approx(0.5) and e["x-y"]["mae_cm"] == pytest.approx(0.7)
    assert e["x-z"]["mee_cm"] == pytest.approx(math.hypot(0.3, 1.2)) and e["x-z"]["mae_cm"] == pytest.approx(1.5)
    assert e["y-z"]["mee_cm"] == pytest.approx(math.hypot(0.4, 1.2)) and e["y-z"]["mae_cm"] == pytest.approx(1.6)
    assert e["3d"]["mee_cm"] == pytest.approx(1.3)
    with pytest.raises(ValueError):
        metrics.time_aligned_errors(desired, desired[:3])


def test_path_errors_use_the_nearest_point_in_each_plane():
    x = np.linspace(-1, 1, 2001)
    line = np.column_stack([x, np.zeros_like(x), np.zeros_like(x)])  # along X_w
    measured = np.array([[0.2, 0.3, 0.4], [-0.5, 0.3, 0.4]])
    e = metrics.path_errors(measured, line)
    assert e["x-y"] == pytest.approx({"mee_cm": 0.3, "mae_cm": 0.3})
    assert e["x-z"] == pytest.approx({"mee_cm": 0.4, "mae_cm": 0.4})
    assert e["y-z"] == pytest.approx({"mee_cm": 0.5, "mae_cm": 0.7})  # the line projects to a point
    assert e["3d"]["mee_cm"] == pytest.approx(0.5)
    # a point on the path, whatever the timing, has no path error
    assert metrics.path_errors(line[::7], line)["x-y"]["mee_cm"] == 0.0


def test_mae_lies_between_mee_and_sqrt2_mee():
    d = np.random.default_rng(1).normal(size=(5000, 2))
    e = metrics.mee_mae(d)
    assert e["mee_cm"] <= e["mae_cm"] <= math.sqrt(2) * e["mee_cm"]
    assert e["mae_cm"] / e["mee_cm"] == pytest.approx(4 / math.pi, rel=0.02)  # isotropic errors


def test_approach_statistics_by_hand():
    points = np.array([[[1.0, 2.0, 3.0]], [[3.0, 2.0, 5.0]], [[np.nan, np.nan, np.nan]]])
    (stats,) = metrics.approach_statistics(points)
    assert stats["mean_cm"] == [2.0, 2.0, 4.0] and stats["n"] == 2
    assert stats["std_cm"] == pytest.approx([math.sqrt(2), 0.0, math.sqrt(2)])  # sample std, ddof = 1
    (single,) = metrics.approach_statistics(points[:1])
    assert single["std_cm"] == [0.0, 0.0, 0.0]
    assert metrics.approach_statistics(points[2:])[0]["mean_cm"] is None


# ----------------------------------------------------------------------------- sweep
def test_parse_sweep_applies_a_trailing_unit_and_makes_the_grid():
    axes = parse_sweep(["delay=0,50,100,200ms", "loss=0,5,10%"])
    assert axes == [("delay", ["0ms", "50ms", "100ms", "200ms"]), ("loss", ["0%", "5%", "10%"])]
    cells = sweep_cells(axes)
    assert len(cells) == 12 and cells[0] == {"delay": "0ms", "loss": "0%"} and cells[1] == {"delay": "0ms",
                                                                                           "loss": "5%"}
    assert parse_sweep(["delay=1s,20ms"]) == [("delay", ["1s", "20ms"])]
    assert parse_sweep([]) == [] and sweep_cells([]) == [{}]


@pytest.mark.parametrize("spec, message", [("delay", "FLAG=V1"), ("speed=1,2", "not an impairment flag"),
                                           ("loss=0,150%", "--loss"), ("delay=0,,5ms", "empty value"),
                                           ("delay=5,5ms", "repeated"), ("delay=fast", "not a number")])
def test_parse_sweep_errors(spec, message):
    with pytest.raises(UserError, match=message):
        parse_sweep([spec])
    with pytest.raises(UserError, match="twice"):
        parse_sweep(["delay=0ms", "delay=5ms"])


def test_cell_args_replace_only_the_swept_flags():
    import argparse

    args = argparse.Namespace(delay=["m2f:5ms"], loss=["1%"], jitter=["2ms"])
    out = cell_args(args, {"delay": "50ms"})
    assert out.delay == ["50ms"] and out.loss == ["1%"] and out.jitter == ["2ms"] and args.delay == ["m2f:5ms"]


# ----------------------------------------------------------------------------- analysis (synthetic runs)
def test_vectorized_ideal_positions_equal_the_kinematics():
    kin = CatheterKinematics()
    rng = np.random.default_rng(2)
    joints = np.column_stack([rng.uniform(0, 100, 200), rng.uniform(-720, 720, 200), rng.uniform(-60, 60, 200)])
    joints[:3, 2] = [0.0, 1e-12, -1e-12]
    expected = np.array([kin.ideal_forward(*row).position_cm for row in joints])
    assert np.allclose(ideal_positions(kin, joints), expected, atol=1e-9)



def _synthetic_run(scenario_text: str, offset_cm=(0.0, 0.0, 0.0), lag_s: float = 0.02, rate: float = 500.0):
    """A run where the follower executes every command exactly, lag_s late, and the marker sits offset_cm off."""
    kin = CatheterKinematics()
    scenario = parse_scenario(scenario_text, "synthetic.toml")
    motion = ScenarioMotion(scenario)
    t0 = 100.0
    seq = np.arange(1, int(motion.duration_s * rate) + 1)
    t_send = t0 + (seq - 1) / rate
    setpoints = np.array([motion(float(t - t0))[0].as_tuple() for t in t_send])
    commands = np.column_stack([seq, t_send, setpoints])
    frame_t = np.arange(t0 + lag_s, t0 + motion.duration_s, 1 / 250)
    applied = np.minimum(np.floor((frame_t - lag_s - t0) * rate + 1e-9).astype(int) + 1, seq[-1])
    positions = ideal_positions(kin, setpoints[applied - 1]) + np.asarray(offset_cm)
    frames = MocapFrames(frame_t, positions, positions, applied)
    return RunData(scenario=scenario, motion=motion, frames=frames, commands=commands, t0=t0,
                   start_joints=(0.0, 0.0, 0.0)), kin


def test_analysis_pairs_frames_with_the_command_being_executed():
    run, kin = _synthetic_run(TINY, offset_cm=(0.0, 0.3, 0.4), lag_s=0.05)
    res = analyze_run(run, kin)
    ta = res["time_aligned"]
    assert ta["y-z"]["mee_cm"] == pytest.approx(0.5, abs=1e-6) and ta["y-z"]["mae_cm"] == pytest.approx(0.7, abs=1e-6)
    assert ta["x-y"]["mee_cm"] == pytest.approx(0.3, abs=1e-6) and ta["x-z"]["mee_cm"] == pytest.approx(0.4, abs=1e-6)
    assert res["command_age_ms"] == pytest.approx(50, abs=3)
    # the wall-clock error sees the 50 ms lag on top of the offset; the path error sees less than the offset
    assert res["wallclock"]["3d"]["mee_cm"] > ta["3d"]["mee_cm"]
    assert res["path"]["y-z"]["mee_cm"] <= 0.5 + 1e-6
    assert set(np.unique(res["_plot"]["repeat"])) == {0, 1}


def test_analysis_of_an_exact_run_has_no_error():
    run, kin = _synthetic_run(TINY, lag_s=0.0)
    res = analyze_run(run, kin)
    for plane in metrics.PLANES:
        assert res["time_aligned"][plane]["mee_cm"] == pytest.approx(0.0, abs=1e-9)
        assert res["path"][plane]["mee_cm"] < 0.01  # the densely sampled path's spacing


APPROACH = """
name = "points"
kind = "approach"
repeat = 3
lead_in_s = 0.5
[[cycle]]
to = [0, 0, 0]
dwell_s = 1.0
point = true
[[cycle]]
to = [20, 0, 20]
dwell_s = 1.0
point = true
"""


def test_approach_analysis_averages_each_dwell_end():
    run, kin = _synthetic_run(APPROACH, offset_cm=(0.1, 0.0, 0.0), lag_s=0.02)
    res = analyze_run(run, kin)
    assert [a["point"] for a in res["approach"]] == [[0, 0, 0], [20, 0, 20]]
    for a in res["approach"]:
        assert a["n"] == 3
        assert np.allclose(a["mean_cm"], np.array(a["ideal_cm"]) + [0.1, 0, 0], atol=1e-6)
        assert np.allclose(a["std_cm"], 0.0, atol=1e-9)
        assert a["error_to_ideal_cm"] == pytest.approx(0.1, abs=1e-6)


# ----------------------------------------------------------------------------- reports
def _results():
    run, kin = _synthetic_run(TINY, offset_cm=(0.0, 0.3, 0.4))
    tiny = analyze_run(run, kin)
    tiny["scenario"] = "circular"  # so that the paper's row is matched
    arun, _ = _synthetic_run(APPROACH)
    points = analyze_run(arun, kin)
    return [{"cell": {}, "impairment": {"seed": 1}, "scenarios": {"circular": tiny, "points": points}}]


def test_summary_has_the_documented_json_keys(tmp_path):
    results = _results()
    summary = report.build_summary(results, [], wall_s=12.0, rate_hz=500.0, follower_device="lag",
                                   limits=JointLimits(), out=tmp_path)
    json.dumps(summary)
    e = summary["paths"]["circular"]["y-z"]
    assert e["mee_cm"] == pytest.approx(0.5, abs=1e-3) and e["paper_mee_cm"] == 0.81
    assert {"path_mee_cm", "path_mae_cm", "wallclock_mee_cm", "wallclock_mae_cm"} <= set(e)
    assert len(summary["approach"][0]["mean_cm"]) == 3 and len(summary["approach"][0]["std_cm"]) == 3
    assert summary["approach"][0]["paper_mean_cm"] == [24.517, -3.587, 38.768]  # (0, 0, 0) is the paper's home row
    assert summary["approach"][1]["paper_mean_cm"] is None


def test_reports_are_written_without_figures(tmp_path):
    results = _results()
    summary = report.build_summary(results, [], 12.0, 500.0, "lag", JointLimits(), tmp_path)
    figures = report.write_all(tmp_path, results, [], summary, plots=False)
    assert figures == []
    text = (tmp_path / "report.md").read_text()
    assert "| circular | y-z | 0.50 | 0.70 |" in text and "0.81" in text and "--no-plots" in text
    rows = list(csv.DictReader(open(tmp_path / "errors.csv")))
    assert [(r["path"], r["plane"]) for r in rows] == [("circular", p) for p in metrics.PLANES]
    assert len(list(csv.DictReader(open(tmp_path / "approach.csv")))) == 2
    assert json.loads((tmp_path / "summary.json").read_text())["paths"]["circular"]["x-y"]["paper_mae_cm"] == 1.34


def test_missing_matplotlib_skips_figures_with_a_note(tmp_path, monkeypatch, capsys):
    results = _results()
    summary = report.build_summary(results, [], 12.0, 500.0, "lag", JointLimits(), tmp_path)
    monkeypatch.setattr(report, "_matplotlib", lambda: None)
    assert report.write_all(tmp_path, results, [], summary, plots=True) == []
    assert "pip install 'telecath[plot]'" in (tmp_path / "report.md").read_text()
    assert "figures skipped" in capsys.readouterr().err


def test_sweep_report_shows_both_errors_per_cell(tmp_path):
    pytest.importorskip("matplotlib")
    base = _results()[0]
    axes = [("delay", ["0ms", "50ms"]), ("loss", ["0%"])]
    results = [{**base, "cell": {"delay": d, "loss": "0%"}} for d in ("0ms", "50ms")]
    summary = report.build_summary(results, axes, 30.0, 500.0, "lag", JointLimits(), tmp_path)
    figures = report.write_all(tmp_path, results, axes, summary, plots=True)
    assert sorted(p.rsplit("/", 1)[-1] for p in figures) == ["circular.png", "sweep.png"]
    assert all((tmp_path / name).stat().st_size > 10000 for name in ("circular.png", "sweep.png"))
    rows = list(csv.DictReader(open(tmp_path / "sweep.csv")))
    assert len(rows) == 2 * 3 and {"time_aligned_mee_cm", "path_mee_cm"} <= set(rows[0])
    text = (tmp_path / "report.md").read_text()
    assert "circular time-aligned | circular path" in text
    assert summary["sweep"][1]["mean_over_planes"]["circular"]["path_mee_cm"] is not None
