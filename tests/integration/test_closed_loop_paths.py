"""``telecath experiment paths --control closed`` without ``--lockstep``: the comparison over the two
real-time site processes (Zenoh on 127.0.0.1), open loop then closed loop, in one report."""

from __future__ import annotations

import json

import pytest

from telecath.cli import main
from tests.telecath.test_experiment_paths_closed import SMALL

pytestmark = [pytest.mark.integration, pytest.mark.slow]


def test_the_real_time_sites_run_the_closed_loop_comparison(capsys, tmp_path):
    scenario = tmp_path / "small.toml"
    scenario.write_text(SMALL)
    assert main(["experiment", "paths", "--control", "closed", "--scenario", str(scenario), "--out",
                 str(tmp_path / "out"), "--json", "--no-plots"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["mode"] == "realtime" and summary["control"] == "closed"
    rows = summary["closed_loop"]["rows"]
    assert [(r["scenario"], r["plane"]) for r in rows] == [("small", p) for p in ("x-y", "x-z", "y-z")]
    # Measured on the loaded 2-core box: open 1.1-1.5 cm, closed 0.06-0.09 cm (14-17x). Generous bounds.
    assert all(r["open_mee_cm"] > 0.2 for r in rows), rows
    assert all(r["closed_mee_cm"] < r["open_mee_cm"] / 2 for r in rows), rows
    assert all(r["closed_holds"] == 0 for r in rows), rows
    follower = json.loads((tmp_path / "out" / "runs" / "closed" / "small" / "follower.json").read_text())
    assert follower["control"] == "closed" and follower["tracker"]["delivered"] > 0
    assert (tmp_path / "out" / "runs" / "open" / "small" / "recording.mcap").is_file()
    assert (tmp_path / "out" / "closed_loop.md").is_file()
