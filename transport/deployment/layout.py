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
from transport.deployment.zenoh_configs import (LINKS, TlsFiles, access_control, client_config, common_name,
                                                link_endpoint, router_common_name, router_config, to_json5)

MANIFEST = "deployment.json"
MANIFEST_VERSION = 1
DEFAULT_DAYS = 365
DEFAULT_CA_DAYS = 3650  # the CA outlives its identities, so that ``reissue`` can renew them under it
_ROUTER_ENDPOINT = re.compile(r"^(?P<scheme>tls|quic)/(?P<host>\[[0-9a-fA-F:]+\]|[^:/\[\]?]+):(?P<port>\d+)$")


@dataclass(frozen=True)
class RouterEndpoint:
    """``tls/HOST:PORT`` (or ``quic/HOST:PORT``) as given; ``host`` is what the router's certificate names."""

    endpoint: str
    host: str
    port: int
    scheme: str = "tls"

    def for_link(self, link: str) -> str:
        """The Zenoh endpoint the sites connect to over ``link``."""
        return link_endpoint(link, self.host, self.port)

    @classmethod
    def parse(cls, text: str, flag: str = "--router") -> "RouterEndpoint":
        match = _ROUTER_ENDPOINT.match(text.strip())
        if not match:
            raise UserError(f"{flag}: expected tls/HOST:PORT (e.g. tls/router.hospital-a.org:7447), got {text!r}")
        port = int(match.group("port"))
        if not 0 < port < 65536:
            raise UserError(f"{flag}: {port} is not a port number in {text!r}")
        return cls(text.strip(), match.group("host").strip("[]"), port, match.group("scheme"))


@dataclass(frozen=True)
class DeploymentPlan:
    """What ``deploy init`` makes. ``bind``: the address routers listen on (0.0.0.0: every interface)."""

    sessions: tuple[str, ...]
    routers: tuple[RouterEndpoint, ...]
    roles: tuple[str, ...] = ROLES
    days: int = DEFAULT_DAYS
    ca_days: int = DEFAULT_CA_DAYS
    bind: str = "0.0.0.0"
    extra_hosts: tuple[str, ...] = ()
    link: str = "tls"  # tls (TCP) or quic (UDP; best-effort samples as QUIC datagrams)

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
        if not self.days <= self.ca_days <= 3650:
            raise UserError(f"--ca-days: must be at least --days ({self.days}) and at most 3650, got {self.ca_days}")
        if self.link not in LINKS:
            raise UserError(f"--link: expected one of {', '.join(LINKS)}, got {self.link!r}")
        for router in self.routers:
            if router.scheme not in ("tls", self.link):
                raise UserError(f"--router: {router.endpoint} is a {router.scheme} endpoint but --link is "
                                f"{self.link}; give --link {router.scheme} or tls/{router.endpoint.split('/', 1)[1]}")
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
    link: str = "tls"  # the link protocol of every config: tls or quic (older manifests: tls)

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
    ca = certificates.create_ca(plan.sessions[0], plan.ca_days)
    certificates.write_key_pair(ca, directory / "ca.key", directory / "ca.pem")
    (directory / "certs").mkdir()
    manifest = Manifest(MANIFEST_VERSION, dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
                        list(plan.sessions), [r.for_link(plan.link) for r in plan.routers], list(plan.roles),
                        plan.days, str(installed), link=plan.link)

    def issue(cn: str, role: str, session: str | None, hosts, config: str) -> TlsFiles:
        pair = certificates.issue(ca, cn, plan.days, hosts)
        cert, key = f"certs/{cn}.pem", f"certs/{cn}.key"
        certificates.write_key_pair(pair, directory / key, directory / cert)
        manifest.identities.append(Identity(cn, role, session, cert, key, config))
        return TlsFiles(str(installed / "ca.pem"), str(installed / key), str(installed / cert))

    router_names = tuple(router_common_name(i, plan.sessions) for i in range(len(plan.routers)))
    acl = access_control(plan.sessions, plan.roles, router_names if len(plan.routers) > 1 else ())
    first = plan.routers[0].for_link(plan.link)
    transport = "UDP" if plan.link == "quic" else "TCP"
    for index, router in enumerate(plan.routers):
        name = router_config_name(index)
        files = issue(router_names[index], "router", None, (router.host, *plan.extra_hosts), name)
        config = router_config((link_endpoint(plan.link, plan.bind, router.port),), files, acl,
                               connect=(first,) if index > 0 else (), link=plan.link)
        header = [f"telecath router {index + 1} of {len(plan.routers)} for session(s) {', '.join(plan.sessions)}:",
                  f"  telecath router --config {installed / name}",
                  f"Listens on {plan.link} ({transport} port {router.port}); reached as {router.for_link(plan.link)}; "
                  "mutual TLS, access control (default deny)."]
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
                      f"Another router of the deployment: add --connect {link_endpoint(plan.link, 'HOST', 7447)} "
                      "(it overrides the endpoint)."]
            (directory / name).write_text(to_json5(client_config((first,), files, plan.link), header))
    (directory / MANIFEST).write_text(manifest.to_json())
    return manifest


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


def find_identity(manifest: Manifest, name: str) -> Identity:
    """The identity ``name`` names: a common name (``master.lab1``) or a role with one identity (``master``)."""
    by_name = [i for i in manifest.identities if i.common_name == name]
    by_role = [i for i in manifest.identities if i.role == name]
    if by_name:
        return by_name[0]
    if len(by_role) == 1:
        return by_role[0]
    known = ", ".join(i.common_name for i in manifest.identities)
    if by_role:
        raise UserError(f"ROLE: {name!r} names {len(by_role)} identities here; give one of "
                        f"{', '.join(i.common_name for i in by_role)}")
    raise UserError(f"ROLE: no identity {name!r} in this deployment (identities: {known})")


def reissue_identity(directory: Path, name: str, days: int | None = None,
                     now: dt.datetime | None = None) -> tuple[Identity, certificates.KeyPair]:
    """A new key and certificate for one identity, signed by the deployment's existing CA.

    Written over the old files (same paths, so every config stays as it is); the common name, role and
    subject alternative names are the old certificate's. ``days``: the new lifetime (default the
    deployment's), never past the CA's own expiry. Needs ``ca.key`` in ``directory``."""
    directory = Path(directory)
    manifest = Manifest.load(directory)
    identity = find_identity(manifest, name)
    ca_key = certificates.read_private_key(directory / "ca.key", "the CA key (reissue signs with it; it is "
                                           "kept offline: run this where the deployment was made)")
    ca_cert = certificates.read_certificate(directory / manifest.ca_certificate, "CA")
    if not certificates.key_matches(ca_cert, ca_key):
        raise UserError(f"{directory / 'ca.key'}: is not the private key of {directory / manifest.ca_certificate}")
    problem = certificates.validity_problem(ca_cert, now)
    if problem:
        raise UserError(f"{directory / manifest.ca_certificate}: the CA certificate {problem}; make a new "
                        "deployment (telecath deploy init)")
    lifetime = manifest.days if days is None else days
    if not 1 <= lifetime <= 3650:
        raise UserError(f"--days: must be 1-3650, got {lifetime}")
    old = certificates.read_certificate(directory / identity.certificate, identity.common_name)
    pair = certificates.issue(certificates.KeyPair(ca_key, ca_cert), identity.common_name, lifetime,
                              certificates.hosts_of(old), now=now)
    certificates.write_key_pair(pair, directory / identity.key, directory / identity.certificate)
    return identity, pair
