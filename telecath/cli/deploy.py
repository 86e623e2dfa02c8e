"""``telecath deploy init DIR`` and ``telecath deploy check DIR``: a secure two-machine deployment
(a CA, one certificate per identity, Zenoh configs with mutual TLS and access control by role).

docs/deployment.md has the trust model and the two-hospital recipe.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from telecath.core.errors import UserError
from transport.deployment.key_space import ROLES
from transport.deployment.layout import DEFAULT_CA_DAYS, DEFAULT_DAYS, DeploymentPlan, RouterEndpoint, init_deployment, reissue_identity
from transport.deployment import certificates
from transport.deployment.zenoh_configs import LINKS

PROTOCOL_DOC = Path(__file__).resolve().parents[2] / "docs" / "protocol.md"  # in a source checkout


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="deploy_command", metavar="ACTION", parser_class=type(parser))
    init = sub.add_parser("init", help="write a CA, certificates and Zenoh configs into DIR",
                          description="write a CA, one key + certificate per identity and the Zenoh configs "
                                      "(router with mutual TLS and access control; one client config per role)")
    init.add_argument("directory", metavar="DIR", help="the deployment directory to create")
    init.add_argument("--session", required=True, metavar="S[,S2...]",
                      help="session name(s) the deployment serves (identities are per session: master.S...)")
    init.add_argument("--router", action="append", required=True, metavar="tls/HOST:PORT",
                      help="the router as the sites reach it (HOST goes into its certificate; quic/HOST:PORT with "
                           "--link quic); repeat for a second router (one per hospital), which connects to the first")
    init.add_argument("--roles", default=",".join(ROLES), metavar="ROLES",
                      help=f"identities to issue per session (default {','.join(ROLES)})")
    init.add_argument("--days", type=int, default=DEFAULT_DAYS, help=f"certificate lifetime (default {DEFAULT_DAYS})")
    init.add_argument("--ca-days", type=int, default=DEFAULT_CA_DAYS,
                      help=f"the CA's lifetime, at least --days (default {DEFAULT_CA_DAYS}): identities are "
                           "renewed under it with deploy reissue until it expires")
    init.add_argument("--bind", default="0.0.0.0", metavar="ADDRESS",
                      help="address the routers listen on (default 0.0.0.0: every interface)")
    init.add_argument("--san", action="append", default=[], metavar="HOST",
                      help="another name or address the routers are reached by (repeatable)")
    init.add_argument("--install-path", metavar="PATH",
                      help="where DIR will be on the machines (e.g. /etc/telecath): the configs name files there "
                           "(default: DIR's absolute path)")
    init.add_argument("--link", choices=LINKS, default="tls",
                      help="the link protocol of every config: tls (TCP) or quic (UDP; the control streams' "
                           "samples as QUIC datagrams, no head-of-line blocking; docs/deployment.md) (default tls)")
    init.add_argument("--force", action="store_true", help="replace an existing deployment in DIR")
    init.add_argument("--json", action="store_true", help="print the manifest as one JSON line")
    check = sub.add_parser("check", help="validate a deployment directory",
                           description="validate DIR: files present, certificates chain to the CA, match their "
                                       "keys and are in date, and the ACL covers the key space")
    check.add_argument("directory", metavar="DIR")
    check.add_argument("--protocol", metavar="FILE.md",
                       help="docs/protocol.md to check the ACL's coverage against (default: the checkout's, if any)")
    check.add_argument("--json", action="store_true", help="print the findings as one JSON line")
    reissue = sub.add_parser("reissue", help="a new key and certificate for one identity, under the existing CA",
                             description="re-issue one identity's key and certificate, signed by DIR's CA (needs "
                                         "DIR/ca.key): the same common name and paths, so every config stays valid; "
                                         "for rotation (docs/deployment.md)")
    reissue.add_argument("directory", metavar="DIR")
    reissue.add_argument("identity", metavar="ROLE",
                         help="the identity: a role with one identity here (master) or a common name (master.lab1)")
    reissue.add_argument("--days", type=int, help="lifetime of the new certificate (default: the deployment's)")


def run(args: argparse.Namespace) -> int:
    if args.deploy_command == "init":
        return _init(args)
    if args.deploy_command == "check":
        return _check(args)
    if args.deploy_command == "reissue":
        return _reissue(args)
    raise UserError("deploy: give an action: init DIR ..., check DIR or reissue DIR ROLE")


def _init(args: argparse.Namespace) -> int:
    plan = DeploymentPlan(
        sessions=tuple(s.strip() for s in args.session.split(",") if s.strip()),
        routers=tuple(RouterEndpoint.parse(r) for r in args.router),
        roles=tuple(r.strip() for r in args.roles.split(",") if r.strip()),
        days=args.days, ca_days=args.ca_days, bind=args.bind, extra_hosts=tuple(args.san), link=args.link)
    directory = Path(args.directory)
    manifest = init_deployment(directory, plan, force=args.force,
                               install_path=Path(args.install_path) if args.install_path else None)
    if args.json:
        print(manifest.to_json().replace("\n", "").replace("  ", ""))
        return 0
    print(f"deployment for session(s) {', '.join(manifest.sessions)} over {manifest.link} "
          f"({', '.join(manifest.routers)}) written to {directory}:")
    for identity in manifest.identities:
        print(f"  {identity.common_name:<24} {identity.config:<22} {identity.certificate}")
    print(f"  CA: {directory / 'ca.pem'} (ca.key: keep it offline; it signs new identities)")
    print(f"check it with: telecath deploy check {directory}")
    return 0


def _check(args: argparse.Namespace) -> int:
    from transport.deployment.check import check_deployment  # start-up: zenoh only for check

    protocol_path = Path(args.protocol) if args.protocol else (PROTOCOL_DOC if PROTOCOL_DOC.is_file() else None)
    markdown = None
    if protocol_path is not None:
        try:
            markdown = protocol_path.read_text(encoding="utf-8")
        except OSError as exc:
            raise UserError(f"--protocol: {protocol_path}: cannot read ({exc.strerror or exc})") from None
    report = check_deployment(Path(args.directory), markdown)
    if protocol_path is None:
        report.warnings.append("docs/protocol.md not found (installed package): ACL checked against the built-in "
                               "key space only; give --protocol FILE")
    if args.json:
        print(json.dumps({"ok": report.ok, "errors": report.errors, "warnings": report.warnings,
                          "checked": report.checked}))
    else:
        for line in report.checked:
            print(f"ok       {line}")
        for line in report.warnings:
            print(f"warning  {line}")
        for line in report.errors:
            print(f"error    {line}", file=sys.stderr)
        print(f"{args.directory}: {'OK' if report.ok else f'{len(report.errors)} problem(s)'}"
              + (f", {len(report.warnings)} warning(s)" if report.warnings else ""))
    return 0 if report.ok else 1


def _reissue(args: argparse.Namespace) -> int:
    directory = Path(args.directory)
    identity, pair = reissue_identity(directory, args.identity, days=args.days)
    expires = pair.certificate.not_valid_after_utc
    ca = certificates.read_certificate(directory / "ca.pem", "CA")
    if expires >= ca.not_valid_after_utc:
        print(f"note: the lifetime is cut at the CA's own expiry ({expires:%Y-%m-%d}); after it, make a new "
              "deployment (telecath deploy init)")
    print(f"{identity.common_name}: new key and certificate {directory / identity.certificate} (serial "
          f"{pair.certificate.serial_number:x}, valid until {expires:%Y-%m-%d %H:%M} UTC); {identity.config} unchanged")
    print(f"copy {identity.certificate} and {identity.key} to that identity's machine and restart its process; "
          "the old certificate stays valid until it expires (there is no revocation list)")
    return 0
