"""The mechanism follower in a vessel: handler + feeder (simulated board), the live catheter model
against :mod:`sim.vessel`, and the sensors that read its loads (``--wall vessel``).

One builder for the follower site and the lockstep harness, so both run the same parts.
"""

from __future__ import annotations

from follower_site.load_cell import ForceSensors, SensingConfig
from follower_site.mechanism_device import SIM_START, MechanismConfig, MechanismFollowerDevice
from follower_site.mcu_sim import McuSim
from follower_site.rod_worker import InlineRod, LiveCatheter, RodWorkerProcess
from telecath.core.errors import UserError
from telecath.core.units import parse_positive_float

ROD_MODES = ("process", "inline", "off")  # a worker process, stepped on the caller's clock, tip map only


def vessel_environment(wall_mm: float, stiffness_n_per_m: float, friction: float | None = None):
    """The vessel with its end wall at follower T ``wall_mm`` (the tip, knob neutral, touches it there)."""
    from sim.vessel import VesselEnvironment, VesselWall

    wall = VesselWall(position_mm=wall_mm, stiffness_n_per_m=stiffness_n_per_m,
                      **({} if friction is None else {"friction_coefficient": friction}))
    return VesselEnvironment(wall=wall)


def check_rigid_shaft(shaft_play_t: str | None, shaft_play_r: str | None) -> None:
    """UserError unless ``--shaft-play-t/-r`` (their raw values, None: not given) leave the shaft rigid:
    with ``--wall vessel`` the load cell reads the catheter's loads through the shaft, and a play there
    would need a slip model of the grippers (the force while the feeder crosses the slack), which the
    vessel does not have. Not silently rigid: the combination is refused."""
    for flag, raw in (("--shaft-play-t", shaft_play_t), ("--shaft-play-r", shaft_play_r)):
        if raw is not None and parse_positive_float(raw, flag, strict=False) != 0:
            raise UserError(f"{flag} {raw}: --wall vessel runs a rigid shaft (the load cell reads the tip "
                            f"through it; no slip model for a play); give {flag} 0 or leave it out")


def live_catheter(environment, rod: str = "process", tip_rate_hz: float = 250.0,
                  shaft_play=(0.0, 0.0)) -> LiveCatheter:
    """The follower's catheter model: the shipped tip map plus the rod (``rod``: one of ROD_MODES).
    shaft_play: the transmission's (T mm, R deg) play; rigid by default, so the load cell's force path
    has no backlash."""
    if rod not in ROD_MODES:
        raise ValueError(f"rod: expected one of {ROD_MODES}, got {rod!r}")
    from follower_site.catheter_sim import CatheterSim
    from sim.catheter.transmission import TransmissionParams
    from sim.tip_map_data import load_default_tip_map

    tip_map, info = load_default_tip_map()
    sim = CatheterSim(tip_map, rate_hz=tip_rate_hz, map_info=info, transmission=TransmissionParams.of(*shaft_play))
    worker = {"process": RodWorkerProcess, "inline": InlineRod}.get(rod)
    return LiveCatheter(sim, environment, worker(environment.wall) if worker is not None else None)


def vessel_mechanism(catheter: LiveCatheter, config: MechanismConfig | None = None, seed: int = 0,
                     sensing: SensingConfig | None = None) -> MechanismFollowerDevice:
    """The mechanism (homed) whose sensors read ``catheter``'s loads."""
    config = config or MechanismConfig.consistent()
    sensing = sensing or SensingConfig(seed=seed)
    device = MechanismFollowerDevice(config, McuSim(config.mcu_config(), initial=SIM_START), loads=catheter,
                                     sensors=ForceSensors(sensing))
    device.home()
    return device
