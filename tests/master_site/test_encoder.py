"""The master's encoder estimator (master_site/encoder.py) on quantized counts at a 1 kHz board clock,
measured beside the least-squares line through the last 30 ms of counts it replaced (reimplemented
here as the reference): that line's slope is its window middle's velocity, 15 ms of lag, which in
the haptic loop made TDPA at a 1000 N/m wall oscillate."""

import math

import numpy as np
import pytest

from master_site.encoder import EncoderEstimator
from master_site.haptic_device import TRAVEL_SLACK

T_COUNT_MM = 0.0754  # the translation axis's count (master_site/haptic_device.py)
TICK_S = 1e-3


def line_fit_30ms(ts, counts):
    """The replaced estimator: the slope of the least-squares line through the counts of the last 30 ms."""
    out = []
    for k, t in enumerate(ts):
        first = max(0, int(np.searchsorted(ts, t - 0.030, side="right")) - 1)
        tt, cc = ts[first:k + 1], counts[first:k + 1]
        out.append(np.polyfit(tt - t, cc, 1)[0] if len(tt) >= 2 else 0.0)
    return np.asarray(out, dtype=float) * T_COUNT_MM


def estimate(ts, counts):
    est = EncoderEstimator([T_COUNT_MM])
    return np.array([est.update(float(t), [int(c)])[0] for t, c in zip(ts, counts)])


def counts_of(x_mm):
    return np.round(np.asarray(x_mm) / T_COUNT_MM).astype(int)


def lag_s(velocity, truth, skip):
    """The delay (s) that best aligns an estimate with the true velocity, and the RMS error left there."""
    def misfit(shift):
        return float(np.sqrt(np.mean((velocity[skip + shift:] - truth[skip:len(truth) - shift]) ** 2)))
    best = min(range(40), key=misfit)
    return best * TICK_S, misfit(best)


@pytest.mark.parametrize("amplitude_mm,freq_hz", [(0.3, 7.0), (1.0, 3.0)])
def test_the_velocity_of_an_oscillating_handle_lags_a_few_ms_not_the_lines_15(amplitude_mm, freq_hz):
    """A contact oscillation's size and frequency at the 1000 N/m wall, counted at 75 µm: the estimate
    lags at most 8 ms (the line: 15 ms), and its error as it comes (not shifted) is under 0.3 of the peak
    speed (the line's: 0.45 at 7 Hz, 0.2 at 3 Hz) and under 0.2 once aligned (its count noise)."""
    ts = np.arange(0.0, 3.0, TICK_S)
    w = 2 * math.pi * freq_hz
    x, v = amplitude_mm * np.sin(w * ts) + 0.013, amplitude_mm * w * np.cos(w * ts)
    counts, peak = counts_of(x), amplitude_mm * w
    velocity, line = estimate(ts, counts), line_fit_30ms(ts, counts)
    lag, misfit = lag_s(velocity, v, skip=300)
    line_lag, _ = lag_s(line, v, skip=300)
    assert line_lag >= 0.014  # the reference shows the lag this test is about
    assert lag <= 0.008, lag
    assert misfit < 0.2 * peak, misfit
    error, line_error = (float(np.sqrt(np.mean((e[300:] - v[300:]) ** 2))) for e in (velocity, line))
    assert error < 0.3 * peak and error < 0.75 * line_error, (error, line_error)


@pytest.mark.parametrize("speed_mm_s", [15.0, 3.0])
def test_a_steady_speed_reads_within_an_eighth_between_counts_even_through_stalled_samples(speed_mm_s):
    """One count every 5 ms (15 mm/s) or every 25 ms (3 mm/s), sampled every 1 ms but with 1 % of the
    intervals stalled to 8 ms (a loaded host reading the board): no sample after the first 0.5 s is off
    by an eighth of the speed. A per-tick difference low-passed at 40 Hz swung by half of it."""
    rng = np.random.default_rng(3)
    ts = np.cumsum(np.where(rng.random(3000) < 0.01, 0.008, TICK_S))
    velocity = estimate(ts, counts_of(speed_mm_s * ts + 0.013))
    settled = velocity[ts > 0.5]
    assert np.max(np.abs(settled - speed_mm_s)) < 0.125 * speed_mm_s, (settled.min(), settled.max())


