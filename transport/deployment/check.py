"""``telecath deploy check DIR``: is a deployment directory complete, consistent and in date?

Findings, not exceptions: every problem is reported at once, each naming its file.
- every file of the manifest is present; private keys are not readable by group or others;
- every certificate chains to the deployment's CA, is valid now and matches its key
  (a warning when it expires within 30 days);
- every config names the files of its own identity and connects to / listens on the manifest's
  link only (tls, or quic);
- each router's access control grants exactly its key-space rows to each site identity, nothing
  to observers but reading, and covers every row of the key-space table of docs/protocol.md.
"""

from __future__ import annotations

import datetime as dt
import json
import stat
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from telecath.core.errors import UserError
from transport.deployment import certificates
from transport.deployment.key_space import KEY_SPACE, ROLES, grants_of, parse_protocol_table, uncovered
from transport.deployment.layout import MANIFEST, Identity, Manifest
from transport.deployment.tls_files import EXPIRY_WARNING_DAYS, TlsSettings
from transport.deployment.zenoh_configs import LINKS, WRITE_MESSAGES, common_name


@dataclass
class Report:
    errors: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    checked: list[str] = field(default_factory=list)  # what was verified, one line each

    @property
    def ok(self) -> bool:
        return not self.errors


def check_deployment(directory: Path, protocol_markdown: str | None = None,
                     now: dt.datetime | None = None) -> Report:
    """All findings for ``directory``; ``protocol_markdown``: docs/protocol.md's text, if at hand."""
    directory = Path(directory)
    report = Report()
    manifest = Manifest.load(directory)
    if manifest.link not in LINKS:
        report.errors.append(f"{directory / MANIFEST}: link {manifest.link!r} is not one of {', '.join(LINKS)}")
    ca = _load_ca(directory / manifest.ca_certificate, report, now)
    for identity in manifest.identities:
        _check_identity(directory, manifest, identity, ca, report, now)
    routers = [i for i in manifest.identities if i.role == "router"]
    for router in routers:
        acl = _access_control(directory / router.config, report)
        if acl is not None:
            _check_acl(acl, manifest, router, report)
    rows = parse_protocol_table(protocol_markdown) if protocol_markdown else []
    if protocol_markdown is not None and not rows:
        report.errors.append("docs/protocol.md: no key-space rows found (telecath/<s>/... table)")
    missing = uncovered(rows)
    for row in missing:
        report.errors.append(f"access control: docs/protocol.md's telecath/<s>/{row.key} ({row.kind} by "
                             f"{row.publisher}) has no grant in the key-space table (transport/deployment/key_space.py)")
    if rows and not missing:
        report.checked.append(f"the ACL covers all {len(rows)} key-space rows of docs/protocol.md")
    return report


def _load_ca(path: Path, report: Report, now):
    try:
        ca = certificates.read_certificate(path, "CA")
    except UserError as exc:
        report.errors.append(str(exc))
        return None
    problem = certificates.validity_problem(ca, now)
    if problem:
        report.errors.append(f"{path}: the CA certificate {problem}")
    else:
        _warn_expiry(ca, path, report, now)
    return ca


def _warn_expiry(cert, path: Path, report: Report, now) -> None:
    days = certificates.days_left(cert, now)
    if days < EXPIRY_WARNING_DAYS:
        report.warnings.append(f"{path}: expires in {days:.0f} days ({cert.not_valid_after_utc:%Y-%m-%d}); "
                               "make a new deployment (docs/deployment.md, rotation)")


def _check_identity(directory: Path, manifest: Manifest, identity: Identity, ca, report: Report, now) -> None:
    cert_path, key_path = directory / identity.certificate, directory / identity.key
    try:
        cert = certificates.read_certificate(cert_path, identity.common_name)
        key = certificates.read_private_key(key_path, identity.common_name)
    except UserError as exc:
        report.errors.append(str(exc))
        return
    mode = stat.S_IMODE(key_path.stat().st_mode)
    if mode & 0o077:
        report.errors.append(f"{key_path}: private key readable by group or others (mode {mode:04o}; chmod 600)")
    if certificates.common_name_of(cert) != identity.common_name:
        report.errors.append(f"{cert_path}: common name {certificates.common_name_of(cert)!r}, the manifest says "
                             f"{identity.common_name!r}")
    problem = certificates.chain_problem(cert, ca) if ca is not None else None
    if problem:
        report.errors.append(f"{cert_path}: does not chain to {directory / manifest.ca_certificate}: {problem}")
    problem = certificates.validity_problem(cert, now)
    if problem:
        report.errors.append(f"{cert_path}: {problem}")
    else:
        _warn_expiry(cert, cert_path, report, now)
    if not certificates.key_matches(cert, key):
        report.errors.append(f"{key_path}: is not the private key of {cert_path}")
    _check_config(directory, manifest, identity, report)
    report.checked.append(f"{identity.common_name}: certificate, key and {identity.config}")


