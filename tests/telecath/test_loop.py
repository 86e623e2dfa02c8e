import pytest

from telecath.core.loop import LoopTimer, histogram_quantile_us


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


def test_a_windows_quantiles_come_from_two_histogram_snapshots():
    clock = FakeClock()
    timer = LoopTimer(1000, clock=clock, sleep=clock.sleep, spin_s=0.0)
    clock.extra = [0.0] * 200  # a quiet first window
    for _ in range(201):
        timer.wait()
    first = timer.summary()["period_jitter_histogram"]
    clock.extra = [0.0003, 0.0, 0.0, 0.0] * 50  # then every fourth wake-up 300 µs late: half the periods off
    for _ in range(200):
        timer.wait()
    later = timer.summary()["period_jitter_histogram"]
    assert histogram_quantile_us(first, (), 0.99) == 5.0
    assert 300.0 <= histogram_quantile_us(later, first, 0.99) <= 330.0  # the second window alone (10 % groups)
    assert histogram_quantile_us(later, first, 0.45) == 5.0
    assert histogram_quantile_us(later, first, 0.55) >= 300.0
    assert histogram_quantile_us(later, (), 0.70) == 5.0  # since the start: a quarter of the periods off
    assert histogram_quantile_us(later, (), 0.80) >= 300.0
    assert histogram_quantile_us(later, later, 0.99) is None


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


# ---------------------------------------------------------------- loop tuning (issue 13 item 7)
import gc
import os

from telecath.core.errors import UserError
from telecath.core.loop import (
    GC_GEN1_EVERY,
    LoopTuning,
    Periodic,
    StopFlag,
    YoungCollector,
    deferred_gc,
    loop_tuning,
    run_fixed_rate,
    set_loop_tuning,
    tuned_loop_thread,
)


class TickingClock(FakeClock):
    """A fake clock that also advances by ``step`` on every read, as a busy-wait needs."""

    def __init__(self, step=1e-6):
        super().__init__()
        self.step = step
        self.reads = 0
        self.sleeps = []

    def __call__(self):
        self.reads += 1
        self.t += self.step
        return self.t

    def sleep(self, dt):
        self.sleeps.append(dt)
        super().sleep(dt)


def test_spin_sleeps_short_of_the_deadline_then_busy_waits_onto_it():
    clock = TickingClock(step=1e-6)
    timer = LoopTimer(1000, clock=clock, sleep=clock.sleep, spin_s=100e-6)
    first = timer.wait()
    reads = clock.reads
    now = timer.wait()
    deadline = first + 0.001
    assert clock.sleeps == [pytest.approx(0.001 - 100e-6 - 1e-6, abs=1e-9)]  # woke 100 µs early (+1 read)
    assert clock.reads - reads > 50  # ... and spun on the clock for the rest
    assert deadline <= now < deadline + 3e-6  # the tick starts on the deadline, not before
    assert timer.summary()["period_jitter_max_us"] <= 5.0


def test_spin_after_a_late_wake_up_returns_at_once():
    clock = TickingClock(step=1e-6)
    clock.extra = [500e-6]  # the sleep overshoots past the deadline
    timer = LoopTimer(1000, clock=clock, sleep=clock.sleep, spin_s=100e-6)
    timer.wait()
    reads = clock.reads
    timer.wait()
    assert clock.reads - reads <= 4  # entry, the one spin check, the tick start: no spinning


def test_no_spin_sleeps_all_the_way_as_before():
    clock = FakeClock()
    timer = LoopTimer(1000, clock=clock, sleep=clock.sleep, spin_s=0.0)
    timer.wait()
    timer.wait()
    assert clock.t == pytest.approx(0.001)


def test_spin_must_be_shorter_than_the_period():
    with pytest.raises(ValueError):
        LoopTimer(1000, spin_s=0.001)
    with pytest.raises(ValueError):
        LoopTimer(1000, spin_s=-1e-6)


