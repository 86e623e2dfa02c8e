"""Bilateral coupling laws, one port per site and per DOF: ``direct``, ``wave``, ``tdpa``.

Each law is a class behind one protocol, :class:`CouplingLaw` (:class:`DirectCoupling`,
:class:`WaveCoupling`, :class:`TdpaCoupling`), holding that law's parameters for one DOF
(:class:`DirectParams`, :class:`WaveParams`, :class:`TdpaParams`). A site picks its law once,
from the kind, with :func:`coupling_law` (the registry :data:`COUPLING_LAWS`); the 3-DOF ports
:class:`MasterCoupling` and :class:`FollowerCoupling` hold one law per DOF and the port states.

Pure: every step takes a port state and returns a new one; no clocks, no I/O. The
sites carry the :class:`PortPacket` values in ``MasterCommand.coupling`` and
``Feedback.coupling``; the transport may delay, reorder or lose them.

Units: **port units**, SI per DOF: translation in m, m/s, N; rotation and knob in rad,
rad/s, N·m; energies in J. :data:`POSITION_SI` and :data:`FORCE_SI` convert from the
interface units (mm, deg; N, mN·m).

Sign conventions (see ``docs/coupling.md``):

* master port: ``v_m`` the handle velocity mapped into the follower's frame; ``f_m`` the
  force the channel applies **on** the handle (what the motor renders). Power flowing
  into the channel at the master: ``-f_m v_m``.
* follower port: ``v_s`` the velocity the channel commands; ``f_s`` the force the
  environment applies **on** the tool (the measured reaction, < 0 when a wall resists
  insertion). Power flowing into the channel at the follower: ``f_s v_s``.

Every port keeps two monotone cumulative energies: ``e_in`` (sum of the positive part of
the power flowing into the channel, times dt) and ``e_out`` (the same for the power
flowing out of it). Because they never decrease, a lost or late packet only leaves the
peer with an older, smaller value: the controllers are conservative, never unsafe.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, fields, replace
from typing import ClassVar, NamedTuple, Protocol, runtime_checkable

from telecath.core.messages import CouplingPacket

POSITION_SI: tuple[float, float, float] = (1e-3, math.pi / 180.0, math.pi / 180.0)  # mm, deg, deg -> m, rad, rad
FORCE_SI: tuple[float, float, float] = (1.0, 1e-3, 1e-3)  # N, mN·m, mN·m -> N, N·m, N·m


class CouplingKind(str, enum.Enum):
    DIRECT = "direct"  # position-force, no passivity control (the baseline)
    WAVE = "wave"  # wave variables with impedance matching and energy-limited hold
    TDPA = "tdpa"  # time-domain passivity: observer + controller at both ports


COUPLING_KINDS = tuple(k.value for k in CouplingKind)


# ---------------------------------------------------------------------------- parameters
def _check_non_negative(params, names=None) -> None:
    for name in names or (f.name for f in fields(params)):
        value = getattr(params, name)
        if not (math.isfinite(value) and value >= 0):
            raise ValueError(f"{name}: must be finite and >= 0, got {value!r}")


@dataclass(frozen=True)
class DirectParams:
    """``direct`` has no parameters: the follower servoes to the master, the master renders the force."""


@dataclass(frozen=True)
class WaveParams:
    """``wave`` parameters of one DOF, port units.

    impedance: b of the wave transform and of the follower's matching damper (N·s/m, or
        N·m·s/rad), > 0.
    drift_gain: 1/s, rate at which the follower's commanded position returns to the master's,
        paid from the matching damper's reserve.
    drift_speed_max: bound on the drift-correction velocity (m/s or rad/s).
    drift_cutoff_force: the drift correction acts with weight max(0, 1 - |f_s|/drift_cutoff_force)
        whatever its direction, i.e. only in (near) free space (N or N·m); 0: no drift correction.
    servo_aim: fraction of the gap to its wave position the follower's servo is aimed to close
        per tick (see docs/coupling.md).
    """

    impedance: float = 5.0
    drift_gain: float = 10.0
    drift_speed_max: float = 0.02
    drift_cutoff_force: float = 0.05
    servo_aim: float = 0.5

    def __post_init__(self) -> None:
        if not (math.isfinite(self.impedance) and self.impedance > 0):
            raise ValueError(f"impedance: must be > 0, got {self.impedance!r}")
        _check_non_negative(self, ("drift_gain", "drift_speed_max", "drift_cutoff_force", "servo_aim"))


@dataclass(frozen=True)
class TdpaParams:
    """``tdpa`` parameters of one DOF, port units (see docs/coupling.md).

    master_damping: virtual damper b_m at the master port (N·s/m or N·m·s/rad): the energy
        source that lets the follower overcome friction.
    force_rate: after the master's controller cut the force, |f| recovers at most this fast
        (N/s or N·m/s; 0: at once).
    drift_gain: 1/s, rate at which the follower's commanded position returns to the master's,
        when the budget allows.
    drift_speed_max: bound on the drift-correction velocity (m/s or rad/s).
    push_cutoff_force: a drift correction that would push against f_s acts with weight
        max(0, 1 - |f_s|/push_cutoff_force) (N or N·m), one that moves with f_s always acts;
        0: no weighting (the correction pushes into a wall too). push_friction: a force up to this
        (N or N·m: the device's own friction) does not count against the weight, |f_s| - push_friction does.
    stiffness_bound: the environment's stiffest response the follower's controller plans for
        (N/m or N·m/rad); force_jump_bound: the largest force step not due to motion (N or N·m:
        friction reversals).
    tank_max, tank_min, tank_rtt: a port's usable budget (J) at zero and at long round-trip
        times, and the round trip (s, > 0) over which it falls (:func:`tank_size`); tank_max 0:
        unbounded.
    brake_decel, brake_lag_s: follower only, the device's stopping behaviour: once commanded to
        stop it comes to rest after ``v^2/(2 brake_decel) + |v| brake_lag_s`` more travel (m/s^2 or
        rad/s^2, s; brake_decel 0: it stops where commanded, a servo without a reference profile).
        The controller keeps the energy of that travel in reserve (:func:`stopping_travel`).
    master_damping_long, damping_rtt: master only, b_m at long round trips, reached linearly at
        ``damping_rtt`` (s, > 0) and beyond (master_damping_long 0: b_m at every round trip). Where the
        follower's force comes back only after the hand has moved, the damper alone pays for the
        follower's friction during the move: b_m >= |friction| / speed.
    damping_fill: master only, the fraction of the follower's tank (:func:`tank_size`) the master's
        damper keeps filled: b_m acts in proportion to how far the follower's budget, as the master
        estimates it, is below that level, and not at all above it (0: b_m always acts in full).
    book_window_s: master only, the observer books the handle's motion as the slope of the positions
        the master sends over this window (s; :class:`master_site.haptics.MasterHaptics`), the damper
        still acts on the handle's velocity as its device estimates it (0: that velocity for both).
    """

    master_damping: float = 0.0
    force_rate: float = 0.0
    drift_gain: float = 10.0
    drift_speed_max: float = 0.02
    push_cutoff_force: float = 0.05
    push_friction: float = 0.0
    stiffness_bound: float = 0.0
    force_jump_bound: float = 0.0
    tank_max: float = 0.0
    tank_min: float = 0.0
    tank_rtt: float = 0.005
    brake_decel: float = 0.0
    brake_lag_s: float = 0.0
    damping_fill: float = 0.0
    master_damping_long: float = 0.0
    damping_rtt: float = 1.0
    book_window_s: float = 0.0

    def __post_init__(self) -> None:
        _check_non_negative(self)
        if not self.tank_rtt > 0:
            raise ValueError(f"tank_rtt: must be > 0 s, got {self.tank_rtt!r}")
        if not self.damping_rtt > 0:
            raise ValueError(f"damping_rtt: must be > 0 s, got {self.damping_rtt!r}")
        if self.tank_min > self.tank_max:
            raise ValueError(f"tank_min: must be <= tank_max, got {self.tank_min!r} > {self.tank_max!r}")


@dataclass(frozen=True)
class DofParams:
    """The parameters of one DOF for every law: a site's configuration before it picks its kind
    (:func:`coupling_law` takes the part for the kind)."""

    direct: DirectParams = DirectParams()
    wave: WaveParams = WaveParams()
    tdpa: TdpaParams = TdpaParams()

    def of(self, kind: CouplingKind | str) -> DirectParams | WaveParams | TdpaParams:
        """The parameters of the law ``kind``."""
        return getattr(self, _coupling_kind(kind).value)


# Defaults per DOF (T, R, B), tuned for the master/follower models of sim/ and master_site/.
DEFAULT_PARAMS: tuple[DofParams, DofParams, DofParams] = (
    DofParams(
        # wave impedance: a wall force step df makes the matched damper ask for df/(2b) more speed within
        # the contact's time constant 2b/k; the mechanism's references accelerate at a = 1 m/s^2, so
        # b >= sqrt(df k / (4 a)) = 16 N s/m for a 1 N step into 1000 N/m (at b = 5 it bounced off the wall)
        wave=WaveParams(impedance=20.0, drift_gain=10.0, drift_speed_max=0.02, drift_cutoff_force=0.05),
        # stiffness_bound: the stiffest wall (2000 N/m) plus its damping over one 1 kHz tick, with margin;
        # force_jump_bound: a Coulomb friction reversal (2 x 0.02 N insertion), with margin; tank: 300 µJ at
        # zero round trip down to 30 µJ (about one master encoder count, 75 µm, at 0.4 N) at long ones, from
        # lockstep sweeps (see docs/coupling.md); book_window_s: booked over 60 ms, the encoder's count noise
        # no longer cuts the force often enough to keep a limit cycle going (docs/coupling.md).
        tdpa=TdpaParams(master_damping=5.0, force_rate=30.0, drift_gain=10.0, drift_speed_max=0.02,
                        push_cutoff_force=0.05, stiffness_bound=5000.0, force_jump_bound=0.05, tank_max=3e-4,
                        tank_min=3e-5, tank_rtt=0.005, damping_fill=0.5, book_window_s=0.060)),
    # rotation and knob: force_jump_bound a friction reversal of 2 x 0.05 mN·m, with margin; no tank bound
    DofParams(
        wave=WaveParams(impedance=2e-4, drift_gain=10.0, drift_speed_max=0.5, drift_cutoff_force=2e-4),
        tdpa=TdpaParams(master_damping=1e-4, force_rate=0.1, drift_gain=10.0, drift_speed_max=0.5,
                        push_cutoff_force=2e-4, stiffness_bound=0.05, force_jump_bound=2e-4)),
    DofParams(
        wave=WaveParams(impedance=2e-4, drift_gain=10.0, drift_speed_max=0.5, drift_cutoff_force=2e-4),
        tdpa=TdpaParams(master_damping=1e-4, force_rate=0.1, drift_gain=10.0, drift_speed_max=0.5,
                        push_cutoff_force=2e-4, stiffness_bound=0.05, force_jump_bound=2e-4)),
)


# ---------------------------------------------------------------------------- port state
class PortPacket(NamedTuple):
    """What one port tells its peer each tick (one DOF).

    wave: the outgoing wave variable (sqrt(W), wave only, else 0); e_in, e_out: this
    port's cumulative energies (J); wave_energy: cumulative energy of the waves it sent (J).
    """

    wave: float = 0.0
    e_in: float = 0.0
    e_out: float = 0.0
    wave_energy: float = 0.0


@dataclass(frozen=True)
class PortState:
    """State of one port (master or follower) of one DOF; each law uses the fields it names."""

    e_in: float = 0.0
    e_out: float = 0.0
    wave_sent: float = 0.0  # wave: cumulative energy of the waves sent (J)
    wave_used: float = 0.0  # wave: cumulative energy of the peer's waves consumed (J)
    wave_last: float = 0.0  # wave: last wave received (held while none arrives, within the energy budget)
    peer_e_in: float = 0.0  # newest (largest) cumulative values heard from the peer
    peer_e_out: float = 0.0
    peer_wave_energy: float = 0.0
    dissipated: float = 0.0  # tdpa: energy removed by the passivity controller (J)
    x: float = 0.0  # follower only: commanded position (m or rad)
    x_ref_prev: float | None = None  # follower only: previous master position
    x_meas_prev: float | None = None  # direct, tdpa follower: measured position at the previous tick
    f_measured: float = 0.0  # direct, tdpa follower: the force measured at the previous tick
    f_rendered: float = 0.0  # tdpa master: the force rendered at the previous tick (recovery rate limit)
    reserve: float = 0.0  # wave follower: energy its matching damper absorbed, not yet spent on drift (J)
    burned: float = 0.0  # tdpa: budget above the tank bound dissipated (J, cumulative)
    e_in_lagged: float = 0.0  # tdpa master: e_in through a first-order lag of one round trip (J)

    def packet(self) -> PortPacket:
        """What the peer hears: the energy the tank bound dissipated left the channel too, so it is
        sent in e_out (the peer's estimate of this port's budget needs it; monotone as both parts are)."""
        return PortPacket(0.0, self.e_in, self.e_out + self.burned, self.wave_sent)

    @property
    def observed_split(self) -> float:
        """TDPA observer: energy the peer put in (as heard) minus the energy this port let out
        and the energy its tank bound dissipated (J)."""
        return self.peer_e_in - self.e_out - self.burned

    @property
    def observed_net(self) -> float:
        """Two-port observer: this port's net input plus the peer's net input as last heard (J)."""
        return (self.e_in - self.e_out) + (self.peer_e_in - self.peer_e_out)


def _heard(state: PortState, incoming: PortPacket | None) -> PortState:
    """Fold a peer packet in. Cumulative values only grow: an old packet cannot lower them."""
    if incoming is None:
        return state
    if incoming.e_in >= state.peer_e_in and incoming.e_out >= state.peer_e_out \
            and incoming.wave_energy >= state.peer_wave_energy:
        # One consistent snapshot (all three from the same packet) or nothing: the wave
        # budget and the net observer rely on the values belonging together.
        return replace(state, peer_e_in=incoming.e_in, peer_e_out=incoming.e_out,
                       peer_wave_energy=incoming.wave_energy)
    return state


def _account(state: PortState, power_in: float, dt: float, **updates) -> PortState:
    """Add power flowing into the channel (W) over dt to e_in or e_out; set ``updates`` in the same
    copy (one copy per tick is the hot path's main cost)."""
    e = power_in * dt
    if e >= 0:
        return replace(state, e_in=state.e_in + e, **updates)
    return replace(state, e_out=state.e_out - e, **updates)


def _engage(state: PortState, x: float) -> PortState:
    """Follower (re-)engaged at the measured position ``x``: no jump, energies kept."""
    return replace(state, x=x, x_ref_prev=None, x_meas_prev=None, wave_last=0.0)


def _clip(value: float, bound: float) -> float:
    return max(-bound, min(bound, value))


# ---------------------------------------------------------------------------- the protocol
@runtime_checkable
class CouplingLaw(Protocol):
    """One coupling law for one DOF: its master port's and its follower port's step.

    Steps are pure (state in, state out) and run once per tick per DOF.
    """

    kind: CouplingKind
    params: DirectParams | WaveParams | TdpaParams

    def master_step(self, state: PortState, v_m: float, f_fb: float | None, incoming: PortPacket | None,
                    dt: float, v_smooth: float | None = None,
                    rtt_s: float | None = None) -> tuple[PortState, float, PortPacket]:
        """One tick of the master port.

        v_m: handle velocity mapped to port units, for the energy bookkeeping: with an encoder,
        the displacement of the last tick over dt (quantized, not filtered: a filtered velocity
        lags, and a force paired with a lagging velocity leaks energy the observer cannot see).
        v_smooth: a filtered velocity for the damping terms and the wave transform (default v_m).
        f_fb: the follower's measured force as last received (None when there is none or it is
        stale; read as 0); incoming: the follower's packet if a new one arrived this tick.
        rtt_s: the measured round-trip time (s), for the tdpa tank (:func:`tank_size`).
        Returns (state, force on the handle, packet out).
        """
        ...

    def follower_step(self, state: PortState, x_ref: float, f_s: float, incoming: PortPacket | None, dt: float,
                      x_meas: float | None = None, servo_response: float = 1.0,
                      rtt_s: float | None = None) -> tuple[PortState, float, PortPacket]:
        """One tick of the follower port.

        x_ref: the master's mapped position as last accepted (port units); f_s: the measured
        environment force on the tool; incoming: the master's packet if a new one arrived;
        x_meas: the tool's measured position (default: where the port last commanded it, i.e. an
        ideal servo). ``direct`` and ``tdpa`` book the power at the tool, ``f_s`` times the measured
        step: with a servo that lags its setpoint, booking the commanded motion instead would make
        the servo's own work look like energy coming back from the environment.
        servo_response: the largest fraction of its setpoint error the follower's servo closes in
        one tick (1: it may reach the setpoint within the tick; a first-order lag of time constant
        tau closes 1 - exp(-dt/tau)). The passivity controller plans the next tick with it.
        rtt_s: the measured round-trip time (s), for the tdpa tank (:func:`tank_size`).
        Returns (state, commanded follower position, packet out).
        """
        ...

    def follower_reset(self, state: PortState, x: float) -> PortState:
        """(Re-)engage the follower port at the measured position ``x``: no jump, energies kept."""
        ...


class _Law:
    """What the three laws share: their parameters (checked against the law's type) and the reset."""

    kind: ClassVar[CouplingKind]
    params_type: ClassVar[type]
    __slots__ = ("params",)

    def __init__(self, params=None):
        if params is None:
            params = self.params_type()
        if not isinstance(params, self.params_type):
            raise TypeError(f"{type(self).__name__}: params must be {self.params_type.__name__}, "
                            f"got {type(params).__name__}")
        self.params = params

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.params!r})"

    def follower_reset(self, state: PortState, x: float) -> PortState:
        return _engage(state, x)


