"""Site flags for haptics (``--coupling``, the simulated hand, the tissue wall, ``--trace``),
shared by ``telecath master|follower`` and the experiments that start them.

Without these flags a site runs exactly as before (scripted master, lag follower, direct
coupling with no force sources).
"""

from __future__ import annotations

import argparse
import dataclasses

from follower_site.haptics import COUPLING_PARAMS_FOR, TRACE_FIELDS, ContactFollowerDevice, FollowerHaptics
from follower_site.sim_device import LagFollowerDevice
from master_site.haptic_device import HapticMasterDevice
from master_site.haptics import MASTER_TRACE_FIELDS
from sim.operator import ContactScript, ImpedanceOperator
from sim.tissue import ContactEnvironment, TissueWall, parse_wall_position, parse_wall_stiffness
from telecath.core.coupling import COUPLING_KINDS
from telecath.core.errors import UserError
from telecath.core.units import parse_positive_float

HAND_SCRIPTS = ("contact",)
WALL_KINDS = ("tissue", "vessel")
WALL_DEVICE = {"tissue": "lag", "vessel": "mechanism"}  # the follower device each wall is modelled on
SITE_ROD_MODES = ("process", "off")  # follower_site.vessel_device.ROD_MODES less inline (lockstep only)
DEFAULT_WALL_STIFFNESS = 1000.0


def add_site_arguments(parser: argparse.ArgumentParser, name: str) -> None:
    g = parser.add_argument_group("haptics")
    g.add_argument("--coupling", choices=COUPLING_KINDS, default="direct",
                   help="bilateral coupling at this port: direct (no passivity control), wave, tdpa (default direct)")
    g.add_argument("--trace", metavar="FILE.npz", help="write a per-tick trace (experiments)")
    if name == "master":
        g.add_argument("--hand", choices=HAND_SCRIPTS,
                       help="simulate the physical master (inertia, friction, motor limits, encoders) held by an "
                            "impedance hand following this script, instead of --operator")
        g.add_argument("--contact-at", default="10", metavar="MM",
                       help="--hand contact: distance from the start to the wall, master mm (default 10)")
        g.add_argument("--rate-limit", action="store_true",
                       help="limit the setpoint rate to the follower's speed limits")
        g.add_argument("--coupling-tuning", choices=tuple(COUPLING_PARAMS_FOR), default="mechanism",
                       help="the follower device the coupling's parameters are tuned for: mechanism (default, the "
                            "follower's default device: tdpa's master damping rises to 25 N s/m towards a 1 s round "
                            "trip, to pay for the introducer friction) or lag (5 N s/m throughout)")
    else:
        g.add_argument("--wall", choices=WALL_KINDS,
                       help="simulate a wall: tissue (on the joint; needs --follower-device lag) or vessel (the live "
                            "catheter model against the vessel's end wall with introducer friction, sensed by the "
                            "load cell; needs --follower-device mechanism) (default: none)")
        g.add_argument("--wall-stiffness", metavar="N/M",
                       help=f"--wall: its stiffness, 100 to 2000 N/m (default {DEFAULT_WALL_STIFFNESS:g})")
        g.add_argument("--wall-position", default="10", metavar="MM", help="the wall's follower T (default 10 mm)")
        g.add_argument("--rod", choices=SITE_ROD_MODES,
                       help="--wall vessel: process (the live rod model in a worker process; the tip map stands in "
                            "when it falls behind) or off (the tip map only) (default process)")


def master_parts(args: argparse.Namespace, config, device):
    """(config, device) with the coupling, trace and simulated hand applied."""
    core = dataclasses.replace(config.core, coupling=args.coupling, coupling_params=COUPLING_PARAMS_FOR[args.coupling_tuning],
                               rate_limit=args.rate_limit or args.hand is not None)
    config = dataclasses.replace(config, core=core, record_trace=bool(args.trace))
    if args.hand == "contact":
        wall = parse_wall_position(args.contact_at, "--contact-at")
        device = HapticMasterDevice(ImpedanceOperator(ContactScript(wall_mm=wall)))
    return config, device