def test_timer_takes_its_spin_from_the_process_tuning():
    previous = set_loop_tuning(LoopTuning(spin_s=70e-6))
    try:
        assert loop_tuning().spin_s == 70e-6
        assert LoopTimer(1000).spin_s == 70e-6
        assert LoopTimer(1000, spin_s=0.0).spin_s == 0.0  # an explicit one wins
    finally:
        assert set_loop_tuning(previous).spin_s == 70e-6
    assert LoopTimer(1000).spin_s == 0.0  # the library default: off


def test_tuning_fields_are_checked():
    for bad in (dict(gc_hz=0), dict(spin_s=-1e-6), dict(cpu=-1), dict(rt_priority=0), dict(rt_priority=100),
                dict(rt_io_priority=10), dict(rt_priority=10, rt_io_priority=10)):
        with pytest.raises(ValueError):
            LoopTuning(**bad)


@pytest.fixture
def gc_as_usual():
    """Leave the collector as pytest had it, whatever a test did."""
    was_enabled = gc.isenabled()
    yield
    gc.unfreeze()
    (gc.enable if was_enabled else gc.disable)()


def _gc_run(tuning, seconds=1.0, tick=None):
    clock = FakeClock()
    timer = LoopTimer(1000, clock=clock, sleep=clock.sleep, spin_s=0.0)
    seen, collections = [], []

    def on_gc(phase, info):
        if phase == "start" and seen:
            collections.append(info["generation"])

    def record(now):
        seen.append((gc.isenabled(), gc.get_freeze_count() > 0))
        if tick is not None:
            tick(now)

    gc.callbacks.append(on_gc)
    try:
        run_fixed_rate(timer, StopFlag(), record, [], duration_s=seconds, tuning=tuning)
    finally:
        gc.callbacks.remove(on_gc)
    return seen, collections


def test_gc_is_frozen_and_off_during_the_loop_and_restored_after(gc_as_usual):
    gc.enable()
    assert gc.get_freeze_count() == 0
    seen, collections = _gc_run(LoopTuning(gc=True, gc_hz=10.0))
    assert seen and all(s == (False, True) for s in seen)  # every tick: automatic gc off, start-up frozen
    # only the side task's collections, 10 a second: generation 0, every 10th also generation 1, never 2
    assert collections == [0] * (GC_GEN1_EVERY - 1) + [1]
    assert gc.isenabled() and gc.get_freeze_count() == 0


def test_gc_left_alone_without_the_toggle(gc_as_usual):
    gc.enable()
    seen, _ = _gc_run(LoopTuning(gc=False))
    assert all(s == (True, False) for s in seen)
    assert gc.isenabled()


def test_gc_restored_when_the_tick_raises_and_stays_off_if_it_was(gc_as_usual):
    def boom(now):
        raise RuntimeError("tick failed")

    gc.enable()
    with pytest.raises(RuntimeError):
        _gc_run(LoopTuning(gc=True), tick=boom)
    assert gc.isenabled() and gc.get_freeze_count() == 0
    gc.disable()
    _gc_run(LoopTuning(gc=True), seconds=0.01)
    assert not gc.isenabled() and gc.get_freeze_count() == 0


def test_run_fixed_rate_takes_gc_from_the_process_tuning(gc_as_usual):
    gc.enable()
    previous = set_loop_tuning(LoopTuning(gc=True))
    try:
        seen, _ = _gc_run(None, seconds=0.01)
    finally:
        set_loop_tuning(previous)
    assert all(s == (False, True) for s in seen)


def test_young_collector_pattern_and_deferred_gc_task():
    gens = []
    collector = YoungCollector(collect=lambda g: gens.append(g) or 0)
    for i in range(2 * GC_GEN1_EVERY):
        collector(i)
    assert gens == ([0] * (GC_GEN1_EVERY - 1) + [1]) * 2
    with deferred_gc(False) as task:
        assert task is None


