"""Characterization: the paper's table, units of identification, data validation."""

from importlib import resources

import pytest

from sim.catheter.characterization import (
    PAPER_K_POINT_N_PER_M,
    PAPER_SIM_POINT_MM,
    PAPER_SIM_TREND_MM,
    CharacterizationDataError,
    characterize,
    fit_trend,
    parse_loading_csv,
    simulate_tip_deflection_mm,
)
from sim.catheter.elastica import tip_deflection_m
from sim.catheter.params import CatheterParams, modulus_from_stiffness

PAPER_CSV = resources.files("sim").joinpath("data", "characterization_paper.csv").read_text()
CASE_WHERE_PAPER_SLIPPED = 8  # point-based column: paper 39.95, exact elastica 39.37


@pytest.fixture(scope="module")
def result():
    return characterize(parse_loading_csv(PAPER_CSV))


def test_point_stiffness_is_the_papers_modulus_column_in_n_per_m(result):
    for case, paper_k in zip(result.cases[1:], PAPER_K_POINT_N_PER_M):
        assert case.k_point_n_per_m == pytest.approx(paper_k, abs=1.5e-3)


def test_trend_line_with_intercept_over_eleven_points(result):
    assert result.k_trend_n_per_m == pytest.approx(3.018, abs=5e-4)
    assert result.E_trend_pa == pytest.approx(3.018 * 0.08**3 / (3 * 1.9165e-12), rel=2e-4)
    assert result.E_trend_pa == pytest.approx(268.8e6, rel=1e-3)


def test_simulated_tip_positions_reproduce_the_papers_columns(result):
    for case, paper_point, paper_trend in zip(result.cases[1:], PAPER_SIM_POINT_MM, PAPER_SIM_TREND_MM):
        assert case.sim_trend_mm == pytest.approx(paper_trend, abs=0.3)
        if case.case == CASE_WHERE_PAPER_SLIPPED:
            exact = tip_deflection_m(case.force_n, 0.08, case.k_point_n_per_m * 0.08**3 / 3) * 1e3
            assert exact == pytest.approx(39.37, abs=0.01)
            assert case.sim_point_mm == pytest.approx(exact, abs=0.1)
            assert abs(case.sim_point_mm - paper_point) > 0.5
        else:
            assert case.sim_point_mm == pytest.approx(paper_point, abs=0.3)


def test_error_column_is_loading_minus_point_simulation_in_percent_of_length(result):
    for case in result.cases[1:]:
        assert case.error_pct == pytest.approx((case.tip_loading_mm - case.sim_point_mm) / 80 * 100)
    assert result.cases[0].error_pct == 0.0


def test_rod_model_agrees_with_the_exact_elastica():
    for force, k in ((0.05, 1.968), (0.1761, 3.0181)):
        rod = simulate_tip_deflection_mm(force, k)
        exact = simulate_tip_deflection_mm(force, k, method="elastica")
        assert rod == pytest.approx(exact, abs=0.05)  # shear and extension of the rod: ~0.03 mm


def test_small_load_deflection_is_force_over_stiffness():
    # the identification's premise: for small loads delta = F / k with E = k L^3 / (3 I)
    k = 2.5
    assert simulate_tip_deflection_mm(1e-4, k, method="elastica") == pytest.approx(1e-4 / k * 1e3, rel=1e-5)
    params = CatheterParams.from_stiffness(k)
    assert params.youngs_modulus_pa == pytest.approx(modulus_from_stiffness(k, 0.08, 1.9165e-12))


def test_self_weight_adds_deflection():
    data = parse_loading_csv(PAPER_CSV)
    with_weight = characterize(data, self_weight=True)
    without = characterize(data)
    for a, b in zip(with_weight.cases[1:], without.cases[1:]):
        assert 0.1 < a.sim_point_mm - b.sim_point_mm < 0.7


def test_fit_trend_recovers_an_exact_line():
    slope, intercept = fit_trend([0.0, 0.1, 0.2], [0.0, 40.0, 80.0])
    assert slope == pytest.approx(2.5) and intercept == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize(
    "text, message",
    [
        ("weight_g,tip_unloading_mm\n1,2\n", "missing column 'tip_loading_mm'"),
        ("tip_loading_mm,tip_unloading_mm\n1,2\n", "missing column 'weight_g'"),
        ("weight_g,tip_loading_mm,tip_unloading_mm\n5,abc,3\n", "line 2: column 'tip_loading_mm': 'abc' is not a number"),
        ("weight_g,tip_loading_mm,tip_unloading_mm\n0,0,0\n-5,10,12\n", "line 3: column 'weight_g': negative weight -5"),
        ("weight_g,tip_loading_mm,tip_unloading_mm\n5,nan,3\n", "not finite"),
        ("weight_g,tip_loading_mm,tip_unloading_mm\n5,0,3\n", "positive deflection"),
        ("weight_g,tip_loading_mm,tip_unloading_mm\n", "no data rows"),
        ("", "empty file"),
        ("weight_g,tip_loading_mm,tip_unloading_mm\n0,0,0\n", "weight > 0"),
    ],
)
def test_bad_data_gives_clear_errors(text, message):
    with pytest.raises(CharacterizationDataError, match=message):
        parse_loading_csv(text)