def _book_at_tool(state: PortState, f_s: float, x_meas: float, dt: float, **updates) -> PortState:
    """direct, tdpa follower: book the work at the tool over the last tick, the measured step times
    the mean of the forces measured at its ends (exact for a spring); keep ``x_meas`` and ``f_s`` for
    the next tick and set ``updates``."""
    if state.x_meas_prev is None:
        return replace(state, x_meas_prev=x_meas, f_measured=f_s, **updates)
    return _account(state, 0.5 * (state.f_measured + f_s) * (x_meas - state.x_meas_prev) / dt, dt,
                    x_meas_prev=x_meas, f_measured=f_s, **updates)


# ---------------------------------------------------------------------------- direct
class DirectCoupling(_Law):
    """Position-force without passivity control (the baseline): the follower servoes to the
    master's position, the master renders the follower's force as last received. The observers
    are computed but nothing acts on them."""

    kind = CouplingKind.DIRECT
    params_type = DirectParams
    __slots__ = ()

    def master_step(self, state, v_m, f_fb, incoming, dt, v_smooth=None, rtt_s=None):
        state = _heard(state, incoming)
        f = f_fb or 0.0
        state = _account(state, -f * v_m, dt)
        return state, f, state.packet()

    def follower_step(self, state, x_ref, f_s, incoming, dt, x_meas=None, servo_response=1.0, rtt_s=None):
        state = _heard(state, incoming)
        state = _book_at_tool(state, f_s, state.x if x_meas is None else x_meas, dt, x=x_ref, x_ref_prev=x_ref)
        return state, x_ref, state.packet()