def test_gc_side_task_runs_after_the_tick():
    # run_fixed_rate puts the collector after the site's own side tasks: never before the tick's work
    order = []
    clock = FakeClock()
    timer = LoopTimer(1000, clock=clock, sleep=clock.sleep, spin_s=0.0)
    import telecath.core.loop as loop_module

    real = loop_module.YoungCollector.__call__
    try:
        loop_module.YoungCollector.__call__ = lambda self, now: order.append("gc")
        run_fixed_rate(timer, StopFlag(), lambda now: order.append("tick"),
                       [Periodic(1000, lambda now: order.append("side"))], duration_s=0.0015,
                       tuning=LoopTuning(gc=True))
    finally:
        loop_module.YoungCollector.__call__ = real
        gc.unfreeze()
        gc.enable()
    assert order[:3] == ["tick", "side", "gc"]


# ---------------------------------------------------------------- CPU affinity and SCHED_FIFO
def test_rt_priority_not_permitted_is_a_one_line_user_error(monkeypatch):
    def refuse(pid, policy, param):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    with pytest.raises(UserError) as err:
        with tuned_loop_thread(LoopTuning(rt_priority=50)):
            pytest.fail("the loop must not start")
    text = str(err.value)
    assert "--rt-priority 50" in text and "not permitted" in text and "\n" not in text
    assert err.value.__suppress_context__  # no chained traceback from the PermissionError


def test_rt_priority_other_os_error_and_no_platform_support(monkeypatch):
    def invalid(pid, policy, param):
        raise OSError(22, "Invalid argument")

    monkeypatch.setattr(os, "sched_setscheduler", invalid)
    with pytest.raises(UserError, match="--rt-priority 10: cannot set SCHED_FIFO: Invalid argument"):
        with tuned_loop_thread(LoopTuning(rt_priority=10)):
            pass
    monkeypatch.delattr(os, "sched_setscheduler")
    with pytest.raises(UserError, match="--rt-priority 10: .*not supported"):
        with tuned_loop_thread(LoopTuning(rt_priority=10)):
            pass


def test_rt_priority_sets_fifo_on_this_thread_and_restores_it(monkeypatch):
    calls = []
    monkeypatch.setattr(os, "sched_setscheduler", lambda pid, policy, param: calls.append((pid, policy, param)))
    monkeypatch.setattr(os, "sched_getscheduler", lambda pid: os.SCHED_OTHER)
    monkeypatch.setattr(os, "sched_getparam", lambda pid: os.sched_param(0))
    with tuned_loop_thread(LoopTuning(rt_priority=40)):
        assert len(calls) == 1
    (pid, policy, param), (_, back, back_param) = calls
    assert pid == 0 and policy == os.SCHED_FIFO | os.SCHED_RESET_ON_FORK and param.sched_priority == 40
    assert back == os.SCHED_OTHER and back_param.sched_priority == 0


def _fake_threads(monkeypatch, tids, me):
    import telecath.core.loop as loop_module

    monkeypatch.setattr(os, "listdir", lambda path: [str(t) for t in tids] if path == "/proc/self/task" else [])
    monkeypatch.setattr(loop_module.threading, "get_native_id", lambda: me)
    monkeypatch.setattr(os, "sched_getscheduler", lambda pid: os.SCHED_OTHER)
    monkeypatch.setattr(os, "sched_getparam", lambda pid: os.sched_param(0))


def test_rt_io_priority_sets_the_other_threads_and_restores_them(monkeypatch):
    calls = []
    _fake_threads(monkeypatch, [100, 101, 102], me=100)
    monkeypatch.setattr(os, "sched_setscheduler",
                        lambda pid, policy, param: calls.append((pid, policy, param.sched_priority)))
    with tuned_loop_thread(LoopTuning(rt_priority=40, rt_io_priority=30)):
        fifo = os.SCHED_FIFO | os.SCHED_RESET_ON_FORK
        assert calls == [(0, fifo, 40), (101, fifo, 30), (102, fifo, 30)]  # not the loop thread (100) again
    assert calls[3:] == [(101, os.SCHED_OTHER, 0), (102, os.SCHED_OTHER, 0), (0, os.SCHED_OTHER, 0)]


