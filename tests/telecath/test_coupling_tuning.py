"""``telecath master --coupling-tuning``: the master's coupling parameters match the follower device,
as the lockstep harness picks them (follower_site.haptics.COUPLING_PARAMS_FOR)."""

import argparse

import pytest

from follower_site.haptics import MECHANISM_PARAMS
from master_site.core import MasterCoreConfig
from master_site.site import MasterConfig
from telecath.cli import haptic_setup
from telecath.core.coupling import DEFAULT_PARAMS


def master_params(*argv: str) -> tuple:
    parser = argparse.ArgumentParser()
    haptic_setup.add_site_arguments(parser, "master")
    config, _ = haptic_setup.master_parts(parser.parse_args(argv), MasterConfig(core=MasterCoreConfig()), None)
    return config.core.coupling_params


def test_the_master_is_tuned_for_the_mechanism_by_default_as_the_follower_defaults_to_it():
    assert master_params("--coupling", "tdpa") is MECHANISM_PARAMS
    assert MECHANISM_PARAMS[0].tdpa.master_damping_long > DEFAULT_PARAMS[0].tdpa.master_damping_long


def test_a_lag_follower_gets_the_lag_tuning():
    assert master_params("--coupling", "tdpa", "--coupling-tuning", "lag") is DEFAULT_PARAMS


def test_an_unknown_tuning_is_refused_by_name():
    with pytest.raises(SystemExit):
        master_params("--coupling-tuning", "rigid")
