"""Two minutes of the soak (benchmarks/soak.py runs the 30-minute one, issue 13 item 9): both sites
at 1 kHz over 50 ms delay and 10 % Gilbert–Elliott loss with a dashboard and a recorder attached.

Asserted: nothing grows (resident memory of every process after the warm-up, with a looser bound
than the benchmark's 10 MB: two minutes include more of the start-up's own growth) and nothing gets
stuck (both sites ENGAGED at every sample, no HOLD, no feeder fault). The follower's watchdog is 500 ms here, not 100 ms,
so a host stall of a loaded CI box (a HOLD by design, tests/faults/) does not count as a soak
failure. The loop p99 of the first and last windows is printed, not asserted: on a shared box it
measures the neighbours (the benchmark compares it on a quiet machine).
"""

from __future__ import annotations

import pytest

from telecath.experiments.soak import SoakConfig, run_soak

pytestmark = [pytest.mark.integration, pytest.mark.slow]

RSS_GROWTH_LIMIT_MB = 20.0


def test_two_minutes_of_impaired_teleoperation_grow_nothing_and_never_hold(tmp_path):
    config = SoakConfig(duration_s=120.0, warmup_s=30.0, window_s=30.0, sample_s=2.0, watchdog="500ms")
    report = run_soak(config, tmp_path)
    result = report.to_dict()
    print(f"\nsoak 2 min: RSS growth {result['rss_growth_mb']} MB, end {result['rss_mb_end']} MB; "
          f"loop p99 {result['loop_p99_us']}; holds {result['holds']}; overruns {result['overruns']}; "
          f"loss {result['link_loss']}")
    assert set(result["rss_growth_mb"]) == {"master", "follower", "recorder", "dashboard"}
    for name, growth in result["rss_growth_mb"].items():
        assert growth is not None and growth < RSS_GROWTH_LIMIT_MB, (name, growth)
    # no HOLD at all: the feeder's desync on a loaded host (ticks of 4-7 ms) is fixed (docs/follower.md)
    assert result["hold_reasons"] == [] and result["feeder_faults"] == [], result
    assert result["not_engaged_samples"] == {"master": 0, "follower": 0}, result
    # the impairment was really there: the loss measured on the command stream is about the 10 % asked
    assert 0.05 < result["link_loss"]["follower"]["master/command"] < 0.15, result["link_loss"]
    assert (tmp_path / "soak.mcap").stat().st_size > 0