def test_rt_io_priority_refused_is_a_user_error_and_undoes_the_rest(monkeypatch):
    calls = []
    _fake_threads(monkeypatch, [100, 101, 102], me=100)

    def setter(pid, policy, param):
        if pid == 102 and policy != os.SCHED_OTHER:
            raise PermissionError(1, "Operation not permitted")
        calls.append((pid, policy))

    monkeypatch.setattr(os, "sched_setscheduler", setter)
    with pytest.raises(UserError, match="--rt-io-priority 30: not permitted") as err:
        with tuned_loop_thread(LoopTuning(rt_priority=40, rt_io_priority=30)):
            pytest.fail("the loop must not start")
    assert "\n" not in str(err.value)
    fifo = os.SCHED_FIFO | os.SCHED_RESET_ON_FORK
    assert calls == [(0, fifo), (101, fifo), (101, os.SCHED_OTHER), (0, os.SCHED_OTHER)]


def test_rt_io_priority_skips_a_thread_that_ended(monkeypatch):
    calls = []
    _fake_threads(monkeypatch, [100, 101], me=100)

    def setter(pid, policy, param):
        if pid == 101:
            raise ProcessLookupError(3, "No such process")
        calls.append(pid)

    monkeypatch.setattr(os, "sched_setscheduler", setter)
    with tuned_loop_thread(LoopTuning(rt_priority=40, rt_io_priority=30)):
        pass
    assert calls == [0, 0]


def test_cpu_pin_errors_are_user_errors(monkeypatch):
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1})
    with pytest.raises(UserError, match=r"--cpu 5: not a CPU this process may use \(allowed: 0,1\)"):
        with tuned_loop_thread(LoopTuning(cpu=5)):
            pass

    def refuse(pid, cpus):
        raise OSError(22, "Invalid argument")

    monkeypatch.setattr(os, "sched_setaffinity", refuse)
    with pytest.raises(UserError, match="--cpu 1: cannot pin the loop thread: Invalid argument"):
        with tuned_loop_thread(LoopTuning(cpu=1)):
            pass
    monkeypatch.delattr(os, "sched_getaffinity")
    with pytest.raises(UserError, match="--cpu 1: .*not supported"):
        with tuned_loop_thread(LoopTuning(cpu=1)):
            pass


def test_cpu_pin_and_priority_are_undone_in_reverse_even_on_error(monkeypatch):
    calls = []
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1})
    monkeypatch.setattr(os, "sched_setaffinity", lambda pid, cpus: calls.append(("cpu", set(cpus))))
    monkeypatch.setattr(os, "sched_getscheduler", lambda pid: os.SCHED_OTHER)
    monkeypatch.setattr(os, "sched_getparam", lambda pid: os.sched_param(0))
    monkeypatch.setattr(os, "sched_setscheduler", lambda pid, policy, param: calls.append(("sched", policy)))
    with pytest.raises(RuntimeError):
        with tuned_loop_thread(LoopTuning(cpu=1, rt_priority=5)):
            raise RuntimeError("loop failed")
    assert calls == [("cpu", {1}), ("sched", os.SCHED_FIFO | os.SCHED_RESET_ON_FORK),
                     ("sched", os.SCHED_OTHER), ("cpu", {0, 1})]

    # priority refused after the pin: the pin is undone too
    calls.clear()

    def refuse(pid, policy, param):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    with pytest.raises(UserError):
        with tuned_loop_thread(LoopTuning(cpu=1, rt_priority=5)):
            pass
    assert calls == [("cpu", {1}), ("cpu", {0, 1})]


