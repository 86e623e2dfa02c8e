import statistics
import threading
import time

import pytest

from telecath.core.errors import UserError
from transport.impairment import (
    DelayLine,
    ImpairedInlet,
    ImpairmentModel,
    ImpairmentProfile,
    ImpairmentSpec,
    load_profile,
    profile_from_flags,
)


def _run(spec: ImpairmentSpec, n: int = 20000, seed: int = 7, period: float = 0.001):
    model = ImpairmentModel(spec, seed)
    return [model.delivery_times(i * period) for i in range(n)]


def test_zero_spec_delivers_everything_once_without_delay():
    out = _run(ImpairmentSpec(), n=1000)
    assert all(times == [i * 0.001] for i, times in enumerate(out))


def test_constant_delay():
    out = _run(ImpairmentSpec(delay_s=0.05), n=100)
    assert all(times == [pytest.approx(i * 0.001 + 0.05)] for i, times in enumerate(out))


def test_bernoulli_loss_rate_and_independence():
    out = _run(ImpairmentSpec(loss=0.10))
    lost = [not t for t in out]
    assert statistics.mean(lost) == pytest.approx(0.10, abs=0.01)
    runs = _burst_lengths(lost)
    assert statistics.mean(runs) == pytest.approx(1 / 0.9, abs=0.1)


def test_gilbert_elliott_loss_has_requested_rate_and_burst_length():
    out = _run(ImpairmentSpec(loss=0.10, burst=4), n=100000)
    lost = [not t for t in out]
    assert statistics.mean(lost) == pytest.approx(0.10, abs=0.015)
    assert statistics.mean(_burst_lengths(lost)) == pytest.approx(4.0, rel=0.1)


def _burst_lengths(lost):
    runs, current = [], 0
    for flag in lost:
        if flag:
            current += 1
        elif current:
            runs.append(current)
            current = 0
    return runs


def test_jitter_without_reorder_keeps_fifo_and_spreads_delay():
    out = _run(ImpairmentSpec(delay_s=0.05, jitter_s=0.005), n=5000)
    times = [t[0] for t in out]
    assert times == sorted(times)
    delays = [t - i * 0.001 for i, t in enumerate(times)]
    assert min(delays) >= 0.05 - 3 * 0.005 - 1e-12
    assert statistics.mean(delays) > 0.05  # FIFO holding only ever adds delay


def test_jitter_with_reorder_reorders_and_has_requested_spread():
    out = _run(ImpairmentSpec(delay_s=0.05, jitter_s=0.005, reorder=True), n=5000)
    times = [t[0] for t in out]
    assert times != sorted(times)
    delays = [t - i * 0.001 for i, t in enumerate(times)]
    assert statistics.mean(delays) == pytest.approx(0.05, abs=0.0005)
    assert statistics.pstdev(delays) == pytest.approx(0.005, rel=0.1)


def test_duplication_rate():
    out = _run(ImpairmentSpec(duplicate=0.05))
    assert statistics.mean(len(t) == 2 for t in out) == pytest.approx(0.05, abs=0.01)


def test_same_seed_same_decisions_other_seed_other_decisions():
    spec = ImpairmentSpec(loss=0.2, jitter_s=0.01, delay_s=0.02, reorder=True)
    assert _run(spec, 2000, seed=1) == _run(spec, 2000, seed=1)
    assert _run(spec, 2000, seed=1) != _run(spec, 2000, seed=2)


def test_flags_apply_to_both_directions_unless_one_is_named():
    profile = profile_from_flags(delay=["50ms"], loss=["f2m:10%"], seed=3)
    m2f = profile.spec_for("master_to_follower", "command")
    f2m = profile.spec_for("follower_to_master", "feedback")
    assert m2f.delay_s == pytest.approx(0.05) and f2m.delay_s == pytest.approx(0.05)
    assert m2f.loss == 0 and f2m.loss == pytest.approx(0.10)
    assert profile.seed_for("master_to_follower", "command") != profile.seed_for("follower_to_master", "command")


@pytest.mark.parametrize("flags, message", [
    ({"delay": ["fast"]}, "--delay"),
    ({"loss": ["120%"]}, "--loss"),
    ({"loss": ["x2y:1%"]}, "unknown direction"),
    ({"burst": ["0.5"]}, "--burst"),
    ({"jitter": ["-5ms"]}, "--jitter"),
])
def test_bad_flag_values_name_the_flag(flags, message):
    with pytest.raises(UserError, match=message):
        profile_from_flags(**flags)


def test_toml_profile_per_stream(tmp_path):
    path = tmp_path / "wan.toml"
    path.write_text('seed = 9\n[both]\ndelay = "20ms"\n[master_to_follower]\nloss = "5%"\nburst = 3\n'
                    '[master_to_follower.streams.heartbeat]\ndelay = "0ms"\n')
    profile = load_profile(path)
    assert profile.seed == 9
    assert profile.spec_for("follower_to_master", "feedback").delay_s == pytest.approx(0.02)
    command = profile.spec_for("master_to_follower", "command")
    assert (command.delay_s, command.loss, command.burst) == (pytest.approx(0.02), pytest.approx(0.05), 3.0)
    heartbeat = profile.spec_for("master_to_follower", "heartbeat")
    assert heartbeat.delay_s == 0 and heartbeat.loss == pytest.approx(0.05)
    merged = profile_from_flags(delay=["m2f:70ms"], base=profile)
    assert merged.spec_for("master_to_follower", "command").delay_s == pytest.approx(0.07)
    assert merged.spec_for("master_to_follower", "command").loss == pytest.approx(0.05)


@pytest.mark.parametrize("text, message", [
    ('[both]\ndelai = "5ms"\n', "unknown field 'delai'"),
    ('[sideways]\n', "unknown section"),
    ('[both]\nloss = "lots"\n', "loss"),
    ('seed = "x"\n', "seed must be an integer"),
    ('[both\n', "invalid TOML"),
])
def test_bad_profiles_say_what_is_wrong(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(UserError, match=message):
        load_profile(path)


def test_missing_profile_file():
    with pytest.raises(UserError, match="file not found"):
        load_profile("/nonexistent/profile.toml")


def test_delay_line_delivers_in_due_order_not_before_due():
    line = DelayLine()
    got, done = [], threading.Event()
    t0 = time.monotonic()

    def deliver(item):
        got.append((item, time.monotonic()))
        if len(got) == 3:
            done.set()

    line.schedule(t0 + 0.06, deliver, "c")
    line.schedule(t0 + 0.02, deliver, "a")
    line.schedule(t0 + 0.04, deliver, "b")
    assert done.wait(2.0)
    line.close()
    assert [item for item, _ in got] == ["a", "b", "c"]
    for (item, at), due in zip(got, (0.02, 0.04, 0.06)):
        assert at >= t0 + due


def test_inlet_zero_spec_is_synchronous_and_counts():
    got = []
    inlet = ImpairedInlet(ImpairmentSpec(), 1, got.append, delay_line=None)
    inlet.push(b"x")
    assert got == [b"x"] and inlet.arrived == 1


def test_inlet_with_loss_drops_and_counts():
    got = []
    line = DelayLine()
    inlet = ImpairedInlet(ImpairmentSpec(loss=1.0), 1, got.append, delay_line=line)
    for _ in range(10):
        inlet.push(b"x")
    line.close()
    assert got == [] and inlet.dropped_by_impairment == 10


def test_profile_zero_detection():
    assert ImpairmentProfile().is_zero()
    assert not profile_from_flags(loss=["1%"]).is_zero()
