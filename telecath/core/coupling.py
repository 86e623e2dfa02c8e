"""Bilateral coupling laws, one port per site and per DOF: ``direct``, ``wave``, ``tdpa``.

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
from dataclasses import dataclass, replace
from typing import NamedTuple

POSITION_SI: tuple[float, float, float] = (1e-3, math.pi / 180.0, math.pi / 180.0)  # mm, deg, deg -> m, rad, rad
FORCE_SI: tuple[float, float, float] = (1.0, 1e-3, 1e-3)  # N, mN·m, mN·m -> N, N·m, N·m


class CouplingKind(str, enum.Enum):
    DIRECT = "direct"  # position-force, no passivity control (the baseline)
    WAVE = "wave"  # wave variables with impedance matching and energy-limited hold
    TDPA = "tdpa"  # time-domain passivity: observer + controller at both ports


COUPLING_KINDS = tuple(k.value for k in CouplingKind)


@dataclass(frozen=True)
class DofParams:
    """Coupling parameters of one DOF, port units.

    wave_impedance: b of the wave transform (N·s/m, or N·m·s/rad), > 0.
    master_damping: virtual damping at the master port (same units as b); with ``tdpa``
        it is the energy source that lets the follower overcome friction.
    drift_gain: 1/s, rate at which the follower's commanded position returns to the
        master's position in free space, when passivity allows.
    drift_speed_max: bound on the drift-correction velocity (m/s or rad/s).
    free_force: drift correction acts with weight max(0, 1 - |f_s|/free_force) (wave: always;
        tdpa: when it would push against f_s), i.e. only in (near) free space (N or N·m).
    The tdpa-only bounds (force_rate, stiffness_bound, force_jump_bound, tank_*) are explained
    where they are declared and in docs/coupling.md.
    """

    wave_impedance: float = 5.0
    master_damping: float = 0.0
    drift_gain: float = 10.0
    drift_speed_max: float = 0.02
    free_force: float = 0.05
    force_rate: float = 0.0  # tdpa master: after the PC cut the force, |f| recovers at most this fast (per s; 0: any)
    stiffness_bound: float = 0.0  # tdpa follower: the environment's stiffest response (N/m or N·m/rad), see docs
    force_jump_bound: float = 0.0  # tdpa follower: the largest force step not due to motion (N or N·m: friction flips)
    tank_max: float = 0.0  # tdpa: a port's usable budget at zero round-trip time (J); more is dissipated (0: unbounded)
    tank_min: float = 0.0  # tdpa: ... at long round-trip times (J, <= tank_max); see tank_size
    tank_rtt: float = 0.005  # tdpa: round-trip time (s, > 0) over which the bound falls from tank_max towards tank_min
    wave_servo_aim: float = 0.5  # wave follower: fraction of the gap to its wave position the servo is aimed to close per tick

    def __post_init__(self) -> None:
        if not (math.isfinite(self.wave_impedance) and self.wave_impedance > 0):
            raise ValueError(f"wave_impedance: must be > 0, got {self.wave_impedance!r}")
        for name in ("master_damping", "drift_gain", "drift_speed_max", "free_force", "force_rate", "stiffness_bound",
                     "force_jump_bound", "tank_max", "tank_min", "tank_rtt", "wave_servo_aim"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name}: must be finite and >= 0, got {value!r}")
        if not self.tank_rtt > 0:
            raise ValueError(f"tank_rtt: must be > 0 s, got {self.tank_rtt!r}")
        if self.tank_min > self.tank_max:
            raise ValueError(f"tank_min: must be <= tank_max, got {self.tank_min!r} > {self.tank_max!r}")


# Defaults per DOF (T, R, B), tuned for the master/follower models of sim/ and master_site/.
DEFAULT_PARAMS: tuple[DofParams, DofParams, DofParams] = (
    # stiffness_bound T: the stiffest wall (2000 N/m) plus its damping over one 1 kHz tick, with margin;
    # force_jump_bound: a Coulomb friction reversal (2 x 0.02 N insertion, 2 x 0.05 mN·m rotation), with
    # margin; tank T: 300 µJ at zero round trip down to 30 µJ (about one master encoder count, 75 µm,
    # at 0.4 N) at long ones, from lockstep sweeps (see docs/coupling.md).
    DofParams(wave_impedance=5.0, master_damping=5.0, drift_gain=10.0, drift_speed_max=0.02, free_force=0.05,
              force_rate=30.0, stiffness_bound=5000.0, force_jump_bound=0.05, tank_max=3e-4, tank_min=3e-5,
              tank_rtt=0.005),
    DofParams(wave_impedance=2e-4, master_damping=1e-4, drift_gain=10.0, drift_speed_max=0.5, free_force=2e-4,
              force_rate=0.1, stiffness_bound=0.05, force_jump_bound=2e-4),
    DofParams(wave_impedance=2e-4, master_damping=1e-4, drift_gain=10.0, drift_speed_max=0.5, free_force=2e-4,
              force_rate=0.1, stiffness_bound=0.05, force_jump_bound=2e-4),
)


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
    """State of one port (master or follower) of one DOF."""

    e_in: float = 0.0
    e_out: float = 0.0
    wave_sent: float = 0.0  # cumulative energy of the waves sent (J)
    wave_used: float = 0.0  # cumulative energy of the peer's waves consumed (J)
    wave_last: float = 0.0  # last wave received (held while none arrives, within the energy budget)
    peer_e_in: float = 0.0  # newest (largest) cumulative values heard from the peer
    peer_e_out: float = 0.0
    peer_wave_energy: float = 0.0
    dissipated: float = 0.0  # energy removed by the passivity controller (J)
    x: float = 0.0  # follower only: commanded position (m or rad)
    x_ref_prev: float | None = None  # follower only: previous master position
    x_meas_prev: float | None = None  # follower only: measured position at the previous tick
    f_prev: float = 0.0  # the force of the last tick: master, tdpa recovery rate limit; follower, measured
    reserve: float = 0.0  # wave follower only: energy its matching damper absorbed, not yet spent on drift (J)
    burned: float = 0.0  # tdpa: budget above tank_max dissipated (J, cumulative)

    def packet(self) -> PortPacket:
        return PortPacket(0.0, self.e_in, self.e_out, self.wave_sent)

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


def tank_size(p: DofParams, rtt_s: float | None) -> float:
    """TDPA: the most budget a port may hold (J; 0: unbounded) for a round-trip time (s; None:
    not known yet, read as long): ``tank_min + (tank_max - tank_min)·exp(-rtt/tank_rtt)``.
    Energy held across a long round trip comes back late, as fuel for an oscillation; across a
    short one it lets a port yield before its peer's refund arrives."""
    if p.tank_max <= 0:
        return 0.0
    if rtt_s is None:
        return p.tank_min
    return p.tank_min + (p.tank_max - p.tank_min) * math.exp(-max(0.0, rtt_s) / p.tank_rtt)


