"""Typed status snapshots of the sites (the ``status`` queryable answers their JSON) and the
summaries a site writes when it stops (``--summary``, ``--json``).

``site`` tags the union (``"master"`` or ``"follower"``). Joint values are named objects
(``{"T_mm": …, "R_deg": …, "B_deg": …}``), so the JSON reads on its own. Versioned by
``status_version``; evolve as the wire messages do (append fields with defaults). See
docs/protocol.md.
"""

from __future__ import annotations

import msgspec

from telecath.core.joints import Forces, Joints

STATUS_VERSION = 1


class NamedJoints(msgspec.Struct, frozen=True):
    """Joint values in interface units, by name (T mm, R deg, B deg)."""

    T_mm: float = 0.0
    R_deg: float = 0.0
    B_deg: float = 0.0

    @classmethod
    def of(cls, q: Joints) -> "NamedJoints":
        return cls(q.T_mm, q.R_deg, q.B_deg)


class NamedForces(msgspec.Struct, frozen=True):
    """Forces by name (T N, R mN·m, B mN·m)."""

    T_n: float = 0.0
    R_mnm: float = 0.0
    B_mnm: float = 0.0

    @classmethod
    def of(cls, f: Forces) -> "NamedForces":
        return cls(f.T_n, f.R_mnm, f.B_mnm)


class LoopStatus(msgspec.Struct, frozen=True):
    """The fixed-rate loop (:meth:`telecath.core.loop.LoopTimer.summary`): rate, overruns, period jitter (µs)."""

    rate_hz_target: float = 0.0
    loop_hz: float = 0.0
    ticks: int = 0
    overruns: int = 0
    period_jitter_p50_us: float | None = None
    period_jitter_p99_us: float | None = None
    period_jitter_max_us: float | None = None
    # (bin upper edge µs, ticks) of the non-empty 5 µs bins since start: the quantiles of any
    # window come from two snapshots (telecath.core.loop.histogram_quantile_us)
    period_jitter_histogram: list[tuple[float, int]] = []


class StreamStatus(msgspec.Struct):
    """One received stream's link statistics (transport/stats.py) and the impairment applied to it."""

    received: int = 0
    expected: int = 0
    loss: float = 0.0
    duplicates: int = 0
    reordered: int = 0
    jitter_ms: float = 0.0
    rate_hz: float = 0.0
    impairment: str = "none"  # transport.impairment.ImpairmentSpec.describe()
    impairment_dropped: int = 0


class RttStatus(msgspec.Struct, frozen=True):
    """Heartbeat round trips over the recent window (ms)."""

    p50: float | None = None
    p95: float | None = None
    max: float | None = None
    n: int = 0


class FeederStatus(msgspec.Struct):
    """The feeder right now (follower_site/mechanism_device.py)."""

    phase: str
    cart_gripper: str
    forward_gripper: str
    cart_mm: float
    feeder_R_deg: float
    strain_mm: float = 0.0
    rotation_desync_deg: float = 0.0
    strokes: int = 0
    regrips: int = 0
    homing: str = ""
    faults: list[str] = []


class TipStatus(msgspec.Struct):
    """The simulated catheter tip (follower_site/catheter_sim.py): world position (cm), bending angle."""

    position_cm: tuple[float, float, float]
    tip_angle_deg: float = 0.0
    rate_hz: float = 0.0
    # with the live rod in the vessel (follower_site/rod_worker.py LiveCatheter); None without it
    source: str | None = None  # rod_model or tip_map (the fallback)
    fallbacks: int = 0  # rod -> tip map switches
    fallback_ticks: int = 0
    rod_ticks: int = 0
    contact_force_n: tuple[float, float, float] | None = None  # the wall's force on the tip, world frame (N)
    rod_realtime_factor: float | None = None
    rod_error: str | None = None
    rod_weight: float = 0.0  # the rod's share of the tip load (0: the tip map; ramps on a hand-over)
    rod_substeps: int = 0  # rod steps that converged only in shorter substeps (a snap-through)
    rod_failures: int = 0  # rod steps that did not converge even so (the tip map stood in)


