"""Shared fixtures: Zenoh sessions on explicit loopback endpoints, site processes."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import msgspec
import pytest

from telecath.core.status import decode_status
from transport.ports import free_tcp_port
from transport.session import TransportConfig, open_session

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def endpoint() -> str:
    return f"tcp/127.0.0.1:{free_tcp_port()}"


@pytest.fixture
def zenoh_pair(endpoint):
    """Two peer sessions: ``a`` listens on a free loopback port, ``b`` connects to it."""
    a = open_session(TransportConfig(listen=(endpoint,)))
    b = open_session(TransportConfig(connect=(endpoint,)))
    yield a, b
    b.close()
    a.close()


def run_cli(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    """Run ``telecath ARGS`` as a separate process, as a user would."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.run([sys.executable, "-m", "telecath.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=REPO, env=env)


def last_json_line(stdout: str) -> dict:
    lines = [line for line in stdout.strip().splitlines() if line.strip()]
    assert lines, "no stdout"
    return json.loads(lines[-1])


class SiteProcess:
    """A ``telecath master|follower --events`` child; waits for its 'ready' event."""

    def __init__(self, site: str, *args: str, summary: Path | None = None):
        argv = [sys.executable, "-m", "telecath.cli", site, "--events", *args]
        if summary is not None:
            argv += ["--summary", str(summary)]
        self.summary_path = summary
        self.proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO,
                                     env=dict(os.environ, PYTHONUNBUFFERED="1"))
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self):
        for line in self.proc.stdout:
            if '"ready"' in line:
                self._ready.set()
        self._ready.set()

    def wait_ready(self, timeout: float = 20.0) -> None:
        assert self._ready.wait(timeout), "site did not become ready"
        assert self.proc.poll() is None, f"site exited: {self.proc.stderr.read()}"

    def stop(self) -> dict | None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            self.proc.wait(timeout=15)
        self._thread.join(timeout=5)
        if self.summary_path is not None and self.summary_path.exists():
            return json.loads(self.summary_path.read_text())
        return None

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)


# A short path scenario (R 0 -> 90 -> 0 at T 10 mm, B 25 deg) for the path experiment tests.
SHORT_SCENARIO = """
name = "short"
kind = "path"
repeat = 1
lead_in_s = 0.5
[mocap]
noise_cm = 0.03
[[setup]]
to = [10, 0, 25]
[[cycle]]
to = [10, 90, 25]
[[cycle]]
to = [10, 0, 25]
[[teardown]]
to = [0, 0, 0]
"""


@pytest.fixture
def short_scenario(tmp_path):
    path = tmp_path / "short.toml"
    path.write_text(SHORT_SCENARIO)
    return path


def site_status(z, session: str, site: str):
    """One site's status over Zenoh session ``z``, typed (``telecath.core.status``), or None."""
    for reply in z.get(f"telecath/{session}/{site}/status", timeout=2.0):
        if reply.ok is not None:
            try:
                return decode_status(reply.ok.payload.to_bytes())
            except msgspec.ValidationError:
                return None
    return None
