"""``telecath demo --secure``: both sites and the demo's observer through a local router over mutual
TLS with access control, from a fresh deployment; the summary names the identities that connected."""

from __future__ import annotations

from tests.conftest import last_json_line, run_cli


def test_the_secure_demo_engages_through_the_router_with_one_certificate_per_identity(tmp_path):
    result = run_cli("demo", "--secure", "--headless", "--json", "--duration", "3", "--session", "sec",
                     "--keep-logs", str(tmp_path), timeout=120)
    assert result.returncode == 0, result.stderr
    summary = last_json_line(result.stdout)
    assert summary["endpoint"].startswith("tls/127.0.0.1:")
    assert set(summary["identities"]) == {"master.sec", "follower.sec", "observer.sec"}
    assert summary["commands_accepted"] > 100
    assert summary["link"]["rtt_ms"]["n"] > 0
    assert (tmp_path / "deployment" / "router.json5").is_file()
