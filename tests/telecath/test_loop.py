import pytest

from telecath.core.loop import LoopTimer


class FakeClock:
    def __init__(self):
        self.t = 0.0
        self.extra = []  # lateness added to each sleep, in order

    def __call__(self):
        return self.t

    def sleep(self, dt):
        self.t += dt + (self.extra.pop(0) if self.extra else 0.0)


def test_absolute_deadlines_do_not_drift():
    clock = FakeClock()
    timer = LoopTimer(1000, clock=clock, sleep=clock.sleep)
    clock.extra = [0.0002] * 10  # every wake-up 200 µs late
    for _ in range(11):
        timer.wait()
    # deadlines are absolute: late wake-ups do not accumulate
    assert clock.t == pytest.approx(0.010 + 0.0002)
    summary = timer.summary()
    assert summary["ticks"] == 11 and summary["overruns"] == 0


def test_overrun_skips_missed_deadlines_and_counts_them():
    clock = FakeClock()
    timer = LoopTimer(1000, clock=clock, sleep=clock.sleep)
    timer.wait()
    clock.t += 0.0055  # a tick that took 5.5 ms
    timer.wait()
    assert timer.overruns == 4
    start = clock.t
    timer.wait()
    assert clock.t - start == pytest.approx(0.0005)  # back on the original grid


def test_jitter_quantiles():
    clock = FakeClock()
    timer = LoopTimer(1000, clock=clock, sleep=clock.sleep)
    clock.extra = [0.0] * 98 + [0.0005, 0.0]
    for _ in range(101):
        timer.wait()
    summary = timer.summary()
    assert summary["period_jitter_p50_us"] <= 5.0
    assert summary["period_jitter_max_us"] == pytest.approx(500.0, abs=1)


def test_rate_must_be_positive():
    with pytest.raises(ValueError):
        LoopTimer(0)


def test_run_fixed_rate_ticks_and_runs_side_tasks_at_their_rates():
    from telecath.core.loop import Periodic, StopFlag, run_fixed_rate

    clock = FakeClock()
    timer = LoopTimer(1000, clock=clock, sleep=clock.sleep)
    ticks, side = [], []
    run_fixed_rate(timer, StopFlag(), ticks.append, [Periodic(100, side.append)], duration_s=0.1)
    assert len(ticks) == 100
    assert len(side) == 10
    assert side[1] - side[0] == pytest.approx(0.01)
    stop = StopFlag()
    stop.set()
    run_fixed_rate(timer, stop, ticks.append, [], duration_s=None)
    assert len(ticks) == 100


def test_elapsed_tick_is_the_time_since_the_last_tick_within_bounds():
    from telecath.core.loop import MAX_TICK_S, elapsed_tick

    assert elapsed_tick(None, 5.0, 0.001) == 0.001  # the first tick: one period
    assert elapsed_tick(5.0, 5.004, 0.001) == pytest.approx(0.004)  # after an overrun: the real gap
    assert elapsed_tick(5.0, 5.0, 0.001) == 1e-6  # never zero
    assert elapsed_tick(5.0, 9.0, 0.001) == MAX_TICK_S  # a stall is capped