def check_wall_device(wall: str | None, device_kind: str) -> None:
    """UserError unless the follower device ``device_kind`` (--follower-device) can meet ``wall`` (--wall)."""
    if wall is not None and WALL_DEVICE[wall] != device_kind:
        raise UserError(f"--wall {wall}: needs --follower-device {WALL_DEVICE[wall]}, got {device_kind} "
                        f"(tissue: a joint-space wall on the lag follower; vessel: the catheter in the mechanism)")


def follower_device(args: argparse.Namespace, limits):
    """The lag follower, the lag follower against a tissue wall (``--wall tissue``), or the mechanism
    whose live catheter meets the vessel (``--wall vessel``, homed)."""
    if args.wall is None:
        if args.wall_stiffness is not None or args.rod is not None:
            raise UserError(f"{'--wall-stiffness' if args.wall_stiffness is not None else '--rod'}: "
                            "needs --wall tissue or --wall vessel")
        return LagFollowerDevice(limits=limits)
    check_wall_device(args.wall, getattr(args, "follower_device", "lag"))
    position = parse_wall_position(args.wall_position, "--wall-position")
    stiffness = parse_wall_stiffness(args.wall_stiffness or repr(DEFAULT_WALL_STIFFNESS))
    if args.wall == "tissue":
        if args.rod is not None:
            raise UserError("--rod: the live rod runs with --wall vessel only")
        wall = TissueWall(position_mm=position, stiffness_n_per_m=stiffness)
        return ContactFollowerDevice(ContactEnvironment(wall=wall), limits=limits)
    # start-up: the vessel, the rod worker and the mechanism load only for --wall vessel
    from follower_site import mechanism_device
    from follower_site.vessel_device import check_rigid_shaft, live_catheter, vessel_environment, vessel_mechanism

    check_rigid_shaft(getattr(args, "shaft_play_t", None), getattr(args, "shaft_play_r", None))
    tip_rate = parse_positive_float(args.tip_rate, "--tip-rate", strict=False)
    if tip_rate == 0:
        raise UserError("--tip-rate: --wall vessel needs the catheter model (a rate > 0)")
    config = mechanism_device.config_from_args(args, limits)
    catheter = live_catheter(vessel_environment(position, stiffness), rod=args.rod or "process",
                             tip_rate_hz=tip_rate)
    try:
        return vessel_mechanism(catheter, config=config)
    except BaseException:
        catheter.close()
        raise


def follower_catheter(args: argparse.Namespace, device):
    """The site's catheter model: the mechanism's live catheter with --wall vessel, else --tip-rate's."""
    from follower_site import catheter_sim
    from follower_site.rod_worker import LiveCatheter

    loads = getattr(device, "loads", None)
    return loads if isinstance(loads, LiveCatheter) else catheter_sim.from_args(args)


def follower_haptics(args: argparse.Namespace, device, rate_hz: float):
    """The coupling's follower port planned for this device's servo (None: direct with no trace)."""
    if args.coupling == "direct" and not args.trace:
        return None
    return FollowerHaptics.for_device(args.coupling, device, rate_hz, record=bool(args.trace))


def write_trace(args: argparse.Namespace, node) -> None:
    """Write the site's trace (``--trace``) as .npz: one array per field."""
    if not getattr(args, "trace", None):
        return
    # start-up: only --trace needs these (`telecath master` loads no numpy, the follower no master_site.site)
    import numpy as np

    from master_site.site import MasterSite

    if isinstance(node, MasterSite):
        rows, fields = node.trace, MASTER_TRACE_FIELDS
    else:
        rows, fields = (node.haptics.trace if node.haptics is not None else []), TRACE_FIELDS
    data = np.asarray(rows, dtype=float).reshape(-1, len(fields))
    with open(args.trace, "wb") as fh:
        np.savez(fh, **{name: data[:, i] for i, name in enumerate(fields)})