def _check_config(directory: Path, manifest: Manifest, identity: Identity, report: Report) -> None:
    path = directory / identity.config
    try:
        conf = zenoh.Config.from_file(str(path))
    except (zenoh.ZError, OSError) as exc:
        report.errors.append(f"{path}: not a valid Zenoh config ({str(exc).splitlines()[0] if str(exc) else exc})")
        return
    tls = TlsSettings.from_json(conf.get_json("transport/link/tls"))
    installed = Path(manifest.install_path)
    expected = {"root_ca_certificate": installed / manifest.ca_certificate,
                "certificate": installed / identity.certificate, "private_key": installed / identity.key}
    if identity.role == "router":
        given = {"certificate": tls.listen_certificate, "private_key": tls.listen_private_key}
    else:
        given = {"certificate": tls.connect_certificate, "private_key": tls.connect_private_key}
    given["root_ca_certificate"] = tls.root_ca_certificate
    for name, want in expected.items():
        if given[name] != str(want):
            report.errors.append(f"{path}: {name} is {given[name]!r}, expected {str(want)!r}")
    if not tls.enable_mtls:
        report.errors.append(f"{path}: enable_mtls is not true")
    endpoint_key = "listen/endpoints" if identity.role == "router" else "connect/endpoints"
    endpoints = json.loads(conf.get_json(endpoint_key))
    link = manifest.link
    other = [ep for ep in (endpoints if isinstance(endpoints, list) else []) if not str(ep).startswith(f"{link}/")]
    if other or not endpoints:
        report.errors.append(f"{path}: {endpoint_key} should be {link} endpoints only (the manifest's link), "
                             f"got {endpoints}")
    if json.loads(conf.get_json("transport/link/protocols") or "null") != [link]:
        report.errors.append(f"{path}: transport.link.protocols should be [\"{link}\"] (the manifest's link; "
                             "no plain tcp or udp link)")


def _access_control(path: Path, report: Report) -> dict | None:
    try:
        acl = json.loads(zenoh.Config.from_file(str(path)).get_json("access_control"))
    except (zenoh.ZError, OSError) as exc:
        report.errors.append(f"{path}: not a valid Zenoh config ({exc})")
        return None
    if not acl.get("enabled") or acl.get("default_permission") != "deny":
        report.errors.append(f"{path}: access_control must be enabled with default_permission deny")
        return None
    return acl


def granted_writes(acl: dict, cn: str) -> set[tuple[str, str]]:
    """(message, key expression) pairs the ACL allows ``cn`` to send into the router (ingress), other
    than the read-side messages."""
    subjects = {s["id"] for s in acl.get("subjects") or [] if cn in (s.get("cert_common_names") or [])}
    rule_ids = {r for p in acl.get("policies") or [] if subjects & set(p.get("subjects") or []) for r in p["rules"]}
    writes = set()
    write_messages = {m for messages in WRITE_MESSAGES.values() for m in messages} | {"delete"}
    for rule in acl.get("rules") or []:
        if rule["id"] in rule_ids and rule.get("permission") == "allow" and "ingress" in rule.get("flows", ["ingress"]):
            writes |= {(m, k) for m in rule["messages"] if m in write_messages for k in rule["key_exprs"]}
    return writes


def _check_acl(acl: dict, manifest: Manifest, router: Identity, report: Report) -> None:
    path = router.config
    for session in manifest.sessions:
        for role in ROLES:
            cn = common_name(role, session)
            want = {(m, g.full_key(session)) for g in grants_of(role) for m in WRITE_MESSAGES[g.kind]}
            have = granted_writes(acl, cn)
            if role not in manifest.roles:
                want = set()
            for message, key in sorted(want - have):
                report.errors.append(f"{path}: {cn} may not {message} on {key} (its role's key space)")
            for message, key in sorted(have - want):
                report.errors.append(f"{path}: {cn} may {message} on {key}, which is not its role's")
    report.checked.append(f"{path}: access control grants each identity its role's {len(KEY_SPACE)} key-space "
                          "rows and nothing else to write")