# ---------------------------------------------------------------------------- wave
def _received_wave(state: PortState, incoming: PortPacket | None, dt: float) -> tuple[float, float]:
    """The wave to use this tick and the energy it carries: the new one, else the last one held,
    scaled down so the energy consumed never exceeds what the peer reports having sent."""
    w = incoming.wave if incoming is not None else state.wave_last
    budget = max(0.0, state.peer_wave_energy - state.wave_used)
    energy = 0.5 * w * w * dt
    if energy > budget:
        w = math.copysign(math.sqrt(2.0 * budget / dt), w) if budget > 0 else 0.0
        energy = budget
    return w, energy


class WaveCoupling(_Law):
    """Wave variables (Niemeyer & Slotine) with impedance matching at the follower, an energy-limited
    hold of lost waves, and drift correction paid from the matching damper's reserve."""

    kind = CouplingKind.WAVE
    params_type = WaveParams
    __slots__ = ("_root",)

    def __init__(self, params: WaveParams | None = None):
        super().__init__(params)
        self._root = math.sqrt(2.0 * self.params.impedance)  # sqrt(2b)

    def master_step(self, state, v_m, f_fb, incoming, dt, v_smooth=None, rtt_s=None):
        state = _heard(state, incoming)
        v = v_m if v_smooth is None else v_smooth  # the wave identity is exact for whichever velocity it is fed
        b, root = self.params.impedance, self._root
        w, used = _received_wave(state, incoming, dt)
        f = root * w - b * v
        u = root * v - w  # identity: -f v = (u^2 - w^2)/2
        state = _account(state, -f * v, dt, wave_last=incoming.wave if incoming is not None else state.wave_last,
                         wave_used=state.wave_used + used, wave_sent=state.wave_sent + 0.5 * u * u * dt)
        return state, f, PortPacket(u, state.e_in, state.e_out, state.wave_sent)

    def follower_step(self, state, x_ref, f_s, incoming, dt, x_meas=None, servo_response=1.0, rtt_s=None):
        state = _heard(state, incoming)
        p, root = self.params, self._root
        b = p.impedance
        u, used = _received_wave(state, incoming, dt)
        f_env = -f_s  # force the channel must push with
        # Matched termination: a virtual damper b in series makes the returned wave f_s/sqrt(2b),
        # so waves from the master are not reflected back in free space.
        v_w = (root * u - f_env) / (2.0 * b)
        w = f_s / root  # identity: f_s v_w - b v_w^2 = (w^2 - u^2)/2
        # Drift correction, paid from the termination's reserve: the energy its virtual damper
        # absorbed (b v_w^2) and not yet spent. The termination (damper + correction) stays
        # passive, so the correction is not channel energy and the wave identity stays exact.
        cutoff = p.drift_cutoff_force
        gate = max(0.0, 1.0 - abs(f_s) / cutoff) if cutoff > 0 else 0.0
        v_c = gate * _clip(p.drift_gain * (x_ref - state.x), p.drift_speed_max)
        reserve = state.reserve + b * v_w * v_w * dt
        spend = -f_s * v_c * dt
        if spend > reserve:
            v_c *= max(0.0, reserve) / spend
            spend = max(0.0, reserve)
        x = state.x + (v_w + v_c) * dt
        state = _account(state, f_s * v_w - b * v_w * v_w, dt, x=x, x_ref_prev=x_ref, reserve=reserve - spend,
                         wave_last=incoming.wave if incoming is not None else state.wave_last,
                         wave_used=state.wave_used + used, wave_sent=state.wave_sent + 0.5 * w * w * dt)
        # The wave identity holds for the velocity the port commands; a servo that lags its
        # setpoint moves otherwise and, against a stiff wall, adds energy (docs/coupling.md). So
        # aim the servo past x, to close servo_aim of the gap per tick (all of it would make
        # friction's steep velocity dependence an algebraic loop through the measured force).
        target = x if x_meas is None else x_meas + (x - x_meas) * max(1.0, p.servo_aim / servo_response)
        return state, target, PortPacket(w, state.e_in, state.e_out, state.wave_sent)


