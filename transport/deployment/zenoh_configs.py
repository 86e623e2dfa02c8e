"""Zenoh JSON5 configs of a deployment: routers (TLS or QUIC listener, mutual TLS, access control
with default deny) and one client config per identity (mutual TLS with its own certificate).

Pure: dicts in, text out; :mod:`transport.deployment.layout` decides the paths. The ACL is built
from :data:`transport.deployment.key_space.KEY_SPACE`:

- an identity ``<role>.<s>`` may *write* only its role's keys of session ``s``: ``put`` for its
  streams, ``declare_queryable`` + ``reply`` for its status, ``liveliness_token`` for its token
  (ingress at the router);
- every identity of ``s`` may *read* the session: declare subscribers, query, watch and query
  liveliness (ingress) and receive what it asked for (egress), including the others' subscriber
  and query declarations, without which a publisher never learns that anyone listens;
- routers of the deployment (router-to-router links) may exchange everything under ``telecath/<s>/``;
- nothing else: no subject for a certificate of another session, no rule for other keys.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

from transport.deployment.key_space import KEY_SPACE, LIVELINESS, PUBLICATION, QUERYABLE, ROLES, KeyGrant

ALL_MESSAGES = ("put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
                "liveliness_token", "liveliness_query", "declare_liveliness_subscriber")
READ_INGRESS = ("declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query")
READ_EGRESS = ("put", "reply", "liveliness_token", "declare_subscriber", "query",
               "declare_liveliness_subscriber", "liveliness_query")
WRITE_MESSAGES = {PUBLICATION: ("put",), QUERYABLE: ("declare_queryable", "reply"), LIVELINESS: ("liveliness_token",)}


def common_name(role: str, session: str) -> str:
    """The certificate common name of a role in a session: ``master.lab1``."""
    return f"{role}.{session}"


def router_common_name(index: int, sessions: tuple[str, ...]) -> str:
    """``router.lab1`` for the first router, ``router2.lab1`` for the second..."""
    return f"router{'' if index == 0 else index + 1}.{sessions[0]}"


LINKS = ("tls", "quic")
# QUIC with mixed reliability (verified with eclipse-zenoh 1.10.2): best-effort samples (the control
# streams) travel as QUIC datagrams, reliable traffic on a QUIC stream of the same connection, so a
# lost packet delays nothing behind it (docs/deployment.md, "TCP, TLS, UDP, QUIC").
QUIC_ENDPOINT_OPTIONS = "?mixed_rel=1"


def link_endpoint(link: str, host: str, port: int) -> str:
    """The Zenoh endpoint of ``host:port`` over ``link`` (``tls`` or ``quic``); IPv6 hosts bracketed."""
    host = f"[{host}]" if ":" in host and not host.startswith("[") else host
    return f"{link}/{host}:{port}" + (QUIC_ENDPOINT_OPTIONS if link == "quic" else "")


@dataclass(frozen=True)
class TlsFiles:
    """Paths as the process that reads the config will see them."""

    ca_certificate: str
    private_key: str
    certificate: str


def _rule(rule_id: str, messages, flows, key_exprs) -> dict:
    return {"id": rule_id, "messages": list(messages), "flows": list(flows), "permission": "allow",
            "key_exprs": list(key_exprs)}


def _write_rules(session: str, role: str, grants: tuple[KeyGrant, ...]) -> list[dict]:
    rules = []
    for kind, messages in WRITE_MESSAGES.items():
        exprs = [g.full_key(session) for g in grants if g.writer == role and g.kind == kind]
        if exprs:
            rules.append(_rule(f"{role}.{session} writes {kind}", messages, ["ingress"], exprs))
    return rules


def access_control(sessions: tuple[str, ...], roles: tuple[str, ...] = ROLES, router_names: tuple[str, ...] = (),
                   grants: tuple[KeyGrant, ...] = KEY_SPACE) -> dict:
    """The router's ``access_control`` section for ``sessions`` (default deny)."""
    rules, subjects, policies = [], [], []
    for session in sessions:
        session_keys = [f"telecath/{session}/**"]
        read_in = f"{session}: read (ingress)"
        read_out = f"{session}: read (egress)"
        rules += [_rule(read_in, READ_INGRESS, ["ingress"], session_keys),
                  _rule(read_out, READ_EGRESS, ["egress"], session_keys)]
        for role in roles:
            cn = common_name(role, session)
            write_rules = _write_rules(session, role, grants)
            rules += write_rules
            subjects.append({"id": cn, "cert_common_names": [cn]})
            policies.append({"id": f"policy {cn}", "subjects": [cn],
                             "rules": [read_in, read_out, *(r["id"] for r in write_rules)]})
        if router_names:
            relay = f"{session}: router relay"
            rules.append(_rule(relay, ALL_MESSAGES, ["ingress", "egress"], session_keys))
            policies.append({"id": f"policy routers {session}", "subjects": ["routers"], "rules": [relay]})
    if router_names:
        subjects.append({"id": "routers", "cert_common_names": list(router_names)})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def _tls(files: TlsFiles, listen: bool, connect: bool) -> dict:
    tls: dict[str, object] = {"root_ca_certificate": files.ca_certificate, "enable_mtls": True,
                              "verify_name_on_connect": True, "close_link_on_expiration": True}
    if listen:
        tls |= {"listen_private_key": files.private_key, "listen_certificate": files.certificate}
    if connect:
        tls |= {"connect_private_key": files.private_key, "connect_certificate": files.certificate}
    return tls


def router_config(listen: tuple[str, ...], files: TlsFiles, acl: dict, connect: tuple[str, ...] = (),
                  link: str = "tls") -> dict:
    """A router that listens on ``listen`` (``link`` endpoints), requires a client certificate from the
    deployment's CA, and (router-to-router) connects to ``connect`` with its own certificate."""
    return {
        "mode": "router",
        "listen": {"endpoints": list(listen)},
        "connect": {"endpoints": list(connect)},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"link": {"protocols": [link], "tls": _tls(files, listen=True, connect=bool(connect))}},
        "access_control": acl,
    }


def client_config(connect: tuple[str, ...], files: TlsFiles, link: str = "tls") -> dict:
    """A client of the router(s) in ``connect``, mutual TLS with one identity over ``link``; it listens
    on nothing."""
    return {
        "mode": "client",
        "connect": {"endpoints": list(connect)},
        "listen": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"link": {"protocols": [link], "tls": _tls(files, listen=False, connect=True)}},
    }


def to_json5(config: dict, header: list[str]) -> str:
    """JSON (which is JSON5) with a ``//`` comment header."""
    lines = [f"// {line}" if line else "//" for line in header]
    return "\n".join(lines) + "\n" + json.dumps(config, indent=2) + "\n"
