"""Catheter physics: Cosserat-rod statics and BDF-alpha dynamics of the two-tendon
ablation catheter, the knob's dead zone and hysteresis, kinematics and characterization.

SI units inside the physics; mm, deg and cm at the kinematics interfaces. See
``docs/catheter.md`` for the equations and the parameter choices.
"""

from sim.catheter.characterization import (
    CharacterizationDataError,
    CharacterizationResult,
    LoadingData,
    characterize,
    fit_trend,
    parse_loading_csv,
    point_stiffness,
    simulate_tip_deflection_mm,
)
from sim.catheter.dynamics import CatheterDynamics, RodDynamicState, bdf_alpha_coefficients
from sim.catheter.elastica import cantilever_tip, tip_deflection_m
from sim.catheter.kinematics import (
    DEFAULT_FRAME,
    CatheterKinematics,
    FollowerFrame,
    TipPose,
    pose_from_rod,
    rod_solution,
)
from sim.catheter.knob import (
    DEFAULT_KNOB,
    KnobParams,
    KnobSweep,
    fit_knob_params,
    knob_for_tip_angle,
    knob_params_from_mapping,
    knob_step,
    knob_sweep,
    loading_curve,
)
from sim.catheter.params import (
    CatheterParameterError,
    CatheterParams,
    RodLoads,
    modulus_from_stiffness,
    stiffness_from_modulus,
)
from sim.catheter.rod import StaticSolution, solve_static
from sim.catheter.runtime import CatheterWorker, TipMap, WorkerSample, load_knob_params

__all__ = [
    "CatheterDynamics",
    "CatheterKinematics",
    "CatheterParameterError",
    "CatheterParams",
    "CatheterWorker",
    "CharacterizationDataError",
    "CharacterizationResult",
    "DEFAULT_FRAME",
    "DEFAULT_KNOB",
    "FollowerFrame",
    "KnobParams",
    "KnobSweep",
    "LoadingData",
    "RodDynamicState",
    "RodLoads",
    "StaticSolution",
    "TipMap",
    "TipPose",
    "WorkerSample",
    "bdf_alpha_coefficients",
    "cantilever_tip",
    "characterize",
    "fit_knob_params",
    "fit_trend",
    "knob_for_tip_angle",
    "knob_params_from_mapping",
    "knob_step",
    "knob_sweep",
    "load_knob_params",
    "loading_curve",
    "modulus_from_stiffness",
    "parse_loading_csv",
    "point_stiffness",
    "pose_from_rod",
    "rod_solution",
    "simulate_tip_deflection_mm",
    "solve_static",
    "stiffness_from_modulus",
    "tip_deflection_m",
]