# ---------------------------------------------------------------------------- tdpa
def tank_size(p: TdpaParams, rtt_s: float | None) -> float:
    """TDPA: the most budget a port may hold (J; 0: unbounded) for a round-trip time (s; None:
    not known yet, read as long): ``tank_min + (tank_max - tank_min)·exp(-rtt/tank_rtt)``.
    Energy held across a long round trip comes back late, as fuel for an oscillation; across a
    short one it lets a port yield before its peer's refund arrives."""
    if p.tank_max <= 0:
        return 0.0
    if rtt_s is None:
        return p.tank_min
    return p.tank_min + (p.tank_max - p.tank_min) * math.exp(-max(0.0, rtt_s) / p.tank_rtt)


def stopping_travel(p: TdpaParams, v: float) -> float:
    """TDPA follower: how far the device still travels (m or rad, >= 0) when commanded to stop while
    moving at ``v``: ``v^2/(2 brake_decel) + |v| brake_lag_s``; 0 for a servo that stops where commanded."""
    if p.brake_decel <= 0:
        return 0.0
    return v * v / (2.0 * p.brake_decel) + abs(v) * p.brake_lag_s


def _stop_reserve(p: TdpaParams, travel: float, f_s: float) -> float:
    """TDPA follower: the energy (J) a stop over ``travel`` may book against ``f_s``, bounded as a step
    of that length is (:func:`_planned_step`): (|f_s| + j/2)·d + k·d^2/2."""
    return (abs(f_s) + 0.5 * p.force_jump_bound) * travel + 0.5 * p.stiffness_bound * travel * travel