class TrackerStatus(msgspec.Struct):
    """The follower's tip tracker (follower_site/tracker_link.py; sim/tracker.py or a device bridge):
    its settings, what it sampled, lost and delivered, and how fresh it is. Times on the follower's clock."""

    source: str = ""
    rate_hz: float | None = None  # configured (None: a bridge that does not say)
    latency_ms: float | None = None
    noise_mm: float | None = None
    samples: int = 0  # taken, the lost ones included (a lost sample still takes its seq)
    delivered: int = 0  # to the controller (and published)
    dropped: int = 0  # dropouts, outage windows and samples after the tracker was stopped
    published: int = 0  # on telecath/<s>/tracker/tip
    measured_rate_hz: float = 0.0  # samples delivered over the last second
    age_ms: float | None = None  # now - t_measured of the newest sample (None: none yet)
    alive: bool = False  # its liveliness token (telecath/<s>/tracker/alive/<id>) is declared: a fresh sample


class TipControlStatus(msgspec.Struct):
    """The follower's closed-loop tip controller (follower_site/tip_control.py, docs/closed_loop.md).

    ``state``: closed (tracking from fresh samples), fallback (open loop on the model, no fresh sample),
    lost (fallback too long: the follower HOLDs ``tracker_lost``), waiting (no sample yet), open (no
    closed-loop command being followed)."""

    state: str = "open"
    tip_target_cm: tuple[float, float, float] | None = None  # of the last closed-loop command applied
    error_cm: float | None = None  # |target - the newest tracker sample| (noisy, one latency old; None: not fresh)
    fallbacks: int = 0  # times it fell back to open loop (closed -> fallback)
    tracker_lost: int = 0  # HOLDs for tracker_lost
    fallback_s: float | None = None  # how long the current fallback has lasted
    samples_used: int = 0
    samples_rejected: int = 0
    bias_cm: tuple[float, float, float] = (0.0, 0.0, 0.0)  # the estimated model error


class SerialLinkStatus(msgspec.Struct):
    """A site's serial link to its board (transport/serial/port.py, docs/serial.md): what came and
    went, what the decoder threw away and why, how often the port was lost and found again."""

    port: str
    board: str  # follower or master
    connected: bool = False
    connections: int = 0  # handshakes: 1 + reconnections
    frames_rx: int = 0
    frames_tx: int = 0
    states: int = 0
    lost_frames: int = 0  # gaps in the board's seq
    crc_errors: int = 0
    frame_errors: dict[str, int] = {}  # cobs, short, version, oversize
    resyncs: int = 0  # frames thrown away (the decoder starts afresh at the next delimiter)
    discarded_bytes: int = 0
    unknown_type: int = 0
    bad_length: int = 0
    stale: int = 0  # spells without a state for longer than the link's timeout
    disconnects: int = 0
    reconnects: int = 0
    write_errors: int = 0
    writes_while_down: int = 0
    responses_dropped: int = 0  # the bounded response queue overflowed
    board_errors: dict[str, int] = {}  # Error reports from the board, by code name
    state_age_ms: float | None = None


class SiteStatus(msgspec.Struct, kw_only=True, tag_field="site"):
    """What every site reports: its mode (and since when, why), loop and link."""

    session: str
    t: float  # the site's monotonic clock (s)
    mode: str
    mode_since: float = 0.0
    mode_reason: str = ""
    engage_epoch: int = 0
    loop: LoopStatus = LoopStatus()
    link: dict[str, StreamStatus] = {}  # "<peer site>/<stream>" -> statistics
    rtt_ms: RttStatus = RttStatus()
    link_dropped: dict[str, int] = {}  # "<stream>:<reason>" -> count (decode errors, full mailboxes)
    status_version: int = STATUS_VERSION
    device_link: SerialLinkStatus | None = None  # a device on a serial board (None: simulated in-process)


class FollowerStatus(SiteStatus, tag="follower"):
    bound_session_id: str | None = None
    measured: NamedJoints = NamedJoints()
    commanded: NamedJoints = NamedJoints()
    force: NamedForces = NamedForces()
    hold_since: float | None = None
    hold_reason: str | None = None
    holds: int = 0
    faults: list[str] = []
    feeder: FeederStatus | None = None
    tip: TipStatus | None = None
    dropped: dict[str, int] = {}  # command drop reason -> count (follower_site/safety.py)
    accepted: int = 0
    tracking_error_rms: dict[str, float | None] = {}  # per DOF name, interface units
    control: str = "open"  # --control: open (joint setpoints) or closed (tip targets, tracker feedback)
    tracker: TrackerStatus | None = None  # with --control closed
    tip_control: TipControlStatus | None = None  # with --control closed