def test_a_handle_that_stops_reads_zero_within_a_count_period_of_its_last_count():
    """At rest the counts stop changing: the mean speed since the last edge is below one count over the
    time since, so the estimate decays to rest without a new count (the line did too, after 30 ms)."""
    ts = np.arange(0.0, 1.0, TICK_S)
    x = np.where(ts < 0.5, 15.0 * ts, 7.5) + 0.013
    velocity = estimate(ts, counts_of(x))
    assert abs(velocity[int(0.45 / TICK_S)] - 15.0) < 1.5
    after = velocity[ts > 0.5]
    assert np.all(np.abs(after) <= 15.0 * 1.1)
    assert np.all(np.abs(velocity[ts > 0.75]) < 0.3)  # 1 count over 0.25 s
    assert np.all(velocity[ts > 0.8] == 0.0)  # no edge younger than MAX_EDGE_AGE_S: at rest


def test_the_position_between_counts_follows_a_ramp_and_stays_inside_the_count_read():
    ts = np.arange(0.0, 2.0, TICK_S)
    x = 15.0 * ts + 0.013
    counts = counts_of(x)
    est = EncoderEstimator([T_COUNT_MM])
    errors = []
    for t, c, truth in zip(ts, counts, x):
        est.update(float(t), [int(c)])
        q = est.position(float(t))[0]
        assert abs(q / T_COUNT_MM - c) <= 0.5 + 1e-9  # inside the count the encoder reads
        errors.append(abs(q - truth) / T_COUNT_MM)
    settled = np.asarray(errors)[ts > 0.3]
    assert np.median(settled) < 0.1, np.median(settled)  # the raw count: 0.25 on average


def test_a_sample_no_newer_than_the_last_changes_nothing_and_bad_arguments_are_refused():
    est = EncoderEstimator([T_COUNT_MM, 0.1])
    for k in range(40):
        est.update(k * TICK_S, [k // 5, 0])
    before = est.velocity()
    assert before[0] == pytest.approx(T_COUNT_MM / 0.005, rel=0.05) and before[1] == 0.0
    assert est.update(0.0, [100, 100]) == before
    with pytest.raises(ValueError, match="expected 2 counts"):
        est.update(1.0, [1])
    with pytest.raises(ValueError, match="window_s"):
        EncoderEstimator([T_COUNT_MM], window_s=0.0)
    with pytest.raises(ValueError, match="count_sizes"):
        EncoderEstimator([0.0])


def test_with_travel_slack_the_velocity_adds_up_to_the_counts_where_a_handle_stops_short():
    """The handle at the wall: 8 mm/s, then stopped within 20 ms, still. TDPA books the master port's
    energy with the velocity and the follower's with the counts sent, so what the velocity adds up to
    past the counts is energy neither side has: after the stop the 30 ms line's integral is 1.8 counts
    off the counts, the edge fit's alone (whose only news after the stop is the 1/T bound) 2.4; with
    the simulated handle's ``travel_slack`` it is pulled back to within the count read and the slack
    (0.5 + 0.75 counts; 1.4 at most while the pull takes it back)."""
    ts = np.arange(0.0, 1.0, TICK_S)
    stop = 0.5
    x = np.where(ts < stop, 8.0 * ts, 8.0 * stop + 8.0 * np.minimum(ts - stop, 0.02) * (1 - np.minimum(ts - stop, 0.02) / 0.04))
    counts = counts_of(x + 0.013)

    def overrun(velocity):
        travel = counts[0] * T_COUNT_MM + np.cumsum(velocity) * TICK_S
        return float(np.max(np.abs(travel - counts * T_COUNT_MM)[ts > stop]) / T_COUNT_MM)

    est = EncoderEstimator([T_COUNT_MM], travel_slack=TRAVEL_SLACK)
    consistent = np.array([est.update(float(t), [int(c)])[0] for t, c in zip(ts, counts)])
    bound = 0.5 + TRAVEL_SLACK + 0.25
    assert overrun(consistent) < bound
    assert overrun(line_fit_30ms(ts, counts)) > bound and overrun(estimate(ts, counts)) > bound
    assert np.all(np.abs(consistent[ts > stop + 0.1]) < 0.5)  # at rest, within 0.5 mm/s
    with pytest.raises(ValueError, match="travel_slack"):
        EncoderEstimator([T_COUNT_MM], travel_slack=-1.0)