def _budget(p: TdpaParams, state: PortState, rtt_s: float | None, committed: float = 0.0) -> tuple[PortState, float]:
    """TDPA: the energy this port may still let out (J, >= 0), i.e. its split observer: what the
    peer put in, as heard, minus what this port let out and what the tank bound dissipated.
    Budget above :func:`tank_size` (plus ``committed``: energy already owed, a stop under way or a
    drift to return) is dissipated for good, so no port holds a large store of old energy that
    could feed a sustained oscillation or be released at once."""
    level = state.observed_split
    cap = tank_size(p, rtt_s)
    if cap > 0:
        cap += committed
    if cap > 0 and level > cap:
        state = replace(state, burned=state.burned + level - cap)
        level = cap
    return state, max(0.0, level)


def _planned_step(p: TdpaParams, state: PortState, lead: float, f_s: float, servo_response: float,
                  allowed: float, step_max: float | None = None) -> tuple[PortState, float]:
    """TDPA follower's passivity controller (admittance type) on the command: the servo moves by d,
    at most r·s·lead in the next tick (r = servo_response; it does not overshoot), against a force
    that changes by at most k·|d| + j (k = stiffness_bound, j = force_jump_bound), so the energy
    booked next tick (the mean force times d) is at most -f_s·d + (k·d^2 + j·|d|)/2; the largest
    s in [0, 1] within the budget ``allowed``. ``step_max``: the most a device whose reference is
    speed- and acceleration-limited moves in one tick, whatever the lead (then d = min(r·s·lead,
    step_max)). Returns (state, lead scaled by s)."""
    full = servo_response * lead
    step = full if step_max is None or abs(full) <= step_max else math.copysign(step_max, full)
    a = 0.5 * p.stiffness_bound * step * step
    b = -f_s * step + 0.5 * p.force_jump_bound * abs(step)
    if a + b > allowed:
        if a > 0:
            s = (-b + math.sqrt(b * b + 4.0 * a * allowed)) / (2.0 * a)
        else:
            s = allowed / b  # here a == 0, so b > allowed >= 0
        s = max(0.0, min(1.0, s))  # of the step; below step_max, so the lead shrinks as s·step/full
        state = replace(state, dissipated=state.dissipated + (a + b) - (a * s * s + b * s))
        lead *= s * step / full
    return state, lead