class MasterStatus(SiteStatus, tag="master"):
    session_id: str = ""
    handle: NamedJoints = NamedJoints()
    setpoint: NamedJoints = NamedJoints()
    follower_measured: NamedJoints | None = None
    follower_mode: str | None = None
    force: NamedForces | None = None
    feedback_age_s: float | None = None
    seq: int = 0
    dropped: dict[str, int] = {}  # feedback the core would not use, by reason (e.g. feedback:not_finite)
    alarms: list[str] = []  # latched: foreign_commands (the follower applied a command this master never sent)
    control: str = "open"  # --control: open (joint setpoints) or closed (tip targets too)


class HoldEvent(msgspec.Struct):
    t: float
    reason: str
    at: NamedJoints


class FollowerEngage(msgspec.Struct):
    """An engage the follower accepted: when (s, its clock), the epoch, the engaging command's seq,
    where the follower stood and the setpoint it servoed to (where it stood: a command that arrived
    elsewhere, the first ones lost, set the epoch's engage offset; a closed-loop one: its setpoint,
    within max_engage_jump)."""

    t: float
    epoch: int
    command_seq: int
    measured: NamedJoints
    setpoint: NamedJoints


class EngageEvent(msgspec.Struct):
    t: float
    event: str
    epoch: int


class FeederTotals(msgspec.Struct):
    """A run's feeder totals (follower_site/mechanism_device.py ``feeder_summary``)."""

    strokes: int = 0
    regrips: int = 0
    min_grippers_closed: int | None = None
    max_shaft_strain_mm: float = 0.0
    max_rotation_desync_deg: float = 0.0
    faults: list[dict[str, object]] = []  # {t, fault, phase}: the newest 100
    fault_count: int = 0  # all of them
    phase: str = ""
    stroke_mm: float = 0.0
    limits: dict[str, float] = {}


class FollowerSummary(FollowerStatus, tag="follower"):
    """The follower's last status plus its run totals."""

    hold_events: list[HoldEvent] = []  # the newest ones (``holds`` counts them all)
    engages: list[FollowerEngage] = []  # the newest ones (as many as hold_events keeps)
    max_move_in_hold: NamedJoints = NamedJoints()
    feeder_totals: FeederTotals | None = None
    catheter: dict[str, object] | None = None
    apply_times: list[tuple[int, float]] | None = None


class MasterSummary(MasterStatus, tag="master"):
    """The master's last status plus its run's engage events."""

    engage_events: list[EngageEvent] = []
    step_events: list[dict[str, float]] | None = None
    feedback_seen_at: list[tuple[int, float]] | None = None


def device_link_status(device, now: float) -> SerialLinkStatus | None:
    """The serial link counters of a device that has one (``link_status(now)``), else None."""
    link_status = getattr(device, "link_status", None)
    return link_status(now) if link_status is not None else None


AnyStatus = MasterStatus | FollowerStatus
_status_decoder = msgspec.json.Decoder(AnyStatus)


def decode_status(payload: bytes | str) -> MasterStatus | FollowerStatus:
    """A status reply's JSON as its typed struct; raises ``msgspec.DecodeError``/``ValidationError``."""
    return _status_decoder.decode(payload)


def load_summary(path, kind: type[FollowerSummary] | type[MasterSummary]):
    """A site's ``--summary`` file as its typed struct, or None when it is missing or unreadable."""
    try:
        with open(path, "rb") as fh:
            return msgspec.json.decode(fh.read(), type=kind)
    except (FileNotFoundError, msgspec.DecodeError, msgspec.ValidationError):
        return None


def _builtin(value):
    """numpy scalars (``item``) and arrays (``tolist``) in summaries become plain JSON values."""
    if hasattr(value, "tolist"):
        return value.tolist()
    raise NotImplementedError(f"not JSON serializable: {type(value).__name__}")


_json_encoder = msgspec.json.Encoder(enc_hook=_builtin)


def encode_json(value) -> bytes:
    """A status or summary as JSON (numpy values inside a summary's dicts included)."""
    return _json_encoder.encode(value)
