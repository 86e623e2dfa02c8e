"""``telecath deploy init|check`` and the pieces under them (transport/deployment/): certificates,
the key-space table against docs/protocol.md, the generated ACL, the TLS preflight of --config."""

from __future__ import annotations

import datetime as dt
import json
import stat
from pathlib import Path

import pytest

from telecath.cli import main
from telecath.core.errors import UserError
from transport.deployment import certificates
from transport.deployment.check import check_deployment, granted_writes
from transport.deployment.key_space import KEY_SPACE, SITE_STREAMS, parse_protocol_table, uncovered
from transport.deployment.layout import DeploymentPlan, Manifest, RouterEndpoint, init_deployment
from transport.deployment.tls_files import TlsSettings, preflight
from transport.link import STREAM_QOS
from transport.session import add_transport_arguments, transport_from_args

REPO = Path(__file__).resolve().parents[2]
PROTOCOL = (REPO / "docs" / "protocol.md").read_text()
ROUTER = "tls/router.hospital-a.example:7447"


@pytest.fixture(scope="module")
def deployment(tmp_path_factory) -> Path:
    directory = tmp_path_factory.mktemp("dep") / "lab1"
    init_deployment(directory, DeploymentPlan(("lab1", "lab2"), (RouterEndpoint.parse(ROUTER),)))
    return directory


def acl_of(path: Path) -> dict:
    text = "\n".join(line for line in path.read_text().splitlines() if not line.startswith("//"))
    return json.loads(text)["access_control"]


def test_the_key_space_table_covers_docs_protocol_and_every_stream_the_sites_publish():
    rows = parse_protocol_table(PROTOCOL)
    assert {(r.key, r.publisher) for r in rows} >= {("master/command", "master"), ("follower/feedback", "follower"),
                                                    ("master/alive/*", "master"), ("follower/status", "follower")}
    assert uncovered(rows) == []
    granted_streams = {s for streams in SITE_STREAMS.values() for s in streams}
    assert set(STREAM_QOS) <= granted_streams, "a stream with QoS but no writer in the key-space table"


def test_a_row_missing_from_the_table_is_reported():
    doc = PROTOCOL + "\n| `telecath/<s>/master/secret` | master | `X` | 1 Hz | — |\n"
    assert [r.key for r in uncovered(parse_protocol_table(doc))] == ["master/secret"]


def test_init_writes_a_ca_certificates_keys_0600_configs_and_a_manifest(deployment):
    manifest = Manifest.load(deployment)
    names = sorted(i.common_name for i in manifest.identities)
    assert names == sorted(["router.lab1", *(f"{r}.{s}" for s in ("lab1", "lab2")
                                             for r in ("master", "follower", "observer"))])
    ca = certificates.read_certificate(deployment / "ca.pem", "ca")
    for identity in manifest.identities:
        key_path = deployment / identity.key
        assert stat.S_IMODE(key_path.stat().st_mode) == 0o600
        cert = certificates.read_certificate(deployment / identity.certificate, identity.common_name)
        assert certificates.common_name_of(cert) == identity.common_name
        assert certificates.chain_problem(cert, ca) is None
        assert certificates.key_matches(cert, certificates.read_private_key(key_path, "key"))
        assert (deployment / identity.config).is_file()
    router_cert = certificates.read_certificate(deployment / "certs/router.lab1.pem", "router")
    assert "router.hospital-a.example" in str(router_cert.extensions)
    assert stat.S_IMODE((deployment / "ca.key").stat().st_mode) == 0o600


def test_the_acl_lets_each_identity_write_only_its_roles_keys(deployment):
    acl = acl_of(deployment / "router.json5")
    assert acl["enabled"] and acl["default_permission"] == "deny"
    assert granted_writes(acl, "observer.lab1") == set()
    master = granted_writes(acl, "master.lab1")
    assert ("put", "telecath/lab1/master/command") in master
    assert ("liveliness_token", "telecath/lab1/master/alive/*") in master
    assert all(key.startswith("telecath/lab1/master/") for _, key in master)
    follower = granted_writes(acl, "follower.lab1")
    tracker = {("put", "telecath/lab1/tracker/tip"), ("liveliness_token", "telecath/lab1/tracker/alive/*")}
    assert tracker <= follower  # the tracker at the follower's bedside: its samples and its liveliness
    assert all(key.startswith("telecath/lab1/follower/") for _, key in follower - tracker)
    assert all("/tracker/" not in key for _, key in master)
    assert all("/lab2/" in key for _, key in granted_writes(acl, "master.lab2"))
    assert granted_writes(acl, "master.lab3") == set()  # not a subject at all
    assert len(master) == sum(1 for g in KEY_SPACE if g.writer == "master") + 1  # the status: queryable + reply


def test_check_passes_on_a_fresh_deployment(deployment):
    report = check_deployment(deployment, PROTOCOL)
    assert report.ok, report.errors
    assert report.warnings == []
    assert any("docs/protocol.md" in line for line in report.checked)


