import math

import pytest

from telecath.core.messages import Heartbeat
from transport.heartbeat import HeartbeatExchange
from transport.stats import RttWindow, StreamStats


def test_loss_from_sequence_gaps():
    stats = StreamStats()
    for seq in range(1, 101):
        if seq % 10 != 0:
            stats.observe(seq, seq * 0.001, seq * 0.001 + 0.01)
    assert stats.expected == 99  # 1..99 seen as the span (100 was lost and is the last)
    assert stats.loss == pytest.approx(1 - 90 / 99)


def test_duplicates_and_reordering_are_counted_not_double_counted():
    stats = StreamStats()
    for seq in (1, 2, 4, 3, 4, 5):
        stats.observe(seq, 0.0, 0.0)
    assert stats.duplicates == 1
    assert stats.reordered == 1
    assert stats.unique == 5
    assert stats.loss == 0.0


def test_rfc3550_jitter_is_zero_for_constant_transit_and_tracks_variation():
    steady = StreamStats()
    for seq in range(1, 200):
        steady.observe(seq, seq * 0.001, seq * 0.001 + 0.05)
    assert steady.jitter_s == pytest.approx(0.0, abs=1e-12)
    alternating = StreamStats()
    for seq in range(1, 2000):
        extra = 0.002 if seq % 2 else 0.0
        alternating.observe(seq, seq * 0.001, seq * 0.001 + 0.05 + extra)
    # |D| is always 2 ms, so J converges to 2 ms.
    assert alternating.jitter_s == pytest.approx(0.002, rel=1e-3)


def test_rate_over_window():
    stats = StreamStats(rate_window_s=1.0)
    for seq in range(1, 1001):
        stats.observe(seq, seq * 0.001, seq * 0.001)
    assert stats.rate_hz(1.0) == pytest.approx(1000, rel=0.01)
    assert stats.rate_hz(10.0) == 0.0


def test_rtt_percentiles_over_sliding_window():
    window = RttWindow(size=100)
    for i in range(1000):
        window.add(1.0 if i < 900 else 0.001 * (i - 899))
    p = window.percentiles_ms()
    assert p["n"] == 100
    assert p["max"] == pytest.approx(100.0)
    assert p["p50"] == pytest.approx(50.5, rel=0.02)
    with pytest.raises(ValueError):
        window.add(-1.0)


def test_heartbeat_rtt_needs_no_clock_sync():
    master, follower = HeartbeatExchange("master"), HeartbeatExchange("follower")
    offset = 1000.0  # follower clock = master clock + 1000 s
    one_way = 0.05
    hb = master.outgoing("s", now=10.0)
    follower.incoming(hb, now=10.0 + one_way + offset)
    reply = follower.outgoing("s", now=10.0 + one_way + 0.007 + offset)  # held 7 ms
    rtt = master.incoming(reply, now=10.0 + 2 * one_way + 0.007)
    assert rtt == pytest.approx(2 * one_way)
    assert master.rtt.percentiles_ms()["p50"] == pytest.approx(100.0)


def test_heartbeat_ignores_own_site_and_bogus_echo():
    master = HeartbeatExchange("master")
    assert master.incoming(Heartbeat(site="master", session_id="s", seq=1, t_send=1.0, echo_t_send=0.5), 2.0) is None
    future_echo = Heartbeat(site="follower", session_id="s", seq=1, t_send=1.0, echo_t_send=99.0)
    assert master.incoming(future_echo, 2.0) is None
    assert master.rtt.count == 0


@pytest.mark.parametrize("field, value", [("echo_t_send", math.nan), ("echo_hold_s", math.nan),
                                          ("echo_t_send", -math.inf), ("echo_hold_s", -1e9),
                                          ("echo_hold_s", math.inf)])
def test_an_absurd_echo_never_reaches_the_rtt_estimate(field, value):
    """One heartbeat with a NaN echo once made the smoothed RTT (and the TDPA tank size) NaN for good."""
    master = HeartbeatExchange("master")
    hb = master.outgoing("s", now=1.0)
    fields = dict(site="follower", session_id="s", seq=1, t_send=5.0, echo_t_send=hb.t_send, echo_hold_s=0.001)
    fields[field] = value
    assert master.incoming(Heartbeat(**fields), 1.01) is None
    assert master.rtt.count == 0 and master.rtt.smoothed_s is None
    good = Heartbeat(site="follower", session_id="s", seq=2, t_send=5.1, echo_t_send=hb.t_send, echo_hold_s=0.001)
    assert master.incoming(good, 1.02) == pytest.approx(0.019)
    assert master.rtt.smoothed_s == pytest.approx(0.019)


def test_a_round_trip_longer_than_a_minute_is_no_sample():
    master = HeartbeatExchange("master")
    master.outgoing("s", now=0.0)
    late = Heartbeat(site="follower", session_id="s", seq=1, t_send=5.0, echo_t_send=0.0, echo_hold_s=0.0)
    assert master.incoming(late, 120.0) is None and master.rtt.count == 0