def _budget(p: DofParams, state: PortState, rtt_s: float | None) -> tuple[PortState, float]:
    """TDPA: the energy this port may still let out (J, >= 0), i.e. its split observer: what the
    peer put in, as heard, minus what this port let out and what the tank bound dissipated.
    Budget above :func:`tank_size` is dissipated for good, so no port holds a large store of
    old energy that could feed a sustained oscillation or be released at once."""
    level = state.observed_split
    cap = tank_size(p, rtt_s)
    if cap > 0 and level > cap:
        state = replace(state, burned=state.burned + level - cap)
        level = cap
    return state, max(0.0, level)


def _account(state: PortState, power_in: float, dt: float) -> PortState:
    """Add power flowing into the channel (W) over dt to e_in or e_out."""
    e = power_in * dt
    if e >= 0:
        return replace(state, e_in=state.e_in + e)
    return replace(state, e_out=state.e_out - e)


# ---------------------------------------------------------------------------- master port
def master_step(kind: CouplingKind, p: DofParams, state: PortState, v_m: float, f_fb: float | None,
                incoming: PortPacket | None, dt: float, v_smooth: float | None = None,
                rtt_s: float | None = None) -> tuple[PortState, float, PortPacket]:
    """One tick of the master port of one DOF.

    v_m: handle velocity mapped to port units, for the energy bookkeeping: with an encoder,
    the displacement of the last tick over dt (quantized, not filtered: a filtered velocity
    lags, and a force paired with a lagging velocity leaks energy the observer cannot see).
    v_smooth: a filtered velocity for the damping terms and the wave transform (default v_m).
    f_fb: the follower's measured force as last received (None when there is none or it is
    stale; read as 0); incoming: the follower's packet if a new one arrived this tick.
    rtt_s: the measured round-trip time (s), for the tdpa tank (:func:`tank_size`).
    Returns (state, force on the handle, packet out).
    """
    state = _heard(state, incoming)
    v_s = v_m if v_smooth is None else v_smooth
    if kind is CouplingKind.WAVE:
        v_m = v_s  # the wave identity is exact for whichever velocity it is fed
        b = p.wave_impedance
        w, used = _received_wave(state, incoming, dt)
        f = math.sqrt(2.0 * b) * w - b * v_m
        u = math.sqrt(2.0 * b) * v_m - w  # identity: -f v_m = (u^2 - w^2)/2
        state = replace(state, wave_last=incoming.wave if incoming is not None else state.wave_last,
                        wave_used=state.wave_used + used, wave_sent=state.wave_sent + 0.5 * u * u * dt)
        state = _account(state, -f * v_m, dt)
        return state, f, PortPacket(u, state.e_in, state.e_out, state.wave_sent)

    f = (f_fb or 0.0) - p.master_damping * v_s if kind is CouplingKind.TDPA else (f_fb or 0.0)
    if kind is CouplingKind.TDPA:
        if p.force_rate > 0:
            # Recovery limit: |f| may grow only gradually after a cut (shrinking |f| is always
            # passive for the channel), so the controller does not chatter bang-bang.
            bound = abs(state.f_prev) + p.force_rate * dt
            if abs(f) > bound:
                f = math.copysign(bound, f)
        out = f * v_m * dt  # energy the channel would hand to the operator this tick
        state, allowed = _budget(p, state, rtt_s)
        if out > 0:
            if out > allowed:
                # Passivity controller (impedance type): a variable damper along v_m removes the excess.
                f_pc = f * (allowed / out)
                state = replace(state, dissipated=state.dissipated + out - allowed)
                f = f_pc
        state = replace(state, f_prev=f)
    state = _account(state, -f * v_m, dt)
    return state, f, state.packet()


