"""Site flags for haptics (``--coupling``, the simulated hand, the tissue wall, ``--trace``),
shared by ``telecath master|follower`` and the experiments that start them.

Without these flags a site runs exactly as before (scripted master, lag follower, direct
coupling with no force sources).
"""

from __future__ import annotations

import argparse
import dataclasses

from follower_site.haptics import TRACE_FIELDS, ContactFollowerDevice, FollowerHaptics
from follower_site.sim_device import LagFollowerDevice
from master_site.haptic_device import HapticMasterDevice
from master_site.haptics import MASTER_TRACE_FIELDS
from sim.operator import ContactScript, ImpedanceOperator
from sim.tissue import ContactEnvironment, TissueWall, parse_wall_position, parse_wall_stiffness
from telecath.core.coupling import COUPLING_KINDS

HAND_SCRIPTS = ("contact",)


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
    else:
        g.add_argument("--wall-stiffness", metavar="N/M",
                       help="simulate a tissue wall of this stiffness (100 to 2000 N/m) and insertion friction")
        g.add_argument("--wall-position", default="10", metavar="MM", help="the wall's follower T (default 10 mm)")


def master_parts(args: argparse.Namespace, config, device):
    """(config, device) with the coupling, trace and simulated hand applied."""
    core = dataclasses.replace(config.core, coupling=args.coupling, rate_limit=args.rate_limit or args.hand is not None)
    config = dataclasses.replace(config, core=core, record_trace=bool(args.trace))
    if args.hand == "contact":
        wall = parse_wall_position(args.contact_at, "--contact-at")
        device = HapticMasterDevice(ImpedanceOperator(ContactScript(wall_mm=wall)))
    return config, device


def follower_device(args: argparse.Namespace, limits):
    """The lag follower, or the lag follower against a tissue wall (``--wall-stiffness``)."""
    if args.wall_stiffness is None:
        return LagFollowerDevice(limits=limits)
    wall = TissueWall(position_mm=parse_wall_position(args.wall_position, "--wall-position"),
                      stiffness_n_per_m=parse_wall_stiffness(args.wall_stiffness))
    return ContactFollowerDevice(ContactEnvironment(wall=wall), limits=limits)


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
