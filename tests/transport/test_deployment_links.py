"""``telecath deploy init --link quic`` (and ``deploy check`` on it) and ``telecath deploy reissue DIR ROLE``:
the files they write and the errors they give. The behaviour over the wire is in tests/security/test_quic_and_reissue.py.
"""

from __future__ import annotations

import datetime as dt
import json
from pathlib import Path

import pytest

from telecath.cli import main
from telecath.core.errors import UserError
from transport.deployment import certificates
from transport.deployment.check import check_deployment
from transport.deployment.layout import DeploymentPlan, Manifest, RouterEndpoint, init_deployment, reissue_identity

REPO = Path(__file__).resolve().parents[2]
PROTOCOL = (REPO / "docs" / "protocol.md").read_text()


def load_config(path: Path) -> dict:
    return json.loads("\n".join(line for line in path.read_text().splitlines() if not line.startswith("//")))


def test_deploy_init_link_quic_writes_quic_datagram_endpoints_everywhere_and_check_accepts_it(tmp_path, capsys):
    directory = tmp_path / "q"
    assert main(["deploy", "init", str(directory), "--session", "lab1", "--router", "tls/10.0.0.2:7447",
                 "--router", "quic/10.0.0.3:7448", "--link", "quic"]) == 0
    assert "over quic" in capsys.readouterr().out
    manifest = Manifest.load(directory)
    assert manifest.link == "quic"
    assert manifest.routers == ["quic/10.0.0.2:7447?mixed_rel=1", "quic/10.0.0.3:7448?mixed_rel=1"]
    router, router2, master = (load_config(directory / n) for n in ("router.json5", "router2.json5", "master.json5"))
    assert router["listen"]["endpoints"] == ["quic/0.0.0.0:7447?mixed_rel=1"]
    assert router2["connect"]["endpoints"] == ["quic/10.0.0.2:7447?mixed_rel=1"]
    assert master["connect"]["endpoints"] == ["quic/10.0.0.2:7447?mixed_rel=1"]
    for config in (router, router2, master):
        assert config["transport"]["link"]["protocols"] == ["quic"]
        assert config["transport"]["link"]["tls"]["enable_mtls"] is True
    assert main(["deploy", "check", str(directory)]) == 0


def test_check_flags_a_config_whose_link_is_not_the_manifests(tmp_path):
    directory = tmp_path / "q"
    init_deployment(directory, DeploymentPlan(("lab1",), (RouterEndpoint.parse("tls/10.0.0.2:7447"),), link="quic"))
    path = directory / "follower.json5"
    config = load_config(path)
    config["connect"]["endpoints"] = ["tls/10.0.0.2:7447"]
    config["transport"]["link"]["protocols"] = ["tls", "tcp"]
    path.write_text(json.dumps(config))
    errors = "\n".join(check_deployment(directory, PROTOCOL).errors)
    assert "follower.json5: connect/endpoints should be quic endpoints only" in errors
    assert 'follower.json5: transport.link.protocols should be ["quic"]' in errors


def test_a_tls_deployment_stays_as_before(tmp_path):
    directory = tmp_path / "t"
    init_deployment(directory, DeploymentPlan(("lab1",), (RouterEndpoint.parse("tls/h.example:7447"),)))
    assert Manifest.load(directory).link == "tls"
    assert load_config(directory / "master.json5")["connect"]["endpoints"] == ["tls/h.example:7447"]
    assert load_config(directory / "router.json5")["transport"]["link"]["protocols"] == ["tls"]
    manifest = json.loads((directory / "deployment.json").read_text())
    del manifest["link"]  # a manifest written before --link existed
    (directory / "deployment.json").write_text(json.dumps(manifest))
    assert check_deployment(directory, PROTOCOL).ok


