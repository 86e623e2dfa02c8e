"""follower_site.tracker_link: the tracker's samples go to the caller and out on telecath/<s>/tracker/tip."""

from __future__ import annotations

import threading
import time

from follower_site.tracker_link import TrackerLink
from sim.tracker import SimulatedTracker, TrackerConfig
from telecath.core import keys
from telecath.core.messages import TrackerSample, site_decoder_for

TIP_CM = (24.5, -3.6, 38.8)


def wait_until(predicate, timeout=10.0, what="condition"):
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.005)


def test_samples_are_returned_and_published_as_tracker_samples(zenoh_pair):
    a, b = zenoh_pair
    received: list[TrackerSample] = []
    lock = threading.Lock()
    decoder = site_decoder_for("tracker", "tip")

    def on_sample(sample):
        with lock:
            received.append(decoder.decode(sample.payload.to_bytes()))

    sub = b.declare_subscriber(keys.tracker_key("s1"), on_sample)
    config = TrackerConfig(rate_hz=100.0, latency_s=0.02, noise_mm=0.5, dropout=0.2, seed=3)
    link = TrackerLink(a, "s1", SimulatedTracker(config, "ab" * 8))
    try:
        wait_until(lambda: link._publisher.matching_status.matching, what="the subscriber to match")
        returned = []
        for i in range(1001):  # 1 s of 1 kHz ticks on a simulated clock
            returned += link.step(i * 1e-3, TIP_CM)
        assert 60 <= len(returned) <= 95  # 99 sampled and delivered by 1 s, about 20 % dropped
        assert all(s.t_send == s.t_measured + 0.02 and s.t_send <= 1.0 + 1e-9 for s in returned)
        assert all(abs(v - t) < 0.05 * 5 for s in returned for v, t in zip(s.position_cm, TIP_CM))  # 5 sigma
        wait_until(lambda: len(received) == len(returned), what="every sample published")
        with lock:
            assert received == returned
        status = link.status()
        assert status["published"] == len(returned) == status["delivered"]
        assert status["dropped"] > 0 and status["last_t_measured"] == returned[-1].t_measured
    finally:
        link.close()
        sub.undeclare()


def test_a_device_bridge_gets_no_true_tip(zenoh_pair):
    a, _ = zenoh_pair

    class Bridge:
        def __init__(self):
            self.observed = 0

        def observe(self, now, position_cm):
            self.observed += 1

        def poll(self, now):
            return [TrackerSample(session_id="", seq=1, t_send=now, t_measured=now - 0.01, position_cm=TIP_CM)]

    bridge = Bridge()
    link = TrackerLink(a, "s1", bridge)
    try:
        assert len(link.step(0.5, None)) == 1 and bridge.observed == 0
        assert link.status() == {"published": 1, "last_t_measured": 0.49}
    finally:
        link.close()
