"""``telecath experiment contact --lockstep``: the contact experiment in one process, from the CLI."""

from tests.conftest import last_json_line, run_cli


def test_lockstep_contact_from_the_cli_reports_the_same_metrics(tmp_path):
    proc = run_cli("experiment", "contact", "--lockstep", "--coupling", "direct", "--delay", "100ms", "--json",
                   "--keep-logs", str(tmp_path), timeout=60)
    assert proc.returncode == 0, proc.stderr
    result = last_json_line(proc.stdout)
    assert result["mode"] == "lockstep"
    assert result["verdict"] == "unstable"
    assert result["oscillation_growth"] > 1.0
    assert result["impairment"]["master_to_follower"].startswith("delay 100ms")
    assert (tmp_path / "master.npz").exists() and (tmp_path / "follower.npz").exists()


def test_lockstep_contact_checks_its_flags_like_the_process_run():
    proc = run_cli("experiment", "contact", "--lockstep", "--duration", "3", timeout=30)
    assert proc.returncode == 2
    assert "--duration" in proc.stderr and "Traceback" not in proc.stderr
