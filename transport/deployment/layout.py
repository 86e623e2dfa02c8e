"""``telecath deploy init``: what a deployment directory holds and writing it.

::

    DIR/deployment.json      the manifest: sessions, routers, identities, files (read by deploy check)
    DIR/ca.pem, DIR/ca.key   the CA (keep ca.key offline once the deployment is made)
    DIR/certs/<cn>.pem|.key  one certificate + key per identity (cn: master.lab1, router.lab1...)
    DIR/router.json5         the router (router2.json5... for more routers, each connecting to the first)
    DIR/<role>.json5         a client config per role (<role>.<session>.json5 with several sessions)

Private keys are written 0600. Paths inside the configs are absolute, as the processes will see
them: DIR's own absolute path, or ``install_path`` when DIR is copied elsewhere (/etc/telecath).
"""

from __future__ import annotations

import datetime as dt
import json
import re
import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path

from telecath.core import keys
from telecath.core.errors import UserError
from transport.deployment import certificates
from transport.deployment.key_space import ROLES
from transport.deployment.zenoh_configs import (TlsFiles, access_control, client_config, common_name,
                                                router_common_name, router_config, to_json5)

MANIFEST = "deployment.json"
MANIFEST_VERSION = 1
DEFAULT_DAYS = 365
_TLS_ENDPOINT = re.compile(r"^tls/(?P<host>\[[0-9a-fA-F:]+\]|[^:/\[\]]+):(?P<port>\d+)$")


@dataclass(frozen=True)
class RouterEndpoint:
    """``tls/HOST:PORT`` as given; ``host`` is what the router's certificate names."""

    endpoint: str
    host: str
    port: int

    @classmethod
    def parse(cls, text: str, flag: str = "--router") -> "RouterEndpoint":
        match = _TLS_ENDPOINT.match(text.strip())
        if not match:
            raise UserError(f"{flag}: expected tls/HOST:PORT (e.g. tls/router.hospital-a.org:7447), got {text!r}")
        port = int(match.group("port"))
        if not 0 < port < 65536:
            raise UserError(f"{flag}: {port} is not a TCP port in {text!r}")
        return cls(text.strip(), match.group("host").strip("[]"), port)


@dataclass(frozen=True)
class DeploymentPlan:
    """What ``deploy init`` makes. ``bind``: the address routers listen on (0.0.0.0: every interface)."""

    sessions: tuple[str, ...]
    routers: tuple[RouterEndpoint, ...]
    roles: tuple[str, ...] = ROLES
    days: int = DEFAULT_DAYS
    bind: str = "0.0.0.0"
    extra_hosts: tuple[str, ...] = ()

    def validate(self) -> "DeploymentPlan":
        if not self.sessions:
            raise UserError("--session: give at least one session name")
        for session in self.sessions:
            keys.check_session_name(session)
        if len(set(self.sessions)) != len(self.sessions):
            raise UserError(f"--session: a session is named twice in {','.join(self.sessions)}")
        if not self.routers:
            raise UserError("--router: give the router's endpoint as the sites will reach it, e.g. tls/HOST:7447")
        unknown = [r for r in self.roles if r not in ROLES]
        if unknown or not self.roles:
            raise UserError(f"--roles: expected a comma-separated subset of {','.join(ROLES)}, got "
                            f"{','.join(self.roles) or 'nothing'}")
        if not 1 <= self.days <= 3650:
            raise UserError(f"--days: must be 1-3650, got {self.days}")
        return self


@dataclass
class Identity:
    """One certificate of the manifest; paths relative to the deployment directory."""

    common_name: str
    role: str
    session: str | None
    certificate: str
    key: str
    config: str


@dataclass
class Manifest:
    version: int
    created: str
    sessions: list[str]
    routers: list[str]
    roles: list[str]
    days: int
    install_path: str
    ca_certificate: str = "ca.pem"
    identities: list[Identity] = field(default_factory=list)

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2) + "\n"

    @classmethod
    def load(cls, directory: Path) -> "Manifest":
        path = directory / MANIFEST
        try:
            data = json.loads(path.read_text())
        except FileNotFoundError:
            raise UserError(f"{path}: not found (is {directory} a directory made by telecath deploy init?)") from None
        except (OSError, ValueError) as exc:
            raise UserError(f"{path}: cannot read it as JSON ({exc})") from None
        try:
            identities = [Identity(**item) for item in data.pop("identities")]
            return cls(**data, identities=identities)
        except (KeyError, TypeError) as exc:
            raise UserError(f"{path}: not a telecath deployment manifest ({exc})") from None


