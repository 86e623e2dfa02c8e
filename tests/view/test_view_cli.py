"""``telecath view`` refuses user mistakes with one line (which flag, what was wrong), and serves a
session it joins with nothing running yet (the view waits for the sites; it never publishes)."""

from __future__ import annotations

import socket
import subprocess
import sys

from tests.conftest import REPO, run_cli
from tests.view._foxglove_client import foxglove_client, wait_for_port
from transport.ports import free_tcp_port


def _error(*args: str) -> str:
    result = run_cli("view", *args)
    assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr
    return result.stderr


def test_mistakes_are_one_line_errors(endpoint):
    assert "--connect" in _error("--session", "s")
    assert "--port" in _error("--session", "s", "--connect", endpoint, "--port", "eighty")
    assert "--port" in _error("--session", "s", "--connect", endpoint, "--port", "70000")
    assert "--session" in _error("--session", "no/slash", "--connect", endpoint)


def test_a_port_in_use_is_refused_with_the_flag_named(endpoint, zenoh_pair):
    listening, _ = zenoh_pair  # the peer the view connects to
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        err = _error("--session", "s", "--connect", endpoint, "--port", str(port), "--duration", "2")
    assert "--port" in err and "in use" in err


def test_the_view_serves_before_any_site_runs(endpoint, zenoh_pair):
    """Foxglove can connect first: the server says who it is and advertises nothing it has not heard."""
    port = free_tcp_port()
    view = subprocess.Popen([sys.executable, "-m", "telecath.cli", "view", "--session", "empty", "--connect",
                             endpoint, "--port", str(port), "--duration", "20", "--json"], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_for_port(port, timeout_s=30)
        with foxglove_client(port) as client:
            for _ in client.messages(timeout_s=1.0):
                pass
            assert client.server_info["name"] == "telecath empty"
            assert client.channels == {}
    finally:
        view.terminate()
        out, err = view.communicate(timeout=30)
    assert view.returncode == 0, err
    assert '"logged": 0' in out
