"""Wire messages between the sites (msgspec Structs, msgpack on the wire).

Every message carries ``session_id`` (random per run of the master), ``seq`` (per
sender and stream, starting at 1) and ``t_send`` (the sender's monotonic clock, s).
Schema evolution: append fields with defaults; never reorder, rename or retype.
See docs/protocol.md for the key expressions and the meaning of every field.
"""

from __future__ import annotations

import enum
import math

import msgspec

from telecath.core.joints import Forces, Joints

PROTOCOL_VERSION = 1


class Mode(str, enum.Enum):
    """Operating state of a site (CRTK-like vocabulary)."""

    IDLE = "IDLE"  # no master engaged yet
    ENGAGED = "ENGAGED"  # applying the master's setpoints
    CLUTCH = "CLUTCH"  # master pedal released: follower holds, master moves freely
    HOLD = "HOLD"  # safe stop at the current position; needs a deliberate re-engage
    FAULT = "FAULT"  # hardware fault: needs operator attention


class CouplingPacket(msgspec.Struct, array_like=True, frozen=True):
    """One port's bilateral-coupling values, per DOF [T, R, B], port units (SI; docs/coupling.md).

    ``wave``: outgoing wave variable (wave coupling only); ``e_in``/``e_out``: the port's
    monotone cumulative energies into/out of the channel (J); ``wave_energy``: cumulative
    energy of the waves it sent (J). Encoded as an array: the kind, then four 3-element arrays.
    """

    kind: str = "direct"
    wave: tuple[float, float, float] = (0.0, 0.0, 0.0)
    e_in: tuple[float, float, float] = (0.0, 0.0, 0.0)
    e_out: tuple[float, float, float] = (0.0, 0.0, 0.0)
    wave_energy: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def is_finite(self) -> bool:
        return all(math.isfinite(v) for values in (self.wave, self.e_in, self.e_out, self.wave_energy)
                   for v in values)


class MasterCommand(msgspec.Struct, kw_only=True):
    """Master -> follower setpoint, sent every master tick (stream ``command``)."""

    session_id: str
    seq: int
    t_send: float
    setpoint: Joints  # follower joint setpoint (T mm, R deg, B deg)
    velocity: Joints = Joints.ZERO  # setpoint rate (mm/s, deg/s, deg/s)
    engaged: bool = False  # pedal pressed and master engaged
    clutch: bool = False  # operator is repositioning the master (indexing)
    engage_epoch: int = 0  # incremented at every (re-)engage; leaving HOLD needs a new epoch
    version: int = PROTOCOL_VERSION
    coupling: CouplingPacket | None = None  # the master port's coupling values (docs/coupling.md)
    follower_id: str = ""  # the follower process this engage was indexed against (its Feedback.follower_id)
    tip_target_cm: tuple[float, float, float] | None = None  # tip-space teleoperation: the desired tip (world cm)
    control: str = "open"  # "open": follow ``setpoint``; "closed": the follower tracks ``tip_target_cm``
    # the follower's engage (its Feedback.engage_seq) this setpoint is re-indexed for; 0: not re-indexed
    engage_seq: int = 0


class FeederState(msgspec.Struct, kw_only=True):
    """The feeder as the follower's state stream reports it (follower_site/sequencer.py)."""

    phase: str  # sequencer phase: FORWARD_HOLD, CART_CLOSING, ..., DRIVE, ..., CART_RETURN, HOLD
    cart_gripper: str  # OPEN, CLOSING, CLOSED, OPENING
    forward_gripper: str
    cart_mm: float  # cart position on its stroke (0 = rear end)
    feeder_R_deg: float
    strain_mm: float = 0.0  # shaft compression (-) / stretch (+) estimate, handler to gripping point
    rotation_desync_deg: float = 0.0  # handler R - feeder R
    strokes: int = 0
    regrips: int = 0
    faults: list[str] = []  # mechanism faults latched since the last resume