def _master_damping(p: TdpaParams, state: PortState, dt: float, rtt_s: float | None) -> tuple[PortState, float]:
    """TDPA master: the damping b_m to render this tick (>= 0, so always passive for the operator).

    b_m is the follower's energy source. With ``damping_fill`` it acts only while the follower's
    budget, as estimated here, is below damping_fill x its tank (:func:`tank_size`), in proportion to
    the shortfall: where the follower has energy, the handle renders the follower's force alone. The
    estimate: this port's input through a first-order lag of one round trip (what the follower has
    heard of it, less what it spent meanwhile that has not come back yet) minus the follower's output
    as heard (its e_out includes what its tank bound dissipated). Over long round trips, where more
    energy is in flight than the level holds, the estimate is not trusted and b_m acts in full."""
    damping = master_damping(p, rtt_s)
    if p.damping_fill <= 0 or damping <= 0:
        return state, damping
    rtt = rtt_s if rtt_s is not None else p.tank_rtt
    lagged = state.e_in_lagged + (state.e_in - state.e_in_lagged) * (1.0 - math.exp(-dt / max(rtt, dt)))
    state = replace(state, e_in_lagged=lagged)
    level = p.damping_fill * tank_size(p, rtt_s)
    if level <= 0:
        return state, damping
    shortfall = max(0.0, min(1.0, 1.0 - (lagged - state.peer_e_out) / level))
    # The estimate is only as good as the energy in flight over a round trip (e_in - lagged, this
    # port's input rate times the round trip) is small against the level: trust it that far.
    trust = max(0.0, 1.0 - (state.e_in - lagged) / level)
    return state, damping * (1.0 - trust * (1.0 - shortfall))


