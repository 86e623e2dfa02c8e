"""The follower's status snapshot and run summary, built from its core, device and catheter model:
one definition for the site (its queryable and ``--summary``) and the lockstep experiments."""

from __future__ import annotations

import msgspec

from follower_site.core import FollowerCore
from follower_site.device import FollowerDevice, MechanismReporting
from telecath.core.status import (FeederStatus, FeederTotals, FollowerStatus, FollowerSummary, NamedForces, NamedJoints,
                                  TipStatus, device_link_status)


def follower_status(session: str, now: float, core: FollowerCore, device: FollowerDevice,
                    catheter=None) -> FollowerStatus:
    """The core's and the device's state at ``now`` (the site runtime adds link and loop figures).

    catheter: follower_site.catheter_sim.CatheterSim, or None without a tip model."""
    mechanism = device if isinstance(device, MechanismReporting) else None
    return FollowerStatus(
        session=session, t=now, mode=core.mode.value, mode_since=core.machine.since,
        mode_reason=core.machine.reason, engage_epoch=core.engage_epoch, bound_session_id=core.bound_session,
        measured=NamedJoints.of(device.measured_js()), commanded=NamedJoints.of(device.setpoint_js()),
        force=NamedForces.of(device.measured_jf()), hold_since=core.hold_since, hold_reason=core.hold_reason,
        holds=core.holds, faults=list(core.faults), dropped=dict(core.gate.drops), accepted=core.gate.accepted,
        tracking_error_rms=core.tracking_error_rms(),
        feeder=FeederStatus(**mechanism.feeder_status()) if mechanism is not None else None,
        tip=TipStatus(**catheter.status()) if catheter is not None else None,
        device_link=device_link_status(device, now))


def follower_summary(status: FollowerStatus, core: FollowerCore, device: FollowerDevice, catheter=None,
                     apply_times: list[tuple[int, float]] | None = None) -> FollowerSummary:
    """``status`` plus the run's totals: HOLD events, motion in HOLD, feeder and catheter totals."""
    mechanism = device if isinstance(device, MechanismReporting) else None
    return FollowerSummary(
        **msgspec.structs.asdict(status), hold_events=list(core.hold_events),
        engages=list(core.engages), max_move_in_hold=NamedJoints.of(core.max_move_in_hold),
        feeder_totals=FeederTotals(**mechanism.feeder_summary()) if mechanism is not None else None,
        catheter=catheter.summary() if catheter is not None else None, apply_times=apply_times)
