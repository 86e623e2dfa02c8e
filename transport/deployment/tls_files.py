"""The TLS files a Zenoh config names, checked before ``zenoh.open`` so a mistake is one line that
names the file and the problem; and, after a failed open, what the TLS handshake itself says.

Zenoh reports a refused or impossible connection as "Unable to connect ... Timeout!" whatever
the cause; :func:`diagnose_tls_endpoint` repeats the handshake with Python's ``ssl`` and the same
files to tell "nothing listens there" from "the router refused our certificate".
"""

from __future__ import annotations

import datetime as dt
import json
import socket
import ssl
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509

from telecath.core.errors import UserError
from transport.deployment import certificates

EXPIRY_WARNING_DAYS = 30


@dataclass(frozen=True)
class TlsSettings:
    """``transport.link.tls`` of a Zenoh config (paths as given; None when unset)."""

    root_ca_certificate: str | None = None
    listen_private_key: str | None = None
    listen_certificate: str | None = None
    connect_private_key: str | None = None
    connect_certificate: str | None = None
    enable_mtls: bool = False
    verify_name_on_connect: bool = True

    @classmethod
    def from_json(cls, text: str | None) -> "TlsSettings":
        data = json.loads(text) if text else None
        if not isinstance(data, dict):
            return cls()
        return cls(**{name: data.get(name) for name in ("root_ca_certificate", "listen_private_key",
                                                       "listen_certificate", "connect_private_key",
                                                       "connect_certificate")},
                   enable_mtls=bool(data.get("enable_mtls")),
                   verify_name_on_connect=data.get("verify_name_on_connect") is not False)

    def is_empty(self) -> bool:
        return not any((self.root_ca_certificate, self.listen_private_key, self.listen_certificate,
                        self.connect_private_key, self.connect_certificate))


def read_ca_certificates(path: str, what: str) -> list[x509.Certificate]:
    data = certificates.read_file(Path(path), what)
    try:
        return x509.load_pem_x509_certificates(data)
    except ValueError:
        raise UserError(f"{what}: {path}: not a PEM certificate") from None


def check_key_pair(cert_path: str | None, key_path: str | None, cas: list[x509.Certificate] | None, what: str,
                   now: dt.datetime | None = None) -> x509.Certificate | None:
    """The certificate at ``cert_path`` after checking it chains to one of ``cas``, is valid now and
    matches the key at ``key_path``; a one-line UserError naming the file otherwise."""
    if not cert_path and not key_path:
        return None
    if not cert_path or not key_path:
        given, missing = ("certificate", "private_key") if cert_path else ("private_key", "certificate")
        raise UserError(f"{what}: a {given} is set but no {missing}")
    cert = certificates.read_certificate(Path(cert_path), what)
    key = certificates.read_private_key(Path(key_path), what)
    if cas:
        problems = [certificates.chain_problem(cert, ca) for ca in cas]
        if all(problems):
            raise UserError(f"{what}: {cert_path}: does not chain to the root CA certificate: {problems[0]}")
    problem = certificates.validity_problem(cert, now)
    if problem:
        raise UserError(f"{what}: {cert_path}: {problem}")
    if not certificates.key_matches(cert, key):
        raise UserError(f"{what}: {key_path}: is not the private key of {cert_path}")
    return cert


def preflight(tls: TlsSettings, source: str, now: dt.datetime | None = None) -> None:
    """Check every file ``tls`` names (``source``: where the settings came from, for the message)."""
    if tls.is_empty():
        return
    cas = None
    if tls.root_ca_certificate:
        cas = read_ca_certificates(tls.root_ca_certificate, f"{source}: root_ca_certificate")
        for ca in cas:
            problem = certificates.validity_problem(ca, now)
            if problem:
                raise UserError(f"{source}: root_ca_certificate {tls.root_ca_certificate}: {problem}")
    check_key_pair(tls.listen_certificate, tls.listen_private_key, cas, f"{source}: listen_certificate", now)
    check_key_pair(tls.connect_certificate, tls.connect_private_key, cas, f"{source}: connect_certificate", now)


# ----------------------------------------------------------------------------- after a failed open

def _host_port(endpoint: str) -> tuple[str, int] | None:
    if not endpoint.startswith("tls/"):
        return None
    address = endpoint[4:].split("#", 1)[0]
    host, _, port = address.rpartition(":")
    try:
        return host.strip("[]"), int(port)
    except ValueError:
        return None


def diagnose_tls_endpoint(endpoint: str, tls: TlsSettings, timeout_s: float = 2.0) -> str | None:
    """Why a TLS session to ``endpoint`` cannot be set up, in a few words, or None if it can
    (a handshake with the same files that the other side accepted)."""
    host_port = _host_port(endpoint)
    if host_port is None:
        return None
    host, port = host_port
    try:
        raw = socket.create_connection((host, port), timeout=timeout_s)
    except socket.gaierror:
        return f"cannot resolve {host!r}"
    except ConnectionRefusedError:
        return f"nothing listens on {host}:{port} (is the router running?)"
    except TimeoutError:
        return f"no answer from {host}:{port} within {timeout_s:g} s (router down or a firewall)"
    except OSError as exc:
        return f"cannot reach {host}:{port}: {exc.strerror or exc}"
    context = ssl.create_default_context(ssl.Purpose.SERVER_AUTH, cafile=tls.root_ca_certificate)
    context.check_hostname = tls.verify_name_on_connect
    if tls.connect_certificate and tls.connect_private_key:
        context.load_cert_chain(tls.connect_certificate, tls.connect_private_key)
    try:
        with context.wrap_socket(raw, server_hostname=host) as conn:
            conn.settimeout(min(timeout_s, 0.5))
            try:
                conn.recv(1)  # TLS 1.3: a refused client certificate arrives as an alert after the handshake
            except TimeoutError:
                return None
            except ssl.SSLError as exc:
                return f"the router refused our certificate ({_ssl_reason(exc)})"
            return None
    except ssl.SSLCertVerificationError as exc:
        return f"the router's certificate is not trusted: {exc.verify_message}"
    except ssl.SSLError as exc:
        return f"TLS handshake refused ({_ssl_reason(exc)})"
    except (ConnectionResetError, BrokenPipeError):
        return "the router closed the connection during the TLS handshake (our certificate refused?)"
    except OSError as exc:
        return f"TLS handshake failed: {exc.strerror or exc}"
    finally:
        raw.close()


def _ssl_reason(exc: ssl.SSLError) -> str:
    return (exc.reason or str(exc)).replace("_", " ").lower()


def connect_identity(tls: TlsSettings) -> str | None:
    """The common name of the certificate a client presents (``master.lab1``), None without one."""
    if not tls.connect_certificate:
        return None
    return certificates.common_name_of(certificates.read_certificate(Path(tls.connect_certificate),
                                                                     "connect_certificate"))


def config_identity(config_file: str) -> str | None:
    """:func:`connect_identity` of a Zenoh config file."""
    import zenoh

    try:
        text = zenoh.Config.from_file(config_file).get_json("transport/link/tls")
    except (zenoh.ZError, OSError):
        return None  # open_session reports the file's own problem
    return connect_identity(TlsSettings.from_json(text))