class FollowerState(msgspec.Struct, kw_only=True):
    """Follower -> everyone, its operating state (stream ``state``, ~50 Hz)."""

    session_id: str  # the master session the follower is bound to ("" if none)
    seq: int
    t_send: float
    mode: Mode
    measured: Joints
    commanded: Joints
    last_command_seq: int = 0
    engage_epoch: int = 0  # epoch the follower last engaged on
    faults: list[str] = []
    hold_since: float | None = None  # follower monotonic time HOLD was entered
    version: int = PROTOCOL_VERSION
    feeder: FeederState | None = None  # the feeder's phase and grippers (None: a device without a feeder)
    control: str = "open"  # open | closed | fallback (closed loop without a fresh tracker: the model alone)


class Feedback(msgspec.Struct, kw_only=True):
    """Follower -> master, every follower tick (stream ``feedback``)."""

    session_id: str
    seq: int
    t_send: float
    force: Forces  # reaction to render on the master (T N, R mN·m, B mN·m)
    measured: Joints  # follower joints at t_send
    command_seq: int = 0  # seq of the last master command the follower applied
    mode: Mode = Mode.IDLE
    engage_epoch: int = 0  # the follower's engage epoch (a HOLD on an old epoch is already handled)
    version: int = PROTOCOL_VERSION
    coupling: CouplingPacket | None = None  # the follower port's coupling values (docs/coupling.md)
    follower_id: str = ""  # random per follower process: a restarted follower has a new one
    # closed control: the setpoint of the last applied closed-loop command, whose tip target the follower
    # tracks (its joints are the controller's, not the setpoint): a closed-loop engage indexes on it
    tip_setpoint: Joints | None = None
    engage_seq: int = 0  # seq of the command this epoch's engage was accepted on (0: none)
    # until the master's commands are re-indexed for that engage: its setpoint minus where the follower
    # stood (its first engaging commands were lost); the follower follows setpoints less this meanwhile
    engage_offset: Joints | None = None

    def is_finite(self) -> bool:
        """Every number the master uses is finite."""
        return (math.isfinite(self.t_send) and self.force.is_finite() and self.measured.is_finite()
                and (self.coupling is None or self.coupling.is_finite())
                and (self.tip_setpoint is None or self.tip_setpoint.is_finite())
                and (self.engage_offset is None or self.engage_offset.is_finite()))


class Heartbeat(msgspec.Struct, kw_only=True):
    """Both ways (stream ``heartbeat``): presence and round-trip time.

    ``echo_t_send`` is the peer's last heartbeat ``t_send`` and ``echo_hold_s`` how long
    we held it before sending this one, so the peer computes
    ``rtt = now - echo_t_send - echo_hold_s`` on its own clock: no clock sync needed.
    """

    site: str
    session_id: str
    seq: int
    t_send: float
    echo_t_send: float | None = None
    echo_hold_s: float = 0.0
    version: int = PROTOCOL_VERSION


class TipState(msgspec.Struct, kw_only=True):
    """Follower -> observers: the simulated catheter tip (stream ``tip``, 250 Hz; follower_site/catheter_sim.py).

    ``position_cm`` and ``direction`` (unit tangent) in the follower's world frame (docs/catheter.md),
    computed from the ``measured`` joints; ``command_seq``: the last master command applied then.
    """

    session_id: str
    seq: int
    t_send: float
    position_cm: tuple[float, float, float]
    direction: tuple[float, float, float]
    tip_angle_deg: float = 0.0  # bending angle after the knob's dead zone and hysteresis
    measured: Joints = Joints.ZERO
    command_seq: int = 0
    version: int = PROTOCOL_VERSION
    contact_force_n: tuple[float, float, float] = (0.0, 0.0, 0.0)  # vessel wall on the tip, world frame (N)
    source: str = "tip_map"  # tip_map | rod_model (follower_site/rod_worker.py)