def master_damping(p: TdpaParams, rtt_s: float | None) -> float:
    """TDPA master: b_m for a round trip (s; None: not known yet, read as long), from master_damping
    at zero to master_damping_long at damping_rtt and beyond."""
    if p.master_damping_long <= 0:
        return p.master_damping
    reach = 1.0 if rtt_s is None else min(1.0, max(0.0, rtt_s) / p.damping_rtt)
    return p.master_damping + (p.master_damping_long - p.master_damping) * reach


class TdpaCoupling(_Law):
    """Time-domain passivity (Ryu & Hannaford; delayed two-port form): a passivity observer and
    controller at both ports, each port's budget bounded by a tank that shrinks with the round trip."""

    kind = CouplingKind.TDPA
    params_type = TdpaParams
    __slots__ = ()

    def master_step(self, state, v_m, f_fb, incoming, dt, v_smooth=None, rtt_s=None):
        state = _heard(state, incoming)
        p = self.params
        state, damping = _master_damping(p, state, dt, rtt_s)
        f = (f_fb or 0.0) - damping * (v_m if v_smooth is None else v_smooth)
        if p.force_rate > 0:
            # Recovery limit: |f| may grow only gradually after a cut (shrinking |f| is always
            # passive for the channel), so the controller does not chatter bang-bang.
            bound = abs(state.f_rendered) + p.force_rate * dt
            if abs(f) > bound:
                f = math.copysign(bound, f)
        out = f * v_m * dt  # energy the channel would hand to the operator this tick
        state, allowed = _budget(p, state, rtt_s)
        if out > 0 and out > allowed:
            # Passivity controller (impedance type): a variable damper along v_m removes the excess.
            state = replace(state, dissipated=state.dissipated + out - allowed)
            f = f * (allowed / out)
        state = _account(state, -f * v_m, dt, f_rendered=f)
        return state, f, state.packet()

    def follower_step(self, state, x_ref, f_s, incoming, dt, x_meas=None, servo_response=1.0, rtt_s=None):
        state = _heard(state, incoming)
        p = self.params
        if x_meas is None:
            x_meas = state.x
        v_meas = 0.0 if state.x_meas_prev is None else (x_meas - state.x_meas_prev) / dt
        state = _book_at_tool(state, f_s, x_meas, dt)  # before the budget: the booking is part of it
        prev = state.x_ref_prev if state.x_ref_prev is not None else x_ref
        drift = prev - state.x
        v_drift = _clip(p.drift_gain * drift, p.drift_speed_max)
        weight = 1.0
        if v_drift * f_s < 0 and p.push_cutoff_force > 0:
            # Drift correction that would push against the environment: free space only, so in
            # contact the follower moves with the master and can hand the wall's energy back.
            weight = max(0.0, 1.0 - max(0.0, abs(f_s) - p.push_friction) / p.push_cutoff_force)
            v_drift *= weight
        v = (x_ref - prev) / dt + v_drift
        lead = state.x + v * dt - x_meas  # where the servo is sent, relative to where it is
        # A device that brakes along a reference profile (brake_decel > 0) goes on after any command:
        # the energy of that stop is kept in reserve, so a cut never finds the budget spent.
        stop = stopping_travel(p, v_meas)
        reserve = _stop_reserve(p, stop, f_s)
        # The position the controller gives up is drift, returned later when the budget allows: the
        # tank may hold the energy of that return too, as far as the drift correction may act (in
        # free space; not into a wall), or a long round trip's small tank would burn it.
        owed = weight * (abs(f_s) + 0.5 * p.force_jump_bound) * abs(drift)
        state, allowed = _budget(p, state, rtt_s, reserve + owed)
        # Such a device moves at most (|v| + 2 decel dt) dt in the next tick (its reference may speed up
        # by decel dt, and the servo catch up as much again).
        step_max = (abs(v_meas) + 2.0 * p.brake_decel * dt) * dt if p.brake_decel > 0 else None
        state, cut = _planned_step(p, state, lead, f_s, servo_response, max(0.0, allowed - reserve), step_max)
        if stop > 0 and cut != lead:
            # Cut: send the device no shorter than where its braking alone takes it; a command short
            # of that would make it brake past and come back, travelling twice against the friction.
            # (Not the whole reserved travel: a target further than the braking distance would have
            # its reference speed up again.)
            # A stop point once sent stays put (never past the last command): recomputed from each new
            # measurement it would run ahead of a device braking along it, which then never brakes.
            direction = math.copysign(1.0, v_meas)
            floor = min(0.5 * v_meas * v_meas / p.brake_decel, direction * (state.x - x_meas))
            cut = direction * max(direction * cut, floor)
        x = x_meas + cut
        state = replace(state, x=x, x_ref_prev=x_ref)
        return state, x, state.packet()


# ---------------------------------------------------------------------------- the registry
COUPLING_LAWS: dict[CouplingKind, type[DirectCoupling | WaveCoupling | TdpaCoupling]] = {
    law.kind: law for law in (DirectCoupling, WaveCoupling, TdpaCoupling)
}


