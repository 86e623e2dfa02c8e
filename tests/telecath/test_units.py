import pytest

from telecath.core.errors import UserError
from telecath.core.units import parse_duration, parse_fraction


@pytest.mark.parametrize("text, seconds", [("50ms", 0.05), ("0.2s", 0.2), ("250us", 250e-6), ("2", 2.0),
                                           ("1.5min", 90.0), (3, 3.0)])
def test_durations(text, seconds):
    assert parse_duration(text, "--x") == pytest.approx(seconds)


@pytest.mark.parametrize("text", ["fast", "-1ms", "5 parsecs", "", "nan"])
def test_bad_durations_name_the_flag(text):
    with pytest.raises(UserError, match="--delay"):
        parse_duration(text, "--delay")


@pytest.mark.parametrize("text, value", [("2%", 0.02), ("0.1", 0.1), ("100%", 1.0), ("0", 0.0)])
def test_fractions(text, value):
    assert parse_fraction(text, "--loss") == pytest.approx(value)


@pytest.mark.parametrize("text", ["150%", "-1%", "lots", "1.5"])
def test_bad_fractions(text):
    with pytest.raises(UserError, match="--loss"):
        parse_fraction(text, "--loss")