# ---------------------------------------------------------------------------- follower port
def follower_reset(state: PortState, x: float) -> PortState:
    """(Re-)engage at the measured position ``x``: no jump, energies kept."""
    return replace(state, x=x, x_ref_prev=None, x_meas_prev=None, wave_last=0.0)


def follower_step(kind: CouplingKind, p: DofParams, state: PortState, x_ref: float, f_s: float,
                  incoming: PortPacket | None, dt: float, x_meas: float | None = None,
                  servo_response: float = 1.0, rtt_s: float | None = None) -> tuple[PortState, float, PortPacket]:
    """One tick of the follower port of one DOF.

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
    state = _heard(state, incoming)
    drift = x_ref - state.x
    if kind is CouplingKind.WAVE:
        b = p.wave_impedance
        u, used = _received_wave(state, incoming, dt)
        f_env = -f_s  # force the channel must push with
        # Matched termination: a virtual damper b in series makes the returned wave f_s/sqrt(2b),
        # so waves from the master are not reflected back in free space.
        v_w = (math.sqrt(2.0 * b) * u - f_env) / (2.0 * b)
        w = f_s / math.sqrt(2.0 * b)  # identity: f_s v_w - b v_w^2 = (w^2 - u^2)/2
        # Drift correction, paid from the termination's reserve: the energy its virtual damper
        # absorbed (b v_w^2) and not yet spent. The termination (damper + correction) stays
        # passive, so the correction is not channel energy and the wave identity stays exact.
        gate = max(0.0, 1.0 - abs(f_s) / p.free_force) if p.free_force > 0 else 0.0
        v_c = gate * _clip(p.drift_gain * drift, p.drift_speed_max)
        reserve = state.reserve + b * v_w * v_w * dt
        spend = -f_s * v_c * dt
        if spend > reserve:
            v_c *= max(0.0, reserve) / spend
            spend = max(0.0, reserve)
        state = replace(state, wave_last=incoming.wave if incoming is not None else state.wave_last,
                        wave_used=state.wave_used + used, wave_sent=state.wave_sent + 0.5 * w * w * dt,
                        reserve=reserve - spend)
        state = _account(state, f_s * v_w - b * v_w * v_w, dt)
        x = state.x + (v_w + v_c) * dt
        state = replace(state, x=x, x_ref_prev=x_ref)
        # The wave identity holds for the velocity the port commands; a servo that lags its
        # setpoint moves otherwise and, against a stiff wall, adds energy (see tdpa below; at
        # 2000 N/m and 100 ms the contact went unstable). So aim the servo past x, to close
        # wave_servo_aim of the gap per tick (all of it would make friction's steep velocity
        # dependence an algebraic loop through the measured force: a dither).
        target = x if x_meas is None else x_meas + (x - x_meas) * max(1.0, p.wave_servo_aim / servo_response)
        return state, target, PortPacket(w, state.e_in, state.e_out, state.wave_sent)

    # The work at the tool over the last tick: the measured step times the mean of the forces
    # measured at its ends (exact for a spring).
    if x_meas is None:
        x_meas = state.x
    if state.x_meas_prev is not None:
        state = _account(state, 0.5 * (state.f_prev + f_s) * (x_meas - state.x_meas_prev) / dt, dt)
    state = replace(state, x_meas_prev=x_meas, f_prev=f_s)
    if kind is CouplingKind.DIRECT:
        x = x_ref
    else:
        prev = state.x_ref_prev if state.x_ref_prev is not None else x_ref
        v_drift = _clip(p.drift_gain * (prev - state.x), p.drift_speed_max)
        if v_drift * f_s < 0 and p.free_force > 0:
            # Drift correction that would push against the environment: free space only, so in
            # contact the follower moves with the master and can hand the wall's energy back.
            v_drift *= max(0.0, 1.0 - abs(f_s) / p.free_force)
        v = (x_ref - prev) / dt + v_drift
        lead = state.x + v * dt - x_meas  # where the servo is sent, relative to where it is
        # Passivity controller (admittance type) on the command: the servo moves by d, at most
        # r·s·lead in the next tick (r = servo_response; it does not overshoot), against a force
        # that changes by at most k·|d| + j (k = stiffness_bound, j = force_jump_bound), so the
        # energy booked next tick (the mean force times d) is at most
        # -f_s·d + (k·d^2 + j·|d|)/2 ; choose the largest s in [0, 1] within the budget.
        # The position given up is drift, returned later when the budget allows.
        state, allowed = _budget(p, state, rtt_s)
        step = servo_response * lead
        a = 0.5 * p.stiffness_bound * step * step
        b = -f_s * step + 0.5 * p.force_jump_bound * abs(step)
        if a + b > allowed:
            if a > 0:
                s = (-b + math.sqrt(b * b + 4.0 * a * allowed)) / (2.0 * a)
            else:
                s = allowed / b  # here a == 0, so b > allowed >= 0
            s = max(0.0, min(1.0, s))
            state = replace(state, dissipated=state.dissipated + (a + b) - (a * s * s + b * s))
            lead *= s
        x = x_meas + lead
    state = replace(state, x=x, x_ref_prev=x_ref)
    return state, x, state.packet()


def _clip(value: float, bound: float) -> float:
    return max(-bound, min(bound, value))


# ---------------------------------------------------------------------------- three DOFs
class _Ports:
    """One site's ports for the three DOFs: their states and last outgoing packets."""

    def __init__(self, kind: CouplingKind | str = CouplingKind.DIRECT,
                 params: tuple[DofParams, DofParams, DofParams] = DEFAULT_PARAMS):
        self.kind = CouplingKind(kind)
        self.params = params
        self.states = [PortState(), PortState(), PortState()]
        self.packets = [PortPacket(), PortPacket(), PortPacket()]


