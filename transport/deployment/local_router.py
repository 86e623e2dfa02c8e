"""A deployment's router run inside this process (``telecath demo --secure``, tests, benchmarks),
with a log of the certificate identities that opened links to it.

Routing runs on Zenoh's own threads; this process only keeps the session open. The identities
come from Zenoh's link events (``auth_identifier``: the peer certificate's common name).
"""

from __future__ import annotations

import threading
from pathlib import Path

from transport.session import open_session, transport_from_file


class LocalRouter:
    """``router.json5`` of a deployment, opened here; :attr:`identities` counts links per identity."""

    def __init__(self, config: Path):
        self.session = open_session(transport_from_file(str(config)))
        self.identities: dict[str, int] = {}  # common name ("" without a certificate) -> links opened
        self._lock = threading.Lock()
        self._listener = self.session.info.declare_link_events_listener(self._on_link_event)

    def _on_link_event(self, event) -> None:
        if "put" not in str(event.kind).lower():  # a link closing
            return
        name = event.link.auth_identifier or ""
        with self._lock:
            self.identities[name] = self.identities.get(name, 0) + 1

    def connected(self) -> dict[str, int]:
        with self._lock:
            return dict(sorted(self.identities.items()))

    def close(self) -> None:
        try:
            self._listener.undeclare()
        finally:
            self.session.close()


class SecureLoopback:
    """A fresh one-session deployment in ``directory`` with its router on tls/127.0.0.1:``port`` run
    here: what ``telecath demo --secure`` runs its sites through (a context manager)."""

    def __init__(self, directory: Path, session: str, port: int):
        from transport.deployment.layout import DeploymentPlan, RouterEndpoint, init_deployment

        self.directory = Path(directory)
        self.session = session
        self.endpoint = f"tls/127.0.0.1:{port}"
        init_deployment(self.directory, DeploymentPlan((session,), (RouterEndpoint.parse(self.endpoint),),
                                                       bind="127.0.0.1"), force=True)
        self.router = LocalRouter(self.directory / "router.json5")

    def config(self, role: str) -> Path:
        return self.directory / f"{role}.json5"

    def site_links(self) -> dict[str, list[str]]:
        """Each site's link flags: its identity's config (client of the router)."""
        return {site: ["--config", str(self.config(site))] for site in ("master", "follower")}

    def observer_transport(self):
        return transport_from_file(str(self.config("observer")))

    def __enter__(self) -> "SecureLoopback":
        return self

    def __exit__(self, *exc) -> None:
        self.router.close()
