"""``telecath experiment paths --lockstep --control closed``: open and closed loop side by side."""

from __future__ import annotations

import csv
import json

import pytest

from telecath.cli import main

# T 5 -> 10 mm, R 0 -> 45 -> 0 deg at B 15 -> 25 deg: a few seconds simulated per mode
SMALL = """
name = "small"
kind = "path"
repeat = 1
lead_in_s = 0.3
[[setup]]
to = [5, 0, 15]
[[cycle]]
to = [10, 45, 25]
[[cycle]]
to = [5, 0, 15]
"""


@pytest.fixture
def small_scenario(tmp_path):
    path = tmp_path / "small.toml"
    path.write_text(SMALL)
    return path


def _closed(capsys, out, scenario, *argv: str) -> dict:
    assert main(["experiment", "paths", "--lockstep", "--control", "closed", "--scenario", str(scenario),
                 "--jobs", "2", "--out", str(out), "--json", *argv]) == 0
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_closed_loop_is_reported_beside_open_loop_with_overlaid_figures_and_the_same_seed_repeats_it(
        capsys, tmp_path, small_scenario):
    summary = _closed(capsys, tmp_path / "a", small_scenario, "--delay", "50ms", "--loss", "5%")
    rows = summary["closed_loop"]["rows"]
    again = _closed(capsys, tmp_path / "b", small_scenario, "--delay", "50ms", "--loss", "5%", "--no-plots")
    assert again["closed_loop"]["rows"] == rows  # lockstep: the same seed, the same numbers
    assert [(r["scenario"], r["plane"]) for r in rows] == [("small", p) for p in ("x-y", "x-z", "y-z")]
    assert all(r["cell"] == "both ways: delay 50ms, loss 5% (bernoulli)" for r in rows)
    assert all(r["closed_holds"] == 0 for r in rows)
    # The open-loop error of the shaft play and the dead zone is taken up by the loop (generous bound).
    worst_open, worst_closed = max(r["open_mee_cm"] for r in rows), max(r["closed_mee_cm"] for r in rows)
    assert worst_open > 0.2 and worst_closed < worst_open / 2, rows
    with open(tmp_path / "a" / "closed_loop.csv", newline="") as fh:
        assert [float(r["closed_mee_cm"]) for r in csv.DictReader(fh)] == [r["closed_mee_cm"] for r in rows]
    markdown = (tmp_path / "a" / "closed_loop.md").read_text()
    assert "| both ways: delay 50ms, loss 5% (bernoulli) | small | x-y |" in markdown
    assert "![small_open_vs_closed](small_open_vs_closed.png)" in markdown
    assert summary["closed_loop"]["figures"] == [str(tmp_path / "a" / "small_open_vs_closed.png")]
    assert (tmp_path / "a" / "small_open_vs_closed.png").stat().st_size > 10_000
    assert summary["control"] == "closed" and "Closed loop" in (tmp_path / "a" / "report.md").read_text()


# Without --lockstep the comparison runs over the real-time sites: tests/integration/test_closed_loop_paths.py


@pytest.mark.parametrize("argv, message", [
    (("--tracker-rate", "300"), "--tracker-rate: must be 40 to 250 Hz, got 300"),
    (("--tracker-latency", "1500"), "--tracker-latency: must be >= 0 and < 1000 ms, got 1500"),
    (("--tracker-noise", "-1"), "--tracker-noise: must be 0 to 20 mm"),
    (("--tracker-dropout", "1"), "--tracker-dropout: must be in [0, 1)"),
])
def test_bad_tracker_flags_are_one_line_errors_naming_the_flag(capsys, tmp_path, small_scenario, argv, message):
    assert main(["experiment", "paths", "--lockstep", "--control", "closed", "--scenario", str(small_scenario),
                 "--out", str(tmp_path / "x"), *argv]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]


def test_the_comparison_lists_and_draws_where_each_approach_ended(tmp_path):
    """The approaching scenario in closed_loop.md: per point the distance to the ideal point, open and
    closed, and a figure of where each ended (synthetic results: no runs)."""
    from telecath.experiments.closed_loop import ClosedLoopSettings, write_comparison

    def cell(errors):
        points = [{"point": [55.0, 0.0, 25.0], "ideal_cm": [30.0, -8.0, 38.0], "mean_cm": [30.0 + e, -8.0, 38.0],
                   "error_to_ideal_cm": e} for e in errors]
        return [{"cell": {}, "impairment": None, "scenarios": {"approaching": {"approach": points}}}]

    written = write_comparison(tmp_path, cell([1.2]), cell([0.04]), ClosedLoopSettings())
    assert written["approach"][0]["open_error_cm"] == 1.2 and written["approach"][0]["closed_error_cm"] == 0.04
    markdown = (tmp_path / "closed_loop.md").read_text()
    assert "| no impairment | (55, 0, 25) | 1.200 | 0.040 | 30.0x |" in markdown
    assert "![approaching_open_vs_closed](approaching_open_vs_closed.png)" in markdown
    assert (tmp_path / "approaching_open_vs_closed.png").stat().st_size > 10_000
