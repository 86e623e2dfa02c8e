"""Two hosts on one machine: two network namespaces joined by a veth pair (needs root; skipped with
the reason otherwise). Hospital A runs the router and the follower, hospital B the master; they
talk over TLS with a generated deployment, and the master engages and the follower tracks. Then
one router per hospital, TLS between the routers, each site a client of its own hospital's router.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from tests.conftest import REPO, last_json_line
from transport.deployment.layout import DeploymentPlan, RouterEndpoint, init_deployment

PORT = 7447  # each namespace has its own port space
TRACKING_RMS_BOUND = 2.0  # mm / deg per DOF over the engaged ticks (loopback demos: about 0.2)


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20, check=check)


@pytest.fixture
def hospitals():
    """Namespaces A and B, ``A`` at 10.201.N.1 and ``B`` at 10.201.N.2 on a veth pair."""
    if os.geteuid() != 0:
        pytest.skip("network namespaces and veth pairs need root")
    if shutil.which("ip") is None:
        pytest.skip("the ip tool (iproute2) is not installed")
    tag = os.getpid() % 100000
    ns = (f"tcat{tag}a", f"tcat{tag}b")
    subnet = f"10.201.{tag % 250}"
    made = _ip("netns", "add", ns[0], check=False)
    if made.returncode != 0:
        pytest.skip(f"cannot create a network namespace here: {made.stderr.strip()}")
    try:
        _ip("netns", "add", ns[1])
        _ip("link", "add", f"tca{tag}", "type", "veth", "peer", "name", f"tcb{tag}")
        for name, link, host in ((ns[0], f"tca{tag}", 1), (ns[1], f"tcb{tag}", 2)):
            _ip("link", "set", link, "netns", name)
            _ip("-n", name, "addr", "add", f"{subnet}.{host}/24", "dev", link)
            _ip("-n", name, "link", "set", link, "up")
            _ip("-n", name, "link", "set", "lo", "up")
        yield {"A": (ns[0], f"{subnet}.1"), "B": (ns[1], f"{subnet}.2")}
    finally:
        for name in ns:
            _ip("netns", "del", name, check=False)  # takes its end of the veth pair with it


class NsProcess:
    """``telecath ARGS`` inside network namespace ``ns``; ready once ``ready_text`` appears on its output."""

    def __init__(self, ns: str, *args: str, ready_text: str):
        self.proc = subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, "-m", "telecath.cli", *args],
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO,
                                     env=dict(os.environ, PYTHONUNBUFFERED="1"))
        self.lines: list[str] = []
        self._ready = threading.Event()
        self._text = ready_text
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line)
            if self._text in line:
                self._ready.set()
        self._ready.set()

    def wait_ready(self, timeout: float = 60.0) -> None:
        assert self._ready.wait(timeout) and self.proc.poll() is None, "".join(self.lines)

    def wait(self, timeout: float) -> int:
        code = self.proc.wait(timeout)
        self._thread.join(timeout=5)
        return code

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        self._thread.join(timeout=5)


def _engage_across(directory: Path, hospitals: dict, tmp_path: Path, master_connect: list[str],
                   second_router: bool) -> tuple[dict, dict]:
    (ns_a, _), (ns_b, _) = hospitals["A"], hospitals["B"]
    started: list[NsProcess] = []
    try:
        routers = [(ns_a, directory / "router.json5")] + ([(ns_b, directory / "router2.json5")] if second_router else [])
        for ns, config in routers:
            extra = ["--connect-timeout", "0"] if config.name == "router2.json5" else []  # retry until the first is up
            started.append(NsProcess(ns, "router", "--config", str(config), *extra, ready_text="listening on"))
            started[-1].wait_ready()
        follower = NsProcess(ns_a, "follower", "--events", "--session", "lab", "--headless",
                             "--config", str(directory / "follower.json5"), "--summary", str(tmp_path / "f.json"),
                             ready_text='"ready"')
        started.append(follower)
        follower.wait_ready()
        master = NsProcess(ns_b, "master", "--session", "lab", "--duration", "4", "--json",
                           "--config", str(directory / "master.json5"), *master_connect, ready_text="{")
        started.append(master)
        assert master.wait(timeout=120) == 0, "".join(master.lines)
        follower.stop()
        return last_json_line("".join(master.lines)), json.loads((tmp_path / "f.json").read_text())
    finally:
        for process in reversed(started):
            process.stop()


def test_master_in_one_namespace_engages_the_follower_in_the_other_over_tls(hospitals, tmp_path):
    _, address_a = hospitals["A"]
    directory = tmp_path / "dep"
    init_deployment(directory, DeploymentPlan(("lab",), (RouterEndpoint.parse(f"tls/{address_a}:{PORT}"),)))
    master, follower = _engage_across(directory, hospitals, tmp_path, [], second_router=False)
    assert [e for e in master["engage_events"] if e["event"] == "engage"], master["engage_events"]
    assert master["link"]["follower/feedback"]["received"] > 1000
    assert follower["accepted"] > 1000
    assert all(v < TRACKING_RMS_BOUND for v in follower["tracking_error_rms"].values()), follower["tracking_error_rms"]


def test_one_router_per_hospital_with_tls_between_the_routers(hospitals, tmp_path):
    (_, address_a), (_, address_b) = hospitals["A"], hospitals["B"]
    directory = tmp_path / "dep"
    init_deployment(directory, DeploymentPlan(("lab",), (RouterEndpoint.parse(f"tls/{address_a}:{PORT}"),
                                                         RouterEndpoint.parse(f"tls/{address_b}:{PORT}"))))
    # The master is a client of hospital B's router (router2), the follower of hospital A's.
    master, follower = _engage_across(directory, hospitals, tmp_path, ["--connect", f"tls/{address_b}:{PORT}"],
                                      second_router=True)
    assert [e for e in master["engage_events"] if e["event"] == "engage"], master["engage_events"]
    assert follower["accepted"] > 1000
    assert all(v < TRACKING_RMS_BOUND for v in follower["tracking_error_rms"].values())