class CatheterShape(msgspec.Struct, kw_only=True):
    """Follower -> observers: the catheter's centerline (stream ``shape``, 30 Hz; follower_site/shape.py).

    ``points_cm``: the active section's centerline, base (the feeder exit) to tip, in the follower's
    world frame (cm); ``source``: ``tip_map`` (a curve through the tip map's base and tip poses) or
    ``rod_model`` (a live rod model's nodes); ``measured``: the joints it was computed from;
    ``wall_T_mm``: a simulated tissue wall across the insertion axis at this follower T (None: none).
    """

    session_id: str
    seq: int
    t_send: float
    points_cm: list[tuple[float, float, float]]
    source: str = "tip_map"
    measured: Joints = Joints.ZERO
    command_seq: int = 0
    wall_T_mm: float | None = None
    version: int = PROTOCOL_VERSION


class Transition(msgspec.Struct, frozen=True, kw_only=True):
    """One mode change of a site (stream ``event``): from which mode to which, when and why.

    ``t``: the site's monotonic time (s); ``seq``: per site, from 1; ``engage_epoch`` and
    ``session_id``: the master run and epoch the site was on after the transition."""

    site: str
    seq: int
    t: float
    from_mode: str
    to_mode: str
    reason: str
    engage_epoch: int = 0
    session_id: str = ""
    version: int = PROTOCOL_VERSION


class TrackerSample(msgspec.Struct, kw_only=True):
    """Tracker -> follower and observers: one tip measurement (``telecath/<s>/tracker/tip``; sim/tracker.py).

    ``t_measured``: when the sensor was sampled, on the follower's monotonic clock (a bridge converts
    its device's timestamps); ``t_send``: when it was delivered; ``position_cm``: the tip in the
    follower's world frame (cm); ``rms_mm``: the source's stated 3-D accuracy; ``source``: e.g.
    ``sim:aurora`` or ``bridge:<device>``."""

    session_id: str
    seq: int
    t_send: float
    t_measured: float
    position_cm: tuple[float, float, float]
    rms_mm: float = 0.0
    source: str = ""
    version: int = PROTOCOL_VERSION

    def is_finite(self) -> bool:
        return math.isfinite(self.t_measured) and all(math.isfinite(v) for v in self.position_cm)


STREAM_TYPES: dict[str, type] = {
    "command": MasterCommand,
    "state": FollowerState,
    "feedback": Feedback,
    "heartbeat": Heartbeat,
    "tip": TipState,
    "event": Transition,
    "shape": CatheterShape,
}

# Streams of a site other than master/follower whose name is taken by another type (site, stream) -> type
SITE_STREAM_TYPES: dict[tuple[str, str], type] = {("tracker", "tip"): TrackerSample}

_encoder = msgspec.msgpack.Encoder()
_decoders = {name: msgspec.msgpack.Decoder(t) for name, t in STREAM_TYPES.items()}
_site_decoders = {key: msgspec.msgpack.Decoder(t) for key, t in SITE_STREAM_TYPES.items()}


def encode(message: msgspec.Struct) -> bytes:
    return _encoder.encode(message)


def decoder_for(stream: str) -> msgspec.msgpack.Decoder:
    """The typed decoder of a stream; raises ``msgspec.DecodeError``/``ValidationError`` on bad bytes."""
    return _decoders[stream]


def message_type(site: str, stream: str) -> type | None:
    """The Struct of ``telecath/<s>/<site>/<stream>`` (None: not a typed stream)."""
    return SITE_STREAM_TYPES.get((site, stream)) or STREAM_TYPES.get(stream)


def site_decoder_for(site: str, stream: str) -> msgspec.msgpack.Decoder:
    """The typed decoder of ``<site>/<stream>`` (the tracker's ``tip`` is not the follower's); KeyError if none."""
    return _site_decoders.get((site, stream)) or _decoders[stream]
