"""Site flags for haptics (``--coupling``, the simulated hand, the tissue wall, ``--trace``),
shared by ``telecath master|follower`` and the experiments that start them.

Without these flags a site runs exactly as before (scripted master, lag follower, direct
coupling with no force sources).
"""

from __future__ import annotations

import argparse
import dataclasses

from telecath.coupling import COUPLING_KINDS
from telecath.errors import UserError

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


def _float(text: str, flag: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise UserError(f"{flag}: expected a number, got {text!r}") from None
    if value != value or value in (float("inf"), float("-inf")):
        raise UserError(f"{flag}: must be finite, got {text!r}")
    return value


def wall_stiffness(text: str) -> float:
    from sim.tissue import WALL_STIFFNESS_RANGE_N_PER_M

    value = _float(text, "--wall-stiffness")
    lo, hi = WALL_STIFFNESS_RANGE_N_PER_M
    if not lo <= value <= hi:
        raise UserError(f"--wall-stiffness: must be within {lo:g} to {hi:g} N/m, got {value:g}")
    return value


def master_parts(args: argparse.Namespace, config, device):
    """(config, device) with the coupling, trace and simulated hand applied."""
    config = dataclasses.replace(config, coupling=args.coupling, record_trace=bool(args.trace),
                                 rate_limit=args.rate_limit or args.hand is not None)
    if args.hand == "contact":
        from master_site.haptic_device import HapticMasterDevice
        from sim.operator import ContactScript, ImpedanceOperator

        wall = _float(args.contact_at, "--contact-at")
        if not 3.0 < wall < 45.0:
            raise UserError(f"--contact-at: the wall must be 3 to 45 mm from the start (the master rail is 50 mm), "
                            f"got {wall:g}")
        device = HapticMasterDevice(ImpedanceOperator(ContactScript(wall_mm=wall)))
    return config, device


def follower_parts(args: argparse.Namespace, limits, rate_hz: float):
    """(device, haptics): the follower device (lag, or lag + tissue) and its coupling port."""
    from follower_site.haptics import ContactFollowerDevice, FollowerHaptics
    from follower_site.sim_device import LagFollowerDevice

    if args.wall_stiffness is None:
        if args.coupling == "direct" and not args.trace:
            return LagFollowerDevice(limits=limits), None  # exactly the plain follower
        device = LagFollowerDevice(limits=limits)
    else:
        from sim.tissue import ContactEnvironment, TissueWall

        wall = TissueWall(position_mm=_float(args.wall_position, "--wall-position"),
                          stiffness_n_per_m=wall_stiffness(args.wall_stiffness))
        device = ContactFollowerDevice(ContactEnvironment(wall=wall), limits=limits)
    return device, FollowerHaptics(args.coupling, rate_hz=rate_hz, record=bool(args.trace),
                                   servo_response=device.step_fraction)


def write_trace(args: argparse.Namespace, node) -> None:
    """Write the site's trace (``--trace``) as .npz: one array per field."""
    if not getattr(args, "trace", None):
        return
    import numpy as np

    from follower_site.haptics import TRACE_FIELDS
    from master_site.site import MASTER_TRACE_FIELDS, MasterSite

    if isinstance(node, MasterSite):
        rows, fields = node.trace, MASTER_TRACE_FIELDS
    else:
        rows, fields = (node.haptics.trace if node.haptics is not None else []), TRACE_FIELDS
    data = np.asarray(rows, dtype=float).reshape(-1, len(fields))
    with open(args.trace, "wb") as fh:
        np.savez(fh, **{name: data[:, i] for i, name in enumerate(fields)})
