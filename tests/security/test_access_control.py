"""Behaviour of a generated deployment (mutual TLS + access control by certificate name), not its
config text: who can open a session, who can read, and whose commands reach a follower.

Every "nothing arrived" claim has a witness: the same forged commands sent with the identity that
may send them do change the follower, and the follower's own clock shows it ran well past the
forgery before its counters are compared.
"""

from __future__ import annotations

import json
import secrets
import time
from pathlib import Path

import pytest
import zenoh

from telecath.core.errors import UserError
from telecath.core.joints import Joints
from telecath.core.messages import Feedback, MasterCommand, decoder_for, encode
from tests.conftest import run_cli, site_status
from tests.security.conftest import (CONNECT_TIMEOUT_S, identity_session, make_deployment, secure_follower,
                                     wait_for)
from transport.session import TransportConfig, open_session, transport_from_file

FORGED = 500
AFTER_FORGERY_S = 0.5  # the follower's clock must pass the last forged command by this much (transit: ms)


def load_config(path: Path) -> dict:
    """A generated JSON5 config (JSON after its // header)."""
    return json.loads("\n".join(line for line in path.read_text().splitlines() if not line.startswith("//")))


def write_config(path: Path, config: dict) -> Path:
    path.write_text(json.dumps(config))
    return path


class Heard:
    """Decoded samples of one stream, appended by a Zenoh callback."""

    def __init__(self, session, key: str, stream: str):
        self.items: list = []
        self._decoder = decoder_for(stream)
        self._sub = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample) -> None:
        self.items.append(self._decoder.decode(sample.payload.to_bytes()))

    def close(self) -> None:
        self._sub.undeclare()


def forge_engaging_commands(session, target_session: str, feedback: Feedback, n: int = FORGED) -> float:
    """Put ``n`` perfect engaging commands, as a sniffer could build them from one feedback: a new
    session id, fresh ``t_send``, the measured position as setpoint, the follower's own id.
    Paced at 1 kHz (a master's rate). Returns the follower-clock time of the last one."""
    publisher = session.declare_publisher(f"telecath/{target_session}/master/command",
                                          congestion_control=zenoh.CongestionControl.BLOCK)
    session_id = secrets.token_hex(8)
    start = time.monotonic()
    try:
        for i in range(n):
            publisher.put(encode(MasterCommand(session_id=session_id, seq=i + 1, t_send=time.monotonic(),
                                               setpoint=feedback.measured, engaged=True, engage_epoch=1,
                                               follower_id=feedback.follower_id)))
            pause = start + (i + 1) * 1e-3 - time.monotonic()
            if pause > 0:
                time.sleep(pause)  # pacing the stream, not waiting for anything
    finally:
        publisher.undeclare()
    return time.monotonic()  # on one machine the follower's clock is this CLOCK_MONOTONIC


def follower_status_after(z, session: str, t: float):
    """The follower's status once its own clock is ``AFTER_FORGERY_S`` past ``t``."""
    return wait_for(lambda: (s := site_status(z, session, "follower")) is not None and s.t > t + AFTER_FORGERY_S
                    and s, timeout=20.0, what="a follower status taken after the forgery")


def first_feedback(z, session: str) -> Feedback:
    heard = Heard(z, f"telecath/{session}/follower/feedback", "feedback")
    try:
        return wait_for(lambda: heard.items[-1] if heard.items else None, 20.0, f"{session}'s follower feedback")
    finally:
        heard.close()


@pytest.fixture(scope="module")
def follower_lab(deployment, router):
    follower = secure_follower(deployment, "lab")
    yield follower
    follower.stop()


def test_a_client_without_a_certificate_cannot_open_a_session(deployment, router, tmp_path):
    config = load_config(deployment.config("observer", "lab"))
    for name in ("connect_private_key", "connect_certificate"):
        del config["transport"]["link"]["tls"][name]
    no_cert = write_config(tmp_path / "no-cert.json5", config)
    with pytest.raises(UserError, match="refused our certificate"):
        open_session(transport_from_file(str(no_cert), connect_timeout_s=CONNECT_TIMEOUT_S))
    # Nor over plain TCP on the router's port (its links are tls only).
    plain = deployment.endpoint.replace("tls/", "tcp/")
    with pytest.raises(UserError):
        open_session(TransportConfig(mode="client", connect=(plain,), connect_timeout_s=CONNECT_TIMEOUT_S))


def test_a_certificate_from_another_ca_is_refused(deployment, router, tmp_path):
    # Another deployment with the same names and router address: its own CA signed everything.
    other = make_deployment(tmp_path / "other", sessions=("lab",), port=int(deployment.endpoint.rsplit(":", 1)[1]))
    with pytest.raises(UserError, match="router's certificate is not trusted"):
        open_session(transport_from_file(str(other.config("master", "lab")), connect_timeout_s=CONNECT_TIMEOUT_S))
    # Trusting our CA (so that only the router's check is left), its master.lab certificate is refused by
    # the router: Zenoh itself fails (the preflight, which would say so first, is not in the way here).
    config = load_config(other.config("master", "lab"))
    config["transport"]["link"]["tls"]["root_ca_certificate"] = str(deployment.directory / "ca.pem")
    config["connect"] |= {"timeout_ms": int(CONNECT_TIMEOUT_S * 1000), "exit_on_failure": True}
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        zenoh.open(zenoh.Config.from_json5(json.dumps(config))).close()
    with pytest.raises(UserError, match="does not chain to the root CA"):
        open_session(transport_from_file(str(write_config(tmp_path / "mixed.json5", config))))