def _coupling_kind(kind: CouplingKind | str) -> CouplingKind:
    try:
        return CouplingKind(kind)
    except ValueError:
        raise ValueError(f"unknown coupling kind {kind!r}: expected one of {', '.join(COUPLING_KINDS)}") from None


def coupling_law(kind: CouplingKind | str, params=None) -> CouplingLaw:
    """The law for ``kind`` (a :class:`CouplingKind` or its value), for one DOF.

    params: the law's own parameters (e.g. :class:`TdpaParams` for ``tdpa``), a :class:`DofParams`
    (its part for ``kind`` is used), or None (the law's parameter defaults). An unknown kind
    raises ValueError, parameters of another law TypeError."""
    kind = _coupling_kind(kind)
    law = COUPLING_LAWS.get(kind)
    if law is None:
        raise ValueError(f"coupling kind {kind.value!r} has no law in COUPLING_LAWS")
    return law(params.of(kind) if isinstance(params, DofParams) else params)


# ---------------------------------------------------------------------------- three DOFs
class _Ports:
    """One site's ports for the three DOFs: their laws (chosen once, from the kind), states and last
    outgoing packets. ``params``: three :class:`DofParams`, or three of the law's own parameters."""

    def __init__(self, kind: CouplingKind | str = CouplingKind.DIRECT,
                 params: tuple[DofParams, DofParams, DofParams] = DEFAULT_PARAMS):
        self.laws: tuple[CouplingLaw, ...] = tuple(coupling_law(kind, p) for p in params)
        if len(self.laws) != 3:
            raise ValueError(f"params: one per DOF (T, R, B), got {len(self.laws)}")
        self.kind = self.laws[0].kind
        self.params = tuple(law.params for law in self.laws)  # the law's own, per DOF
        self.states = [PortState(), PortState(), PortState()]
        self.packets = [PortPacket(), PortPacket(), PortPacket()]


class MasterCoupling(_Ports):
    """The master port for the three DOFs; holds the states and calls :meth:`CouplingLaw.master_step`."""

    def step(self, v_m, f_fb, incoming, dt: float, v_smooth=None, rtt_s: float | None = None) -> list[float]:
        """v_m (3,), f_fb (3,) or None, incoming: list of 3 PortPacket or None, v_smooth (3,) or None
        -> force (3,), port units. See :meth:`CouplingLaw.master_step`."""
        forces = []
        for i, law in enumerate(self.laws):
            self.states[i], f, self.packets[i] = law.master_step(
                self.states[i], v_m[i], None if f_fb is None else f_fb[i], None if incoming is None else incoming[i],
                dt, None if v_smooth is None else v_smooth[i], rtt_s)
            forces.append(f)
        return forces


class FollowerCoupling(_Ports):
    """The follower port for the three DOFs; holds the states and calls :meth:`CouplingLaw.follower_step`."""

    def reset(self, x) -> None:
        self.states = [law.follower_reset(s, float(xi)) for law, s, xi in zip(self.laws, self.states, x)]

    def forget_peer(self) -> None:
        """A new master session: its cumulative values start again from zero, so do ours."""
        self.states = [PortState(x=s.x) for s in self.states]
        self.packets = [PortPacket(), PortPacket(), PortPacket()]

    def step(self, x_ref, f_s, incoming, dt: float, x_meas=None, servo_response=1.0,
             rtt_s: float | None = None) -> list[float]:
        """x_ref (3,), f_s (3,), incoming: 3 PortPacket or None, x_meas (3,) or None, servo_response:
        one for all DOFs or (3,) -> commanded position (3,), port units. See :meth:`CouplingLaw.follower_step`."""
        responses = (servo_response,) * 3 if isinstance(servo_response, (int, float)) else servo_response
        out = []
        for i, law in enumerate(self.laws):
            self.states[i], x, self.packets[i] = law.follower_step(
                self.states[i], x_ref[i], f_s[i], None if incoming is None else incoming[i], dt,
                None if x_meas is None else x_meas[i], responses[i], rtt_s)
            out.append(x)
        return out


# ---------------------------------------------------------------------------- wire form
def packet_to_wire(kind: CouplingKind, packets):
    """Three :class:`PortPacket` -> ``telecath.core.messages.CouplingPacket``."""
    return CouplingPacket(kind=kind.value, wave=tuple(p.wave for p in packets), e_in=tuple(p.e_in for p in packets),
                          e_out=tuple(p.e_out for p in packets), wave_energy=tuple(p.wave_energy for p in packets))


def packet_from_wire(packet) -> list[PortPacket] | None:
    """``telecath.core.messages.CouplingPacket`` (or None) -> three :class:`PortPacket` (or None)."""
    if packet is None:
        return None
    return [PortPacket(packet.wave[i], packet.e_in[i], packet.e_out[i], packet.wave_energy[i]) for i in range(3)]
