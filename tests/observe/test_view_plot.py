"""``telecath replay FILE --plot OUT.png``: joints, forces, RTT and modes of a recording in one figure."""

from __future__ import annotations

import pytest

from telecath.observe.view_plot import read_series
from tests.conftest import last_json_line, run_cli
from tests.observe.test_foxglove_recording import N, recorded  # noqa: F401 (fixture)


def test_series_hold_the_recorded_joints_forces_rtt_and_modes(recorded):  # noqa: F811
    path, _ = recorded
    series = read_series(path)
    assert len(series["measured"].t) == len(series["commanded"].t) == len(series["mode"].t) == N
    assert [q.T_mm for q in series["commanded"].values] == [i * 0.5 for i in range(1, N + 1)]
    assert len(series["force"].t) == N // 10  # one feedback in ten (1 kHz -> 100 Hz)
    assert series["rtt_follower"].values[0] == (0.4, 0.9) and series["command_loss"].values[0] == 0.01
    assert series["events"].values[0] == ("follower", "HOLD")
    assert series["mode"].t == sorted(series["mode"].t) and series["mode"].t[0] >= 0


def test_plot_writes_a_png_with_every_panel(recorded, tmp_path):  # noqa: F811
    pytest.importorskip("matplotlib", reason="the plot extra (matplotlib) is not installed")
    path, _ = recorded
    out = tmp_path / "run.png"
    result = run_cli("replay", str(path), "--plot", str(out), "--json")
    assert result.returncode == 0, result.stderr
    report = last_json_line(result.stdout)
    assert report["panels"] == ["joint T_mm", "joint R_deg", "joint B_deg", "forces", "rtt and loss", "modes"]
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 20_000


def test_plot_refuses_an_output_that_is_not_a_png(tmp_path, recorded):  # noqa: F811
    path, _ = recorded
    bad = run_cli("replay", str(path), "--plot", str(tmp_path / "run.jpg"))
    assert bad.returncode == 2 and "--plot" in bad.stderr and "Traceback" not in bad.stderr
