"""A ``deploy init --link quic`` deployment over the wire: mutual TLS and the ACL hold over QUIC, and
the control streams' best-effort samples travel on a QUIC datagram link (``?mixed_rel=1``) beside the
reliable stream. And ``deploy reissue``: a re-issued identity keeps working with its unchanged config
against a router that was already running.
"""

from __future__ import annotations

import json
import socket
import time

import pytest
import zenoh

from telecath.cli import main
from telecath.core.joints import Joints
from telecath.core.messages import MasterCommand, decoder_for, encode
from tests.security.conftest import identity_session, make_deployment, wait_for
from transport.deployment import certificates
from transport.deployment.layout import DeploymentPlan, RouterEndpoint, init_deployment
from transport.link import CONTROL
from transport.session import open_session, transport_from_file

ADMIN = {"adminspace/enabled": True, "adminspace/permissions/read": True}  # the router's own view of its links


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def control_publisher(session, key: str):
    return session.declare_publisher(key, congestion_control=CONTROL.congestion, priority=CONTROL.priority,
                                     express=CONTROL.express, reliability=CONTROL.reliability)


def command(seq: int) -> bytes:
    return encode(MasterCommand(session_id="quic", seq=seq, t_send=time.monotonic(), setpoint=Joints.ZERO))


def links_of(router, cn: str) -> list[dict]:
    """The router's links to the peer that authenticated as ``cn`` (its admin space)."""
    links = [json.loads(reply.ok.payload.to_bytes())
             for reply in router.get("@/*/session/transport/unicast/*/link/*") if reply.ok]
    return [link for link in links if link.get("auth_identifier") == cn]


@pytest.fixture(scope="module")
def quic_deployment(tmp_path_factory):
    """A QUIC deployment of session ``lab`` and its router (admin space readable by itself)."""
    directory = tmp_path_factory.mktemp("quic") / "dep"
    init_deployment(directory, DeploymentPlan(("lab",), (RouterEndpoint.parse(f"tls/127.0.0.1:{free_udp_port()}"),),
                                              bind="127.0.0.1", link="quic"))
    router = open_session(transport_from_file(str(directory / "router.json5"), extra=ADMIN))
    yield directory, router
    router.close()


def test_over_quic_the_master_commands_the_observer_cannot_and_samples_ride_a_datagram_link(quic_deployment):
    directory, router = quic_deployment
    key = "telecath/lab/master/command"
    with identity_session(directory / "follower.json5") as follower, \
            identity_session(directory / "master.json5") as master, \
            identity_session(directory / "observer.json5") as observer:
        decoder, heard = decoder_for("command"), []
        follower.declare_subscriber(key, lambda s: heard.append(decoder.decode(s.payload.to_bytes())))
        forged = control_publisher(observer, key)
        real = control_publisher(master, key)
        wait_for(lambda: real.matching_status.matching, 20.0, "the follower's subscription at the master")
        for seq in range(1, 201):
            forged.put(command(10_000 + seq))  # first: it has every chance to arrive before the last real one
            real.put(command(seq))
            time.sleep(0.001)  # pacing a 1 kHz stream, not waiting for anything
        wait_for(lambda: heard and heard[-1].seq == 200 or len(heard) >= 190, 20.0, "the master's commands")
        links = wait_for(lambda: sorted(link["reliability"] for link in links_of(router, "master.lab")) or None,
                         10.0, "the master's links in the router's admin space")
    assert all(c.seq <= 200 for c in heard), "an observer's forged command got through over QUIC"
    assert links == ["BestEffort", "Reliable"], links  # one QUIC connection: datagrams + a stream


def test_a_reissued_identity_connects_to_the_running_router_with_its_unchanged_config(tmp_path):
    deployment = make_deployment(tmp_path / "dep", sessions=("lab",))
    router = open_session(transport_from_file(str(deployment.router_config)))
    try:
        old = certificates.read_certificate(deployment.directory / "certs/master.lab.pem", "old")
        assert main(["deploy", "reissue", str(deployment.directory), "master"]) == 0
        new = certificates.read_certificate(deployment.directory / "certs/master.lab.pem", "new")
        assert new.serial_number != old.serial_number
        key = "telecath/lab/master/command"
        with identity_session(deployment.config("observer", "lab")) as observer, \
                identity_session(deployment.config("master", "lab")) as master:
            heard = []
            observer.declare_subscriber(key, lambda s: heard.append(s))
            publisher = master.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
            wait_for(lambda: publisher.matching_status.matching, 20.0, "the observer's subscription")
            for seq in range(1, 11):
                publisher.put(command(seq))
            wait_for(lambda: len(heard) == 10, 20.0, "the reissued master's commands")
    finally:
        router.close()