def test_check_finds_a_foreign_certificate_a_swapped_key_an_open_key_and_a_loosened_acl(tmp_path):
    directory = tmp_path / "dep"
    init_deployment(directory, DeploymentPlan(("lab1",), (RouterEndpoint.parse(ROUTER),)))
    foreign = certificates.issue(certificates.create_ca("x", 10), "follower.lab1", 10)
    certificates.write_key_pair(foreign, tmp_path / "f.key", directory / "certs/follower.lab1.pem")
    (directory / "certs/master.lab1.key").write_bytes((directory / "certs/observer.lab1.key").read_bytes())
    (directory / "certs/observer.lab1.key").chmod(0o644)
    router = directory / "router.json5"
    text = router.read_text().replace('"telecath/lab1/master/command"', '"telecath/lab1/master/**"', 1)
    router.write_text(text)
    errors = "\n".join(check_deployment(directory, PROTOCOL).errors)
    assert "follower.lab1.pem: does not chain" in errors
    assert "master.lab1.key: is not the private key" in errors
    assert "observer.lab1.key: private key readable by group or others" in errors
    assert "master.lab1 may put on telecath/lab1/master/**, which is not its role's" in errors
    assert "master.lab1 may not put on telecath/lab1/master/command" in errors


def test_check_warns_30_days_before_expiry_and_fails_after(tmp_path):
    directory = tmp_path / "dep"
    init_deployment(directory, DeploymentPlan(("lab1",), (RouterEndpoint.parse(ROUTER),), days=10))
    soon = check_deployment(directory, PROTOCOL)
    assert soon.ok and any("expires in" in w for w in soon.warnings)
    later = check_deployment(directory, PROTOCOL, now=dt.datetime.now(dt.timezone.utc) + dt.timedelta(days=11))
    assert any("expired on" in e for e in later.errors)


def test_preflight_names_the_file_and_the_problem(deployment, tmp_path):
    cert, key = deployment / "certs/master.lab1.pem", deployment / "certs/master.lab1.key"
    ca = str(deployment / "ca.pem")

    def settings(**kw) -> TlsSettings:
        return TlsSettings(**({"root_ca_certificate": ca, "connect_certificate": str(cert),
                               "connect_private_key": str(key)} | kw))

    preflight(settings(), "--config x")  # the generated files are fine
    cases = {
        "file not found": settings(connect_certificate=str(tmp_path / "nope.pem")),
        "is not the private key of": settings(connect_private_key=str(deployment / "certs/follower.lab1.key")),
        "not a PEM certificate": settings(root_ca_certificate=str(key)),
        "a certificate is set but no private_key": settings(connect_private_key=None),
    }
    for message, tls in cases.items():
        with pytest.raises(UserError, match=message):
            preflight(tls, "--config x")
    past = dt.datetime.now(dt.timezone.utc) + dt.timedelta(days=400)  # the identities' 365 days are over
    with pytest.raises(UserError, match=r"--config x: connect_certificate: .*master.lab1.pem: expired on"):
        preflight(settings(), "--config x", now=past)
    with pytest.raises(UserError, match=r"--config x: root_ca_certificate .*ca.pem: expired on"):
        preflight(settings(), "--config x", now=past + dt.timedelta(days=3650))  # and the CA's 3650
    other = certificates.issue(certificates.create_ca("other", 5), "master.lab1", 5)
    certificates.write_key_pair(other, tmp_path / "o.key", tmp_path / "o.pem")
    with pytest.raises(UserError, match=r"o.pem: does not chain to the root CA"):
        preflight(settings(connect_certificate=str(tmp_path / "o.pem"), connect_private_key=str(tmp_path / "o.key")),
                  "--config x")


def test_a_config_file_gives_mode_and_endpoints_unless_flags_do(deployment):
    import argparse

    parser = argparse.ArgumentParser()
    add_transport_arguments(parser)
    config = str(deployment / "master.lab1.json5")
    from_file = transport_from_args(parser.parse_args(["--config", config]))
    assert (from_file.mode, from_file.connect, from_file.listen) == ("client", (ROUTER,), ())
    flags = transport_from_args(parser.parse_args(["--config", config, "--connect", "tls/other:7447"]))
    assert flags.connect == ("tls/other:7447",) and flags.mode == "client"
    plain = transport_from_args(parser.parse_args([]))
    assert plain.mode == "peer" and plain.config_file is None


def test_deploy_cli_init_refuses_an_existing_directory_and_check_exits_1_on_problems(tmp_path, capsys):
    directory = tmp_path / "d"
    assert main(["deploy", "init", str(directory), "--session", "lab1", "--router", "tls/10.0.0.2:7447"]) == 0
    assert main(["deploy", "init", str(directory), "--session", "lab1", "--router", "tls/10.0.0.2:7447"]) == 2
    assert "exists and is not empty (use --force" in capsys.readouterr().err
    assert main(["deploy", "init", str(directory), "--session", "lab1", "--router", "tls/10.0.0.2:7447",
                 "--force", "--roles", "master,follower"]) == 0
    assert not (directory / "observer.json5").exists()
    assert main(["deploy", "check", str(directory)]) == 0
    (directory / "certs/master.lab1.pem").unlink()
    capsys.readouterr()
    assert main(["deploy", "check", str(directory), "--json"]) == 1
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert not report["ok"] and any("master.lab1.pem: file not found" in e for e in report["errors"])


@pytest.mark.parametrize("argv, message", [
    (["--router", "tcp/1.2.3.4:7447"], "--router: expected tls/HOST:PORT"),
    (["--router", "tls/1.2.3.4:99999"], "is not a port number"),
    (["--router", "tls/h:7447", "--roles", "master,pilot"], "--roles: expected a comma-separated subset"),
    (["--router", "tls/h:7447", "--days", "0"], "--days: must be 1-3650"),
])
def test_deploy_init_errors_are_one_line(tmp_path, capsys, argv, message):
    assert main(["deploy", "init", str(tmp_path / "d"), "--session", "lab1", *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1
