"""One deployment per test module (``telecath deploy init`` into a temporary directory), its router
in this process, and helpers to open a session as one of its identities.

Sessions of the deployment: ``lab`` and ``lab2`` (the cross-session tests), ``rep`` (replay tests,
where no site runs). The router listens on tls/127.0.0.1:<free port>.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.conftest import SiteProcess
from transport.deployment.layout import DeploymentPlan, RouterEndpoint, config_name, init_deployment
from transport.ports import free_tcp_port
from transport.session import open_session, transport_from_file

SESSIONS = ("lab", "lab2", "rep")
CONNECT_TIMEOUT_S = 3.0  # a refused client gives up after this long (the router answers within ms)


@dataclass(frozen=True)
class Deployment:
    directory: Path
    endpoint: str
    sessions: tuple[str, ...]

    def config(self, role: str, session: str) -> Path:
        return self.directory / config_name(role, session, self.sessions)

    @property
    def router_config(self) -> Path:
        return self.directory / "router.json5"


def make_deployment(directory: Path, sessions: tuple[str, ...] = SESSIONS, port: int | None = None) -> Deployment:
    port = port or free_tcp_port()
    endpoint = f"tls/127.0.0.1:{port}"
    init_deployment(directory, DeploymentPlan(sessions, (RouterEndpoint.parse(endpoint),), bind="127.0.0.1"))
    return Deployment(directory, endpoint, sessions)


@pytest.fixture(scope="module")
def deployment(tmp_path_factory) -> Deployment:
    return make_deployment(tmp_path_factory.mktemp("deployment"))


@pytest.fixture(scope="module")
def router(deployment):
    session = open_session(transport_from_file(str(deployment.router_config)))
    yield session
    session.close()


@contextlib.contextmanager
def identity_session(config: Path, **overrides):
    """A Zenoh session opened with a role's config file (closed on exit)."""
    session = open_session(transport_from_file(str(config), connect_timeout_s=CONNECT_TIMEOUT_S, **overrides))
    try:
        yield session
    finally:
        session.close()


def secure_follower(deployment: Deployment, session: str, *flags: str, summary: Path | None = None) -> SiteProcess:
    follower = SiteProcess("follower", "--session", session, "--config", str(deployment.config("follower", session)),
                           "--headless", *flags, summary=summary)
    follower.wait_ready(timeout=60.0)
    return follower


def wait_for(predicate: Callable[[], object], timeout: float, what: str, poll_s: float = 0.02):
    """The first truthy ``predicate()`` within ``timeout`` seconds, else an AssertionError naming ``what``."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")
        time.sleep(poll_s)
