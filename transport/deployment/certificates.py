"""A deployment's certificate authority and one key + certificate per identity (ECDSA P-256).

Made with the ``cryptography`` package. Certificates carry both the server and the client
extended key usage: a router presents its certificate when it listens, and when it connects
to another router; a site presents its own to the router (mutual TLS). Zenoh's access control
matches the *common name* of the peer's certificate (``master.lab1``...).
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from telecath.core.errors import UserError

CA_COMMON_NAME_PREFIX = "telecath CA"
PRIVATE_KEY_MODE = 0o600
CLOCK_SKEW_S = 300  # certificates start 5 min in the past: a peer whose clock is a little behind accepts them


@dataclass(frozen=True)
class KeyPair:
    """A private key and its certificate, in memory."""

    key: ec.EllipticCurvePrivateKey
    certificate: x509.Certificate

    @property
    def common_name(self) -> str:
        return common_name_of(self.certificate)


def _now() -> dt.datetime:
    return dt.datetime.now(dt.timezone.utc)


def _name(common_name: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "telecath"),
                      x509.NameAttribute(NameOID.COMMON_NAME, common_name)])


def create_ca(session: str, days: int, now: dt.datetime | None = None) -> KeyPair:
    """A self-signed CA that signs nothing but this deployment's certificates (path length 0)."""
    now = now or _now()
    key = ec.generate_private_key(ec.SECP256R1())
    name = _name(f"{CA_COMMON_NAME_PREFIX} {session}")
    certificate = (
        x509.CertificateBuilder()
        .subject_name(name).issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(seconds=CLOCK_SKEW_S))
        .not_valid_after(now + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                     content_commitment=False, key_encipherment=False, data_encipherment=False,
                                     key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    return KeyPair(key, certificate)


def subject_alternative_names(hosts: list[str] | tuple[str, ...]) -> list[x509.GeneralName]:
    """DNS names and IP addresses (as IP SANs, which is what TLS checks for an address)."""
    names: list[x509.GeneralName] = []
    for host in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            names.append(x509.DNSName(host))
    return names


def hosts_of(certificate: x509.Certificate) -> list[str]:
    """The DNS names and IP addresses of ``certificate``'s subject alternative names (the inverse of
    :func:`subject_alternative_names`)."""
    try:
        sans = certificate.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except x509.ExtensionNotFound:
        return []
    return [*sans.get_values_for_type(x509.DNSName), *(str(a) for a in sans.get_values_for_type(x509.IPAddress))]


def issue(ca: KeyPair, common_name: str, days: int, hosts: list[str] | tuple[str, ...] = (),
          now: dt.datetime | None = None) -> KeyPair:
    """A leaf key + certificate signed by ``ca``; ``hosts`` become its subject alternative names.

    Every certificate gets at least its common name as a DNS name: TLS libraries reject a
    leaf without SANs, and a site's name is never used to reach it.
    """
    now = now or _now()
    key = ec.generate_private_key(ec.SECP256R1())
    sans = subject_alternative_names(list(hosts) or [common_name])
    builder = (
        x509.CertificateBuilder()
        .subject_name(_name(common_name)).issuer_name(ca.certificate.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(seconds=CLOCK_SKEW_S))
        .not_valid_after(min(now + dt.timedelta(days=days), ca.certificate.not_valid_after_utc))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=False, crl_sign=False,
                                     content_commitment=False, key_encipherment=False, data_encipherment=False,
                                     key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                       critical=False)
        .add_extension(x509.SubjectAlternativeName(sans), critical=False)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca.key.public_key()), critical=False)
    )
    return KeyPair(key, builder.sign(ca.key, hashes.SHA256()))


def write_key_pair(pair: KeyPair, key_path: Path, cert_path: Path) -> None:
    """The key as unencrypted PKCS#8 PEM, created 0600 (never readable by others, not even briefly)."""
    key_bytes = pair.key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                       serialization.NoEncryption())
    if key_path.exists():
        key_path.unlink()
    fd = os.open(key_path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, PRIVATE_KEY_MODE)
    with os.fdopen(fd, "wb") as fh:
        fh.write(key_bytes)
    cert_path.write_bytes(pair.certificate.public_bytes(serialization.Encoding.PEM))


def common_name_of(certificate: x509.Certificate) -> str:
    names = certificate.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    return str(names[0].value) if names else ""


def read_certificate(path: Path, what: str) -> x509.Certificate:
    """The first PEM certificate in ``path``; a missing, unreadable or malformed file is a UserError."""
    data = read_file(path, what)
    try:
        return x509.load_pem_x509_certificate(data)
    except ValueError:
        raise UserError(f"{what}: {path}: not a PEM certificate") from None


def read_private_key(path: Path, what: str):
    data = read_file(path, what)
    try:
        return serialization.load_pem_private_key(data, password=None)
    except (ValueError, TypeError):
        raise UserError(f"{what}: {path}: not an unencrypted PEM private key") from None


def read_file(path: Path, what: str) -> bytes:
    try:
        return Path(path).read_bytes()
    except FileNotFoundError:
        raise UserError(f"{what}: {path}: file not found") from None
    except OSError as exc:
        raise UserError(f"{what}: {path}: cannot read ({exc.strerror})") from None


def chain_problem(certificate: x509.Certificate, ca_certificate: x509.Certificate) -> str | None:
    """Why ``certificate`` is not signed by ``ca_certificate`` (None when it is)."""
    if certificate.issuer != ca_certificate.subject:
        return f"issued by {certificate.issuer.rfc4514_string()!r}, not by this CA"
    try:
        certificate.verify_directly_issued_by(ca_certificate)
    except (ValueError, TypeError, InvalidSignature):
        return "its signature does not verify against the CA's key (another CA with the same name?)"
    return None


def validity_problem(certificate: x509.Certificate, now: dt.datetime | None = None) -> str | None:
    """``expired on ...`` or ``not valid before ...`` (None when valid now)."""
    now = now or _now()
    if now > certificate.not_valid_after_utc:
        return f"expired on {certificate.not_valid_after_utc:%Y-%m-%d %H:%M} UTC"
    if now < certificate.not_valid_before_utc:
        return f"not valid before {certificate.not_valid_before_utc:%Y-%m-%d %H:%M} UTC (check this machine's clock)"
    return None


def days_left(certificate: x509.Certificate, now: dt.datetime | None = None) -> float:
    return (certificate.not_valid_after_utc - (now or _now())).total_seconds() / 86400.0


def key_matches(certificate: x509.Certificate, private_key) -> bool:
    """Whether ``private_key`` is the key of ``certificate`` (same public key)."""
    fmt = (serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo)
    return certificate.public_key().public_bytes(*fmt) == private_key.public_key().public_bytes(*fmt)