@pytest.mark.parametrize("argv, message", [
    (["--router", "quic/h:7447"], "--router: quic/h:7447 is a quic endpoint but --link is tls"),
    (["--router", "tls/h:7447", "--link", "udp"], "--link: invalid choice: 'udp'"),
    (["--router", "tls/h:7447", "--days", "400", "--ca-days", "300"], "--ca-days: must be at least --days (400)"),
])
def test_deploy_init_link_errors_are_one_line(tmp_path, capsys, argv, message):
    assert main(["deploy", "init", str(tmp_path / "d"), "--session", "lab1", *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1


@pytest.fixture
def deployment(tmp_path) -> Path:
    directory = tmp_path / "dep"
    init_deployment(directory, DeploymentPlan(("lab1",), (RouterEndpoint.parse("tls/10.1.2.3:7447"),),
                                              extra_hosts=("router.example",), days=20))
    return directory


def _pair(directory: Path, cn: str):
    cert = certificates.read_certificate(directory / f"certs/{cn}.pem", cn)
    key = certificates.read_private_key(directory / f"certs/{cn}.key", cn)
    return cert, key


def test_reissue_gives_one_identity_a_new_key_and_certificate_under_the_same_ca(deployment, capsys):
    old_cert, old_key = _pair(deployment, "router.lab1")
    untouched = (deployment / "certs/master.lab1.pem").read_bytes()
    configs = {p.name: p.read_text() for p in deployment.glob("*.json5")}
    assert main(["deploy", "reissue", str(deployment), "router", "--days", "200"]) == 0
    assert "router.lab1: new key and certificate" in capsys.readouterr().out
    cert, key = _pair(deployment, "router.lab1")
    ca = certificates.read_certificate(deployment / "ca.pem", "ca")
    assert cert.serial_number != old_cert.serial_number
    assert not certificates.key_matches(cert, old_key) and certificates.key_matches(cert, key)
    assert certificates.chain_problem(cert, ca) is None
    assert certificates.common_name_of(cert) == "router.lab1"
    assert sorted(certificates.hosts_of(cert)) == sorted(certificates.hosts_of(old_cert)) \
        == ["10.1.2.3", "router.example"]
    assert 199 < certificates.days_left(cert) < 201  # --days, not the deployment's 20
    assert (deployment / "certs/master.lab1.pem").read_bytes() == untouched
    assert {p.name: p.read_text() for p in deployment.glob("*.json5")} == configs
    report = check_deployment(deployment, PROTOCOL)
    assert report.ok, report.errors


def test_reissue_renews_an_identity_that_is_about_to_expire_under_the_longer_lived_ca(deployment):
    soon = dt.datetime.now(dt.timezone.utc) + dt.timedelta(days=15)  # 5 days left of the deployment's 20
    assert any("master.lab1.pem: expires in" in w for w in check_deployment(deployment, PROTOCOL, now=soon).warnings)
    reissue_identity(deployment, "master.lab1", days=100, now=soon)
    later = soon + dt.timedelta(days=40)  # the old master certificate would have expired 35 days ago
    report = check_deployment(deployment, PROTOCOL, now=later)
    assert not any("master.lab1.pem" in line for line in report.errors + report.warnings), report
    assert any("follower.lab1.pem: expired on" in e for e in report.errors)


def test_a_reissued_certificate_ends_with_the_ca(tmp_path, capsys):
    directory = tmp_path / "short"
    init_deployment(directory, DeploymentPlan(("lab1",), (RouterEndpoint.parse("tls/h:7447"),), days=10, ca_days=10))
    assert main(["deploy", "reissue", str(directory), "observer", "--days", "100"]) == 0
    assert "cut at the CA's own expiry" in capsys.readouterr().out
    cert, _ = _pair(directory, "observer.lab1")
    assert certificates.days_left(cert) < 10.01


def test_reissue_needs_the_ca_key_and_one_identity(tmp_path, deployment):
    multi = tmp_path / "multi"
    init_deployment(multi, DeploymentPlan(("a", "b"), (RouterEndpoint.parse("tls/h:7447"),)))
    with pytest.raises(UserError, match=r"'master' names 2 identities here; give one of master.a, master.b"):
        reissue_identity(multi, "master")
    with pytest.raises(UserError, match=r"no identity 'pilot.a' in this deployment \(identities: router.a, "):
        reissue_identity(multi, "pilot.a")
    reissue_identity(multi, "master.b")
    assert check_deployment(multi, PROTOCOL).ok
    (deployment / "ca.key").unlink()
    with pytest.raises(UserError, match=r"the CA key .*ca.key: file not found"):
        reissue_identity(deployment, "master")
    other = certificates.create_ca("other", 5)
    certificates.write_key_pair(other, deployment / "ca.key", tmp_path / "other.pem")
    with pytest.raises(UserError, match=r"ca.key: is not the private key of .*ca.pem"):
        reissue_identity(deployment, "master")


def test_deploy_reissue_cli_errors_are_one_line(deployment, capsys):
    assert main(["deploy", "reissue", str(deployment), "pilot"]) == 2
    err = capsys.readouterr().err
    assert "ROLE: no identity 'pilot'" in err and len(err.strip().splitlines()) == 1
    assert main(["deploy", "reissue", str(deployment), "master", "--days", "0"]) == 2
    assert "--days: must be 1-3650" in capsys.readouterr().err