def test_the_observer_reads_but_its_500_forged_commands_reach_nothing(deployment, router, follower_lab):
    with identity_session(deployment.config("observer", "lab")) as z:
        status = wait_for(lambda: site_status(z, "lab", "follower"), 20.0, "the follower's status")
        assert status.mode == "IDLE"
        states = Heard(z, "telecath/lab/follower/state", "state")
        wait_for(lambda: states.items, 10.0, "the follower's state stream")
        states.close()
        tokens = [str(r.ok.key_expr) for r in z.liveliness().get("telecath/lab/*/alive/*", timeout=2.0) if r.ok]
        assert any(t.startswith("telecath/lab/follower/alive/") for t in tokens)
        feedback = first_feedback(z, "lab")
        before = site_status(z, "lab", "follower")
        squatter = z.liveliness().declare_token("telecath/lab/master/alive/forged")
        forged_at = forge_engaging_commands(z, "lab", feedback)
        after = follower_status_after(z, "lab", forged_at)
        squatter.undeclare()
    assert after.accepted == before.accepted == 0
    assert after.dropped == before.dropped and after.link_dropped == before.link_dropped
    assert after.mode == "IDLE" and after.bound_session_id in ("", None)
    assert after.measured == before.measured
    assert "master/command" not in after.link or after.link["master/command"].received == 0


def test_a_master_certificate_for_one_session_cannot_command_another(deployment, router):
    follower = secure_follower(deployment, "lab2")
    try:
        with identity_session(deployment.config("observer", "lab2")) as watch:
            feedback = first_feedback(watch, "lab2")
            with identity_session(deployment.config("master", "lab")) as z:
                assert site_status(z, "lab2", "follower") is None  # it cannot even read session lab2
                before = site_status(watch, "lab2", "follower")
                forged_at = forge_engaging_commands(z, "lab2", feedback)
            after = follower_status_after(watch, "lab2", forged_at)
            assert after.accepted == before.accepted == 0 and after.dropped == before.dropped
            assert after.mode == "IDLE" and after.measured == before.measured
            # Witness: the very same commands with lab2's master certificate engage the follower.
            with identity_session(deployment.config("master", "lab2")) as master:
                forge_engaging_commands(master, "lab2", feedback, n=200)
            engaged = wait_for(lambda: (s := site_status(watch, "lab2", "follower")) and s.accepted > 0 and s,
                               10.0, "the follower to accept lab2's master")
            assert engaged.bound_session_id
    finally:
        follower.stop()


def _record_commands(deployment, path: Path, n: int) -> None:
    """An MCAP recording (the observer's recorder) of ``n`` commands the master identity of ``rep`` sent."""
    from telecath.observe.recording import SessionRecorder

    with identity_session(deployment.config("observer", "rep")) as obs, \
            identity_session(deployment.config("master", "rep")) as master:
        recorder = SessionRecorder(obs, "rep", path, status_interval_s=0, fsync_interval_s=None, gap_threshold_s=0)
        recorder.start()
        try:
            publisher = master.declare_publisher("telecath/rep/master/command",
                                                 congestion_control=zenoh.CongestionControl.BLOCK)
            wait_for(lambda: publisher.matching_status.matching, 10.0, "the recorder's subscription")
            for i in range(n):
                publisher.put(encode(MasterCommand(session_id="feed", seq=i + 1, t_send=time.monotonic(),
                                                   setpoint=Joints.ZERO)))
            wait_for(lambda: recorder.message_count >= n, 20.0, "the recorder to hold every command")
            publisher.undeclare()
        finally:
            recorder.close()


def test_replay_publish_needs_the_master_identity(deployment, router, tmp_path):
    from telecath.observe.recording import publish_recording

    path, n = tmp_path / "rep.mcap", 50
    _record_commands(deployment, path, n)
    with identity_session(deployment.config("follower", "rep")) as listener:
        heard = Heard(listener, "telecath/rep/master/command", "command")
        # The CLI says so before publishing anything ...
        refused = run_cli("replay", str(path), "--publish", "--config", str(deployment.config("observer", "rep")))
        assert refused.returncode == 2 and "only master.rep" in refused.stderr
        # ... and at the Zenoh level the router drops an observer's publications.
        with identity_session(deployment.config("observer", "rep")) as obs:
            assert publish_recording(obs, path, speed=50.0)["published"] == n
        done = run_cli("replay", str(path), "--publish", "--speed", "50", "--json",
                       "--config", str(deployment.config("master", "rep")))
        assert done.returncode == 0, done.stderr
        wait_for(lambda: len(heard.items) >= n, 20.0, "the master identity's replay")
        heard.close()
    # Witness: the observer published first, and only the master's n arrived.
    assert len(heard.items) == n and [c.seq for c in heard.items] == list(range(1, n + 1))


def test_the_master_identity_does_command_the_follower(deployment, router, follower_lab):
    """The positive control of the forgery tests: the same forged stream with master.lab's certificate."""
    with identity_session(deployment.config("observer", "lab")) as z:
        feedback = first_feedback(z, "lab")
        with identity_session(deployment.config("master", "lab")) as master:
            forge_engaging_commands(master, "lab", feedback, n=200)
        status = wait_for(lambda: (s := site_status(z, "lab", "follower")) and s.accepted > 0 and s, 10.0,
                          "the follower to accept master.lab's commands")
    assert status.bound_session_id