def config_name(role: str, session: str, sessions: tuple[str, ...]) -> str:
    return f"{role}.json5" if len(sessions) == 1 else f"{role}.{session}.json5"


def router_config_name(index: int) -> str:
    return "router.json5" if index == 0 else f"router{index + 1}.json5"


def init_deployment(directory: Path, plan: DeploymentPlan, force: bool = False,
                    install_path: Path | None = None) -> Manifest:
    """Write a fresh deployment into ``directory`` (refused if it exists, unless ``force``)."""
    plan.validate()
    directory = Path(directory)
    _prepare_directory(directory, force)
    installed = Path(install_path) if install_path is not None else directory.resolve()
    ca = certificates.create_ca(plan.sessions[0], plan.days)
    certificates.write_key_pair(ca, directory / "ca.key", directory / "ca.pem")
    (directory / "certs").mkdir()
    manifest = Manifest(MANIFEST_VERSION, dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
                        list(plan.sessions), [r.endpoint for r in plan.routers], list(plan.roles), plan.days,
                        str(installed))

    def issue(cn: str, role: str, session: str | None, hosts, config: str) -> TlsFiles:
        pair = certificates.issue(ca, cn, plan.days, hosts)
        cert, key = f"certs/{cn}.pem", f"certs/{cn}.key"
        certificates.write_key_pair(pair, directory / key, directory / cert)
        manifest.identities.append(Identity(cn, role, session, cert, key, config))
        return TlsFiles(str(installed / "ca.pem"), str(installed / key), str(installed / cert))

    router_names = tuple(router_common_name(i, plan.sessions) for i in range(len(plan.routers)))
    acl = access_control(plan.sessions, plan.roles, router_names if len(plan.routers) > 1 else ())
    first = plan.routers[0].endpoint
    for index, router in enumerate(plan.routers):
        name = router_config_name(index)
        files = issue(router_names[index], "router", None, (router.host, *plan.extra_hosts), name)
        config = router_config((f"tls/{_bind(plan.bind)}:{router.port}",), files, acl,
                               connect=(first,) if index > 0 else ())
        header = [f"telecath router {index + 1} of {len(plan.routers)} for session(s) {', '.join(plan.sessions)}:",
                  f"  telecath router --config {installed / name}",
                  f"Listens on tls port {router.port}; reached as {router.endpoint}; mutual TLS, access control "
                  "(default deny)."]
        if index > 0:
            header.append(f"Connects to the first router ({first}) with its own certificate.")
        (directory / name).write_text(to_json5(config, header))
    for session in plan.sessions:
        for role in plan.roles:
            name = config_name(role, session, plan.sessions)
            cn = common_name(role, session)
            files = issue(cn, role, session, (), name)
            command = {"observer": "dashboard|record|replay"}.get(role, role)
            header = [f"telecath identity {cn}: client of the router {first}, mutual TLS.",
                      f"  telecath {command} --session {session} --config {installed / name}",
                      "Another router of the deployment: add --connect tls/HOST:PORT (it overrides the endpoint)."]
            (directory / name).write_text(to_json5(client_config((first,), files), header))
    (directory / MANIFEST).write_text(manifest.to_json())
    return manifest


def _bind(address: str) -> str:
    return f"[{address}]" if ":" in address and not address.startswith("[") else address


def _prepare_directory(directory: Path, force: bool) -> None:
    if directory.exists() and not directory.is_dir():
        raise UserError(f"{directory}: exists and is not a directory")
    if directory.exists() and any(directory.iterdir()):
        if not force:
            raise UserError(f"{directory}: exists and is not empty (use --force to replace the deployment in it)")
        if not (directory / MANIFEST).is_file():
            raise UserError(f"{directory}: --force replaces only a directory made by deploy init "
                            f"(no {MANIFEST} in it)")
        shutil.rmtree(directory)
    directory.mkdir(parents=True, exist_ok=True)
