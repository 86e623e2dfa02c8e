"""``telecath experiment contact --lockstep``: the contact experiment in one process, from the CLI."""

import numpy as np
import pytest

from follower_site.haptics import TRACE_FIELDS
from master_site.haptics import MASTER_TRACE_FIELDS
from telecath.experiments.contact import STABLE_AMPLITUDE_MM, analyze_traces
from tests.conftest import last_json_line, run_cli


def test_lockstep_contact_from_the_cli_reports_the_same_metrics(tmp_path):
    proc = run_cli("experiment", "contact", "--lockstep", "--coupling", "direct", "--delay", "100ms", "--json",
                   "--keep-logs", str(tmp_path), timeout=60)
    assert proc.returncode == 0, proc.stderr
    result = last_json_line(proc.stdout)
    assert result["mode"] == "lockstep"
    assert result["verdict"] == "unstable"
    assert result["oscillation_growth"] > 1.0
    early, late = result["oscillation_mm"]["early"], result["oscillation_mm"]["late"]
    assert late >= STABLE_AMPLITUDE_MM and result["oscillation_growth"] == pytest.approx(late / early, abs=1e-3)
    assert min(result["energy_min_j"].values()) < 0  # the delayed direct coupling generated energy
    # The run's settings: the flags given and the defaults (12 s at 1 kHz, a 1000 N/m wall at 10 mm).
    assert (result["coupling"], result["duration_s"], result["rate_hz"]) == ("direct", 12.0, 1000.0)
    assert (result["wall_stiffness_n_per_m"], result["wall_position_mm"]) == (1000.0, 10.0)
    assert result["impairment"]["master_to_follower"] == result["impairment"]["follower_to_master"] == "delay 100ms"
    assert result["logs"] == str(tmp_path)
    # The kept logs are the run's traces: a row per tick over the whole run, and the metrics come from them.
    master = dict(np.load(tmp_path / "master.npz"))
    follower = dict(np.load(tmp_path / "follower.npz"))
    assert set(master) == set(MASTER_TRACE_FIELDS) and set(follower) == set(TRACE_FIELDS)
    for trace in (master, follower):
        assert len(trace["t"]) == 12 * 1000 + 1
        assert trace["t"][-1] - trace["t"][0] == pytest.approx(12.0, abs=1e-6)
    again = analyze_traces(master, follower, wall_mm=10.0, delay_m2f_s=0.1)
    assert again == {key: result[key] for key in again}


def test_lockstep_contact_checks_its_flags_like_the_process_run():
    proc = run_cli("experiment", "contact", "--lockstep", "--duration", "3", timeout=30)
    assert proc.returncode == 2
    assert "--duration" in proc.stderr and "Traceback" not in proc.stderr