# ---------------------------------------------------------------- the site flags
def _site_args(*flags, command="master"):
    from telecath.cli import build_parser

    return build_parser(command).parse_args([command, *flags])


def test_site_loop_flags_defaults_and_values():
    from telecath.cli.loop_flags import SITE_TUNING, tuning_from_args

    assert tuning_from_args(_site_args(), 1000.0) == SITE_TUNING
    cpu = min(os.sched_getaffinity(0))
    tuning = tuning_from_args(_site_args("--no-gc-freeze", "--spin-us", "0", "--cpu", str(cpu),
                                         "--rt-priority", "40"), 1000.0)
    assert tuning == LoopTuning(gc=False, spin_s=0.0, cpu=cpu, rt_priority=40)
    tuning = tuning_from_args(_site_args("--rt-priority", "40", "--rt-io-priority", "30"), 1000.0)
    assert (tuning.rt_priority, tuning.rt_io_priority) == (40, 30)
    assert tuning_from_args(_site_args("--gc-freeze", "--spin-us", "120"), 1000.0).spin_s == pytest.approx(120e-6)


@pytest.mark.parametrize("flags, rate, fragments", [
    (["--spin-us", "abc"], 1000.0, ["--spin-us", "expected a number", "'abc'"]),
    (["--spin-us", "-5"], 1000.0, ["--spin-us", "0 or more"]),
    (["--spin-us", "1000"], 1000.0, ["--spin-us", "below the loop period (1000 µs at 1000 Hz)"]),
    (["--spin-us", "300"], 5000.0, ["--spin-us", "200 µs at 5000 Hz"]),
    (["--spin-us", "nan"], 1000.0, ["--spin-us", "finite"]),
    (["--cpu", "x"], 1000.0, ["--cpu", "whole number"]),
    (["--cpu", "-1"], 1000.0, ["--cpu", ">= 0"]),
    (["--cpu", "4096"], 1000.0, ["--cpu 4096", "not a CPU this process may use"]),
    (["--rt-priority", "0"], 1000.0, ["--rt-priority", "1-99"]),
    (["--rt-priority", "100"], 1000.0, ["--rt-priority", "1-99"]),
    (["--rt-priority", "high"], 1000.0, ["--rt-priority", "whole number", "'high'"]),
    (["--rt-io-priority", "20"], 1000.0, ["--rt-io-priority", "without --rt-priority"]),
    (["--rt-priority", "20", "--rt-io-priority", "20"], 1000.0, ["--rt-io-priority", "below it"]),
    (["--rt-priority", "20", "--rt-io-priority", "0"], 1000.0, ["--rt-io-priority", "1-99"]),
])
def test_site_loop_flag_errors(flags, rate, fragments):
    from telecath.cli.loop_flags import tuning_from_args

    with pytest.raises(UserError) as err:
        tuning_from_args(_site_args(*flags, command="follower"), rate)
    for fragment in fragments:
        assert fragment in str(err.value)


def test_site_loop_flag_error_is_one_line_on_the_command_line(capsys):
    import sys

    from telecath.cli import main

    interval = sys.getswitchinterval()
    try:
        assert main(["master", "--rt-priority", "0"]) == 2
    finally:
        sys.setswitchinterval(interval)  # the site sets its own before it parses the loop flags
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["telecath: error: --rt-priority: must be 1-99, got '0'"]


def test_a_schedule_keeps_its_grid_and_resynchronizes_after_a_long_tick():
    from telecath.core.loop import Schedule

    schedule = Schedule(0.01)
    due = [t for t in (0.0, 0.004, 0.0105, 0.019, 0.0201, 0.075, 0.08, 0.0851) if schedule.due(t)]
    # on the grid 0, 0.01, 0.02 (a late tick does not shift it); after 0.075 the grid restarts there
    assert due == [0.0, 0.0105, 0.0201, 0.075, 0.0851]
