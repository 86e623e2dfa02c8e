"""The soak's memory figures (telecath/experiments/soak.py): growth after the warm-up and the series
that tells a leak (a steady climb) from a high-water mark (a step that stays)."""

from telecath.experiments.soak import ProcessMemory


def test_growth_counts_from_the_first_sample_after_the_warm_up():
    memory = ProcessMemory("recorder", 1, [(0.0, 40e6), (30.0, 60e6), (60.0, 61e6), (90.0, 63e6)])
    assert memory.growth_mb(after_s=30.0) == 3.0
    assert memory.growth_mb(after_s=90.0) is None  # one sample is no growth


def test_the_series_keeps_about_thirty_points_and_always_the_last():
    climb = ProcessMemory("recorder", 1, [(i * 5.0, 50e6 + i * 1e5) for i in range(362)])
    series = climb.series_mb()
    assert 30 <= len(series) <= 32
    assert series[0] == (0.0, 50.0) and series[-1] == (1805.0, 86.1)
    assert [t for t, _ in series] == sorted(t for t, _ in series)
    assert ProcessMemory("dashboard", 2, []).series_mb() == []
