"""Every command with ``--config FILE`` from ``telecath deploy init``, as a user runs them: router,
follower, master, record, dashboard, replay; and the one-line errors when a file or the link is wrong."""

from __future__ import annotations

import json

import pytest

from tests.conftest import last_json_line, run_cli
from tests.faults._support import ToolProcess
from tests.security.conftest import make_deployment, secure_follower
from tests.security.test_access_control import load_config, write_config


@pytest.fixture
def cli_deployment(tmp_path):
    return make_deployment(tmp_path / "dep", sessions=("cli",))


def test_router_sites_recorder_dashboard_and_replay_run_with_the_generated_configs(cli_deployment, tmp_path):
    dep, mcap = cli_deployment, tmp_path / "run.mcap"
    router = ToolProcess("router", "--config", str(dep.router_config), ready_text="listening on tls/")
    router.wait_ready()
    try:
        follower = secure_follower(dep, "cli", summary=tmp_path / "follower.json")
        recorder = ToolProcess("record", "--session", "cli", "--config", str(dep.config("observer", "cli")),
                               "--out", str(mcap), "--status-interval", "0.5s", ready_text="recording")
        try:
            recorder.wait_ready()
            master = run_cli("master", "--session", "cli", "--config", str(dep.config("master", "cli")),
                             "--duration", "3", "--json", timeout=90)
            assert master.returncode == 0, master.stderr
            engages = [e for e in last_json_line(master.stdout)["engage_events"] if e["event"] == "engage"]
            assert engages, "the master never engaged the follower over TLS"
            dashboard = run_cli("dashboard", "--session", "cli", "--config", str(dep.config("observer", "cli")),
                                "--duration", "1", timeout=60)
            assert dashboard.returncode == 0, dashboard.stderr
        finally:
            assert recorder.stop() == 0, "".join(recorder.stderr)
            summary = follower.stop()
        assert summary["accepted"] > 100 and summary["dropped"].get("wrong_session", 0) == 0
        channels = json.loads(run_cli("replay", str(mcap), "--json").stdout)["channels"]
        assert channels["telecath/cli/master/command"]["count"] > 100
        assert channels["telecath/cli/follower/feedback"]["count"] > 100
        replay = run_cli("replay", str(mcap), "--publish", "--speed", "20", "--json", "--wait-subscribers", "0",
                         "--config", str(dep.config("master", "cli")), timeout=90)
        assert replay.returncode == 0, replay.stderr
        assert last_json_line(replay.stdout)["published"] > 0

        # Errors, one line each, naming what failed: a handshake the router refuses ...
        config = load_config(dep.config("observer", "cli"))
        tls = config["transport"]["link"]["tls"]
        del tls["connect_private_key"], tls["connect_certificate"]
        refused = run_cli("dashboard", "--session", "cli", "--duration", "1", "--connect-timeout", "2",
                          "--config", str(write_config(tmp_path / "no-cert.json5", config)))
        assert refused.returncode == 2 and "the router refused our certificate" in refused.stderr
        assert len(refused.stderr.strip().splitlines()) == 1
    finally:
        router.stop()
    # ... a router that is not there ...
    gone = run_cli("record", "--session", "cli", "--out", str(tmp_path / "x.mcap"), "--connect-timeout", "1",
                   "--config", str(dep.config("observer", "cli")))
    assert gone.returncode == 2 and "nothing listens on 127.0.0.1" in gone.stderr


@pytest.mark.parametrize("command", ["router", "master", "follower", "dashboard", "record"])
def test_file_mistakes_are_one_line_before_anything_connects(cli_deployment, tmp_path, command):
    dep = cli_deployment
    role = {"router": None, "record": "observer", "dashboard": "observer"}.get(command, command)
    path = dep.router_config if role is None else dep.config(role, "cli")
    config = load_config(path)
    tls = config["transport"]["link"]["tls"]
    side = "listen" if role is None else "connect"
    other_key = str(dep.directory / "certs" / "follower.cli.key" if role != "follower" else
                    dep.directory / "certs" / "master.cli.key")
    tls[f"{side}_private_key"] = other_key
    argv = {"router": [], "record": ["--out", str(tmp_path / "x.mcap")], "dashboard": ["--duration", "1"],
            "master": ["--duration", "1"], "follower": ["--duration", "1"]}[command]
    mismatch = write_config(tmp_path / "mismatch.json5", config)
    result = run_cli(command, *(["--session", "cli"] if command != "router" else []), *argv, "--config", str(mismatch))
    lines = result.stderr.strip().splitlines()
    assert result.returncode == 2 and len(lines) == 1, result.stderr
    assert f"{side}_certificate: {other_key}: is not the private key of" in lines[0]
    missing = run_cli(command, *(["--session", "cli"] if command != "router" else []), *argv,
                      "--config", str(tmp_path / "nope.json5"))
    assert missing.returncode == 2 and "--config: file not found" in missing.stderr
