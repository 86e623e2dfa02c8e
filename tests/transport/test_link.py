"""Two Zenoh peers on an explicit loopback endpoint, scouting off."""

import threading
import time

import pytest

from telecath.core.errors import UserError
from telecath.core.joints import Joints
from telecath.core.messages import MasterCommand
from transport.impairment import profile_from_flags
from transport.link import SiteLink
from transport.session import TransportConfig, open_session


def _command(seq: int) -> MasterCommand:
    return MasterCommand(session_id="abc", seq=seq, t_send=time.monotonic(), setpoint=Joints(1.0, 2.0, 3.0))


def test_typed_messages_cross_with_stats(zenoh_pair):
    a, b = zenoh_pair
    sender = SiteLink(a, "t", "master")
    receiver = SiteLink(b, "t", "follower")
    got, done = [], threading.Event()

    def handler(msg, t_recv):
        got.append(msg)
        if len(got) == 50:
            done.set()

    sub = receiver.subscribe("master", "command", handler)
    pub = sender.publisher("command")
    _wait_matched(pub, receiver, sub)
    for seq in range(1, 51):
        pub.put(_command(seq))
    assert done.wait(5.0)
    assert all(isinstance(m, MasterCommand) for m in got)
    assert got[-1].setpoint == Joints(1.0, 2.0, 3.0)
    assert sub.stats.unique >= 50 and sub.stats.duplicates == 0
    sender.close()
    receiver.close()


def _wait_matched(pub, receiver, sub, timeout=5.0):
    """Publish probes (seq 0) until the subscription sees one: Zenoh routes lazily."""
    got = threading.Event()
    original = sub._handler
    sub._handler = lambda m, t: got.set() if m.seq == 0 else original(m, t)
    deadline = time.monotonic() + timeout
    while not got.wait(0.05):
        assert time.monotonic() < deadline, "subscription never matched"
        pub.put(_command(0))
    sub._handler = original
    sub.stats = type(sub.stats)()


def test_garbage_bytes_are_counted_as_decode_drops(zenoh_pair):
    a, b = zenoh_pair
    receiver = SiteLink(b, "t", "follower")
    got = []
    sub = receiver.subscribe("master", "command", lambda m, t: got.append(m))
    raw = a.declare_publisher("telecath/t/master/command")
    deadline = time.monotonic() + 5
    while receiver.drops.as_dict().get("command:decode", 0) < 3:
        assert time.monotonic() < deadline
        raw.put(b"\x01\x02 not msgpack")
    assert got == []
    raw.undeclare()
    receiver.close()
    assert sub.stats.received == 0


def test_delay_is_applied_on_the_receive_path(zenoh_pair):
    a, b = zenoh_pair
    sender = SiteLink(a, "t", "master")
    receiver = SiteLink(b, "t", "follower", profile=profile_from_flags(delay=["m2f:80ms"]))
    arrivals = []
    done = threading.Event()

    def handler(msg, t_recv):
        if msg.seq > 0:
            arrivals.append(t_recv - msg.t_send)
            done.set()

    sub = receiver.subscribe("master", "command", handler)
    pub = sender.publisher("command")
    _wait_matched(pub, receiver, sub, timeout=10)
    pub.put(_command(1))
    assert done.wait(5.0)
    assert 0.08 <= arrivals[0] < 0.2
    sender.close()
    receiver.close()


def test_user_errors_for_transport_mistakes(endpoint, tmp_path):
    first = open_session(TransportConfig(listen=(endpoint,)))
    try:
        with pytest.raises(UserError, match="address already in use"):
            open_session(TransportConfig(listen=(endpoint,)))
    finally:
        first.close()
    with pytest.raises(UserError, match="cannot reach"):
        open_session(TransportConfig(connect=(endpoint,), connect_timeout_s=0.5))
    with pytest.raises(UserError, match="not a Zenoh endpoint"):
        TransportConfig(listen=("127.0.0.1:7447",)).validate()
    with pytest.raises(UserError, match="file not found"):
        TransportConfig(config_file=str(tmp_path / "missing.json5")).validate()
    with pytest.raises(UserError, match="needs --connect"):
        TransportConfig(mode="client").validate()


def test_zenoh_config_file_is_applied_and_flags_override_it(endpoint, tmp_path):
    config = tmp_path / "peer.json5"
    config.write_text('{ mode: "peer", listen: { endpoints: ["%s"] }, scouting: { multicast: { enabled: false } } }'
                      % endpoint)
    listener = open_session(TransportConfig(config_file=str(config)))
    try:
        # The file's listen endpoint is live: a second session can connect to it.
        other = open_session(TransportConfig(connect=(endpoint,), connect_timeout_s=3.0))
        other.close()
    finally:
        listener.close()
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    with pytest.raises(UserError, match="--config"):
        open_session(TransportConfig(config_file=str(bad)))


def test_shipped_profiles_load():
    from pathlib import Path

    from transport.impairment import load_profile

    for path in (Path(__file__).resolve().parents[2] / "deploy" / "profiles").glob("*.toml"):
        profile = load_profile(path)
        assert not profile.is_zero()


def test_an_oversized_payload_is_dropped_and_counted_before_decoding(zenoh_pair):
    """Ten 8 MiB payloads on the command key once cost 655 loop overruns: none is decoded now."""
    a, b = zenoh_pair
    sender = SiteLink(a, "t", "master")
    receiver = SiteLink(b, "t", "follower")
    got = []
    sub = receiver.subscribe("master", "command", lambda m, t: got.append(m))
    pub = sender.publisher("command")
    _wait_matched(pub, receiver, sub)
    raw = a.declare_publisher("telecath/t/master/command")
    big = b"\x00" * (8 << 20)
    deadline = time.monotonic() + 5
    while receiver.drops.as_dict().get("command:oversize", 0) < 1:
        assert time.monotonic() < deadline, "no oversize drop counted"
        raw.put(big)
    pub.put(_command(7))
    deadline = time.monotonic() + 5
    while not any(m.seq == 7 for m in got):
        assert time.monotonic() < deadline, "a normal command after the flood did not arrive"
        time.sleep(0.01)
    assert receiver.drops.as_dict().get("command:decode", 0) == 0  # dropped by size, never decoded
    raw.undeclare()
    sender.close()
    receiver.close()


def test_the_delay_line_is_bounded_and_counts_what_it_drops():
    from transport.impairment import DelayLine

    line = DelayLine(max_pending=3)
    try:
        for k in range(5):
            line.schedule(time.monotonic() + 60.0, lambda item: None, k)
        assert line.pending() == 3 and line.dropped == 2
    finally:
        line.close()