class MasterCoupling(_Ports):
    """The master port for the three DOFs; holds the states and calls :func:`master_step`."""

    def step(self, v_m, f_fb, incoming, dt: float, v_smooth=None, rtt_s: float | None = None) -> list[float]:
        """v_m (3,), f_fb (3,) or None, incoming: list of 3 PortPacket or None, v_smooth (3,) or None
        -> force (3,), port units. See :func:`master_step`."""
        forces = []
        for i in range(3):
            self.states[i], f, self.packets[i] = master_step(
                self.kind, self.params[i], self.states[i], v_m[i], None if f_fb is None else f_fb[i],
                None if incoming is None else incoming[i], dt, None if v_smooth is None else v_smooth[i], rtt_s)
            forces.append(f)
        return forces


class FollowerCoupling(_Ports):
    """The follower port for the three DOFs; holds the states and calls :func:`follower_step`."""

    def reset(self, x) -> None:
        self.states = [follower_reset(s, float(xi)) for s, xi in zip(self.states, x)]

    def forget_peer(self) -> None:
        """A new master session: its cumulative values start again from zero, so do ours."""
        self.states = [PortState(x=s.x) for s in self.states]
        self.packets = [PortPacket(), PortPacket(), PortPacket()]

    def step(self, x_ref, f_s, incoming, dt: float, x_meas=None, servo_response: float = 1.0,
             rtt_s: float | None = None) -> list[float]:
        """x_ref (3,), f_s (3,), incoming: 3 PortPacket or None, x_meas (3,) or None -> commanded
        position (3,), port units. See :func:`follower_step`."""
        out = []
        for i in range(3):
            self.states[i], x, self.packets[i] = follower_step(
                self.kind, self.params[i], self.states[i], x_ref[i], f_s[i],
                None if incoming is None else incoming[i], dt, None if x_meas is None else x_meas[i],
                servo_response, rtt_s)
            out.append(x)
        return out


# ---------------------------------------------------------------------------- wire form
def packet_to_wire(kind: CouplingKind, packets):
    """Three :class:`PortPacket` -> ``telecath.core.messages.CouplingPacket``."""
    from telecath.core.messages import CouplingPacket

    return CouplingPacket(kind=kind.value, wave=tuple(p.wave for p in packets), e_in=tuple(p.e_in for p in packets),
                          e_out=tuple(p.e_out for p in packets), wave_energy=tuple(p.wave_energy for p in packets))


def packet_from_wire(packet) -> list[PortPacket] | None:
    """``telecath.core.messages.CouplingPacket`` (or None) -> three :class:`PortPacket` (or None)."""
    if packet is None:
        return None
    return [PortPacket(packet.wave[i], packet.e_in[i], packet.e_out[i], packet.wave_energy[i]) for i in range(3)]
