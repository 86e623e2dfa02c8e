"""End to end: ``telecath demo --boards emulated`` runs both sites on emulated boards over pseudo-terminals
through the serial drivers (the tracking-error comparison with the in-process simulation is a benchmark claim,
benchmarks/serial_latency.py --demo)."""

from __future__ import annotations

import pytest

from tests.conftest import last_json_line, run_cli

pytestmark = [pytest.mark.integration, pytest.mark.slow]


def test_demo_runs_both_sites_on_emulated_boards(tmp_path):
    out = run_cli("demo", "--headless", "--json", "--duration", "6", "--boards", "emulated", "--keep-logs",
                  str(tmp_path), timeout=180)
    assert out.returncode == 0, out.stderr[-2000:]
    summary = last_json_line(out.stdout)
    serial = summary["serial"]
    assert set(serial) == {"master", "follower"}
    for site, link in serial.items():
        assert link["connected"] and link["connections"] == 1, (site, link)
        assert link["states"] > 500 and link["crc_errors"] == 0, (site, link)  # 6 s at 1 kHz: thousands
    assert summary["commands_accepted"] > 100, summary  # a starved machine holds the follower now and then
    errors = summary["tracking_error_rms"]
    assert all(v is not None and v == v for v in errors.values())
    assert (tmp_path / "follower-board.stderr").exists()
    assert not (tmp_path / "master.tty").exists() and not (tmp_path / "follower.tty").exists()  # links removed
