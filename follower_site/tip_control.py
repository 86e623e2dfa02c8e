"""Closed-loop tip tracking at the follower: tip setpoint + tracker samples -> handler joint command.

Pure (no clock, no I/O): :meth:`TipController.step` takes the time, the measured handler joints, the
tip target and the tracker samples that arrived, and returns the joints to servo to. It runs inside
:class:`follower_site.core.FollowerCore`'s tick (docs/closed_loop.md).

The controller's model of the catheter, in *effective* coordinates x = (shaft T mm, shaft R deg, tip
bending angle deg) at the active section:

- the plant's handler joints q = (T, R, B) reach x through the shaft play (translation, torsion) and
  the knob's dead zone and Prandtl-Ishlinskii hysteresis (:mod:`sim.catheter.transmission`,
  :mod:`sim.catheter.knob`); the controller runs its own copy of those operators on the *measured*
  joints every tick, so it knows the model's play states;
- x reaches the tip through a :class:`~sim.catheter.runtime.TipMap` f(x) (cm), whose finite-difference
  Jacobian J0(x) (3x3) is the prior.

Each tick:

1. **Estimate.** Every tracker sample p (measured at t_m, delivered later) is compared with the model
   at the joints measured at t_m (a short history: the tracker's latency drops out). The model error
   b = p - f(x) is a random walk estimated per axis by a Kalman filter (process noise grows with the
   model's own motion), and a Broyden rank-one update learns a correction dJ of the Jacobian from
   tracker increments over baselines long enough to rise above the noise (bounded). Between samples
   the error is extrapolated along dJ: b(x) = b + dJ (x - x_b).
2. **Solve.** x* with f(x*) + b(x*) = target by damped least-squares Newton steps with J0 + dJ, warm
   started from the last solution moved by the ideal (design) inverse's change, so the branch (bend
   sign, roll turn) follows the operator's. The roll stays within ``max_roll_deviation_deg`` of the
   operator's and within ``roll_deviation_per_tip_deg`` per deg of the operator's tip angle: near
   straight a roll barely moves the tip, and a large one there (to lift the marker's sag) is one the
   next bend has to undo at the speed limit.
   **Feed-forward:** x* moves on along the target's rate (least-squares slope over ``rate_window_s``)
   mapped through J0 + dJ, damped toward the ideal inverse's rate where J is singular, for ``lead_s``:
   the drives' and the tip's lag are taken up in advance.
3. **Invert the nonlinearities.** Tip angle -> knob: the asymmetric tip curve, then the play operators
   given their current states, then the dead zone (each monotone: solved by bisection); shaft T, R ->
   handler T, R: the inverse of the play (of all handler positions giving the shaft position, the one
   closest to the last command: no needless motion inside the backlash band).
4. **Limit.** Translation stays inside ``feeder_reach_mm`` (a grip-insert-release feeder's stroke: past
   it the feeder regrips and T stalls for seconds) unless the operator's setpoint leaves it. Clamp to
   the joint range and move at most ``speed_fraction`` of the speed limit per DOF.

Without a tracker sample for ``tracker_timeout_s`` it runs on the model alone with the last error
estimate (``fallback``: open loop, and says so); after ``fallback_hold_s`` of that it reports
``lost`` and the core HOLDs. A fresh sample brings it back to ``closed``.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from telecath.core.joints import Joints, JointLimits
from telecath.core.messages import TrackerSample

CLOSED, FALLBACK, LOST, WAITING = "closed", "fallback", "lost", "waiting"
_FD_STEP = np.array([0.5, 0.5, 0.5])  # finite-difference steps of x: mm, deg, deg
_X_SCALE = np.array([1.0, 1.0, 1.0])


@dataclass(frozen=True)
class TipControlConfig:
    """Times in s, lengths in cm unless named. See the module docstring for what each does."""

    tracker_timeout_s: float = 0.15  # no sample for this long -> fallback (open loop on the model)
    fallback_hold_s: float = 2.0  # fallback for this long -> lost (the core HOLDs)
    measurement_noise_cm: float = 0.05  # tracker noise per axis (KF measurement variance)
    bias_drift_cm_per_sqrt_s: float = 0.02  # KF process noise while still
    bias_motion_ratio: float = 0.15  # KF process noise per cm of model tip motion
    broyden_rate: float = 0.2  # Broyden step (0: no Jacobian learning)
    broyden_baseline_cm: float = 0.4  # least predicted tip motion between two samples used for an update
    max_jacobian_correction: float = 0.5  # ||dJ|| <= this x ||J0|| (Frobenius)
    max_extrapolation_cm: float = 0.3  # |dJ (x - x_b)| is clipped to this
    damping: float = 0.003  # Levenberg damping of the Newton step (cm per unit of x)
    ideal_pull: float = 0.0005  # a weak pull of the solution toward the ideal inverse (cm per unit of x)
    # The solved shaft roll stays this close to the operator's, and within roll_deviation_per_tip_deg per deg of
    # the operator's tip angle: near straight, roll barely moves the tip; a large roll there (to lift the sag)
    # is one the next bend must undo at the speed limit.
    max_roll_deviation_deg: float = 30.0
    roll_deviation_per_tip_deg: float = 1.0
    newton_steps: int = 2
    solve_period_s: float = 0.004  # the target joints are solved at this period; the command moves toward them every tick
    speed_fraction: float = 0.95  # of the joint speed limits
    lead_s: float = 0.015  # velocity feed-forward: the joints are solved for where the target will be this much later
    rate_window_s: float = 0.03  # the target's rate is the least-squares slope of its last this many s
    rate_damping: float = 0.01  # cm per unit of x: where J is singular the feed-forward moves at the ideal's rate
    feeder_reach_mm: float | None = None  # handler T the feeder reaches without a regrip (None: no such end);
    # the command crosses it only where the operator's setpoint does (a grip-insert-release regrip stalls T for s)
    history_s: float = 0.5  # measured-joint history kept to align late samples (s)

    def __post_init__(self) -> None:
        for name in ("tracker_timeout_s", "fallback_hold_s", "measurement_noise_cm", "history_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"tip control {name}: must be > 0, got {getattr(self, name)!r}")
        if not 0 < self.speed_fraction <= 1:
            raise ValueError(f"tip control speed_fraction: must be in (0, 1], got {self.speed_fraction!r}")
        if not (0 <= self.lead_s < 1 and self.rate_window_s > 0):
            raise ValueError(f"tip control lead_s/rate_window_s: must be in [0, 1) / > 0, got "
                             f"{self.lead_s!r} / {self.rate_window_s!r}")
        if not 0 <= self.broyden_rate <= 1:
            raise ValueError(f"tip control broyden_rate: must be in [0, 1], got {self.broyden_rate!r}")


@dataclass(frozen=True)
class TipModel:
    """The controller's model: ``tip_map`` (sim.catheter.runtime.TipMap, its kinematics' knob model and
    ideal gain), ``knob`` (sim.catheter.knob.KnobParams), ``transmission`` (TransmissionParams)."""

    tip_map: object
    knob: object
    transmission: object

    @classmethod
    def of(cls, tip_map, knob=None, transmission=None) -> "TipModel":
        from sim.catheter.transmission import TransmissionParams

        return cls(tip_map, knob if knob is not None else tip_map.kinematics.knob,
                   transmission if transmission is not None else TransmissionParams())


@dataclass(frozen=True)
class TipControlOutput:
    command: Joints  # handler joints to servo to (within range and speed)
    state: str  # closed | fallback | lost | waiting
    error_cm: float | None  # |target - estimated tip| after the estimate (None: no estimate yet)


class TipController:
    """See the module docstring. ``limits``: the follower's joint limits; ``rate_hz``: how often
    :meth:`step` is called (for the speed limit when no time has passed yet)."""

    def __init__(self, model: TipModel, limits: JointLimits = JointLimits(),
                 config: TipControlConfig = TipControlConfig()):
        from sim.catheter import knob as knob_model
        from sim.catheter import transmission as tr

        self.model, self.limits, self.config = model, limits, config
        m = model.tip_map
        self._table = m.table[:, :, 0:3]
        self._a0, self._a1 = float(m.tip_angles_deg[0]), float(m.tip_angles_deg[-1])
        self._step_a = float(m.tip_angles_deg[1] - m.tip_angles_deg[0])
        self._step_r = float(m.rolls_deg[1] - m.rolls_deg[0])
        self._origin = np.asarray(m.kinematics.frame.base_origin_cm(0.0), dtype=float)
        self._axis = (np.asarray(m.kinematics.frame.base_origin_cm(10.0), dtype=float) - self._origin)
        lo, hi = limits.lower, limits.upper
        theta_lo = max(knob_model.loading_curve(model.knob, lo.B_deg), self._a0)
        theta_hi = min(knob_model.loading_curve(model.knob, hi.B_deg), self._a1)
        self._x_low = np.array([lo.T_mm, -math.inf, theta_lo])
        self._x_high = np.array([hi.T_mm, math.inf, theta_hi])
        self._knob, self._tr = knob_model, tr
        self._knob_state = model.knob.initial_state()
        self._tr_state = None
        self._history: deque[tuple[float, np.ndarray]] = deque()
        self._targets: deque[tuple[float, np.ndarray]] = deque()  # (t, target (3,) + ideal (3,)) for the rates
        self.bias = np.zeros(3)
        self._bias_var = np.full(3, 1.0)  # cm^2: the first sample sets the bias
        self._bias_x: np.ndarray | None = None  # effective joints where the bias was last estimated
        self._bias_model_p: np.ndarray | None = None
        self.dJ = np.zeros((3, 3))
        self._anchor: tuple[np.ndarray, np.ndarray] | None = None  # (measured p, x) of the last Broyden point
        self._x_solution: np.ndarray | None = None
        self._x_ideal: np.ndarray | None = None
        self._command: Joints | None = None
        self._goal: Joints | None = None  # the last solved handler joints
        self._next_solve = -math.inf
        self._last_t: float | None = None
        self.last_sample_t: float | None = None
        self.fallback_since: float | None = None
        self.state = WAITING
        self.samples_used = 0
        self.samples_rejected = 0
        self.broyden_updates = 0
        self.x_measured = np.zeros(3)

    # ------------------------------------------------------------------ the model
    def _effective(self, q: Joints) -> np.ndarray:
        """Advance the model's play states with measured joints; the effective coordinates x (3,)."""
        if self._tr_state is None:
            self._tr_state = self._tr.initial_state(self.model.transmission, q.T_mm, q.R_deg)
        t, r, self._tr_state = self._tr.transmission_step(self.model.transmission, self._tr_state, q.T_mm, q.R_deg)
        theta, self._knob_state = self._knob.knob_step(self.model.knob, self._knob_state, q.B_deg)
        return np.array([t, r, theta])

    def tip(self, x: np.ndarray) -> np.ndarray:
        """The model tip f(x) (cm, (3,)): ``TipMap.tip_at``'s bilinear lookup without its argument checks."""
        m = self.model.tip_map
        angles, rolls, table = m.tip_angles_deg, m.rolls_deg, self._table
        a = min(max(float(x[2]), self._a0), self._a1)
        ia = min(int((a - self._a0) / self._step_a), angles.size - 2)
        fa = (a - angles[ia]) / self._step_a
        roll = float(x[1]) % 360.0
        ir = min(int(roll / self._step_r), rolls.size - 2)
        fr = (roll - rolls[ir]) / self._step_r
        value = (1 - fa) * ((1 - fr) * table[ia, ir] + fr * table[ia, ir + 1]) + fa * (
            (1 - fr) * table[ia + 1, ir] + fr * table[ia + 1, ir + 1])
        return value + self._origin + (0.1 * float(x[0])) * self._axis

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        """The prior J0(x) (3x3, cm per mm, deg, deg): central differences of the tip map."""
        cols = []
        for k in range(3):
            d = np.zeros(3)
            d[k] = _FD_STEP[k]
            cols.append((self.tip(x + d) - self.tip(x - d)) / (2 * _FD_STEP[k]))
        return np.column_stack(cols)

    def ideal_effective(self, setpoint: Joints) -> np.ndarray:
        """The design mapping's effective coordinates of a joint setpoint: rigid shaft, tip = gain x knob."""
        return np.array([setpoint.T_mm, setpoint.R_deg, self.model.tip_map.kinematics.ideal_gain * setpoint.B_deg])

    # ------------------------------------------------------------------ the tick
    def observe(self, now: float, measured: Joints, samples=()) -> None:
        """Track the measured joints and use the TrackerSamples that arrived (every tick, engaged or
        not: the play states need the whole history)."""
        x = self._effective(measured)
        self.x_measured = x
        self._history.append((now, x))
        while self._history and self._history[0][0] < now - self.config.history_s:
            self._history.popleft()
        for sample in samples:
            self._use_sample(sample)
        self._update_state(now)

    def reset(self, measured: Joints) -> None:
        """A new engage: start from where the follower is (the error estimate is kept: it is the model's)."""
        self._command = measured
        self._x_solution = None
        self._x_ideal = None
        self._goal = None
        self._targets.clear()
        self._last_t = None
        self.fallback_since = None
        self.state = WAITING if self.last_sample_t is None else self.state

    def step(self, now: float, measured: Joints, target_cm, setpoint: Joints) -> TipControlOutput:
        """One engaged tick: ``target_cm`` (3,) the desired tip, ``setpoint`` the operator's joints (warm
        start and branch). Call :meth:`observe` first."""
        target = np.asarray(target_cm, dtype=float)
        self._targets.append((now, np.concatenate([target, self.ideal_effective(setpoint)])))
        while self._targets[0][0] < now - self.config.rate_window_s:
            self._targets.popleft()
        if self._goal is None or now >= self._next_solve:
            x = self._solve(target, setpoint)
            self._goal = self._invert(self._lead(x), setpoint)
            self._next_solve = now + self.config.solve_period_s - 1e-9
        command = self._limit(now, self._goal, measured)
        estimate = None if self._bias_x is None else float(np.linalg.norm(target - self._predict(self.x_measured)))
        return TipControlOutput(command, self.state, estimate)

    # ------------------------------------------------------------------ estimation
    def _x_at(self, t: float) -> np.ndarray | None:
        """Effective joints at time ``t`` from the history (linear between ticks); None if too old."""
        h = self._history
        if not h or t < h[0][0] - 1e-9:
            return None
        if t >= h[-1][0]:
            return h[-1][1]
        for (t0, x0), (t1, x1) in zip(reversed(list(h)[:-1]), reversed(list(h)[1:])):
            if t0 <= t <= t1:
                a = 0.0 if t1 == t0 else (t - t0) / (t1 - t0)
                return x0 + a * (x1 - x0)
        return h[0][1]

    def _predict(self, x: np.ndarray) -> np.ndarray:
        """The estimated tip at effective joints x: model + error, extrapolated along dJ."""
        p = self.tip(x)
        if self._bias_x is None:
            return p
        return p + self.bias + self._extrapolation(x)

    def _extrapolation(self, x: np.ndarray) -> np.ndarray:
        step = self.dJ @ (x - self._bias_x)
        n = float(np.linalg.norm(step))
        cap = self.config.max_extrapolation_cm
        return step if n <= cap else step * (cap / n)

    def _use_sample(self, sample: TrackerSample) -> None:
        x = self._x_at(sample.t_measured)
        if x is None or not sample.is_finite():
            self.samples_rejected += 1
            return
        p = np.asarray(sample.position_cm, dtype=float)
        model_p = self.tip(x)
        cfg = self.config
        if self._bias_x is None:
            self.bias, self._bias_var = p - model_p, np.full(3, cfg.measurement_noise_cm ** 2)
        else:
            dt = max(0.0, sample.t_measured - (self.last_sample_t or sample.t_measured))
            moved = float(np.linalg.norm(model_p - self._bias_model_p))
            prior = self.bias + self._extrapolation(x)
            var = self._bias_var + cfg.bias_drift_cm_per_sqrt_s ** 2 * dt + (cfg.bias_motion_ratio * moved) ** 2
            gain = var / (var + cfg.measurement_noise_cm ** 2)
            self.bias = prior + gain * (p - model_p - prior)
            self._bias_var = (1.0 - gain) * var
        self._bias_x, self._bias_model_p = x, model_p
        self._broyden(p, x)
        self.last_sample_t = max(self.last_sample_t or sample.t_measured, sample.t_measured)
        self.samples_used += 1

    def _broyden(self, p: np.ndarray, x: np.ndarray) -> None:
        """Rank-one update of dJ from the measured tip increment since the anchor (if long enough)."""
        cfg = self.config
        if cfg.broyden_rate == 0:
            return
        if self._anchor is None:
            self._anchor = (p, x)
            return
        p0, x0 = self._anchor
        dx = x - x0
        J0 = self.jacobian(x)
        if float(np.linalg.norm(J0 @ dx)) < cfg.broyden_baseline_cm:
            return
        dxs = dx / _X_SCALE
        residual = (p - p0) - (J0 + self.dJ) @ dx
        self.dJ = self.dJ + cfg.broyden_rate * np.outer(residual, dxs) / float(dxs @ dxs) / _X_SCALE
        bound = cfg.max_jacobian_correction * float(np.linalg.norm(J0))
        norm = float(np.linalg.norm(self.dJ))
        if norm > bound:
            self.dJ *= bound / norm
        self.broyden_updates += 1
        self._anchor = (p, x)

    def _update_state(self, now: float) -> None:
        cfg = self.config
        fresh = self.last_sample_t is not None and now - self.last_sample_t <= cfg.tracker_timeout_s
        if fresh:
            self.state, self.fallback_since = CLOSED, None
            return
        if self.fallback_since is None:
            self.fallback_since = now
        self.state = LOST if now - self.fallback_since >= cfg.fallback_hold_s else FALLBACK

    # ------------------------------------------------------------------ solve and invert
    def _solve(self, target: np.ndarray, setpoint: Joints) -> np.ndarray:
        ideal = self.ideal_effective(setpoint)
        if self._x_solution is None:
            x = ideal.copy()
        else:
            x = self._x_solution + (ideal - self._x_ideal)
        self._x_ideal = ideal
        if abs(ideal[2]) > 20 and ideal[2] * x[2] < 0:  # the other branch, (R + 180, -theta): back to the operator's
            x = ideal.copy()
        cfg = self.config
        pull = cfg.ideal_pull ** 2  # a weak pull toward the ideal solution: no drift where J is singular
        damped = (cfg.damping ** 2 + pull) * np.eye(3)
        J = self.jacobian(x) + (self.dJ if self._bias_x is not None else 0.0)
        roll_cap = min(cfg.max_roll_deviation_deg, cfg.roll_deviation_per_tip_deg * abs(float(ideal[2])))
        for _ in range(cfg.newton_steps):
            e = target - self._predict(x)
            x = x + np.linalg.solve(J.T @ J + damped, J.T @ e + pull * (ideal - x))
            x[1] = ideal[1] + max(-roll_cap, min(roll_cap, x[1] - ideal[1]))
            x = np.minimum(np.maximum(x, self._x_low), self._x_high)  # reachable: joint range, knob range, map
        self._x_solution = x
        return x

    def _rates(self) -> tuple[np.ndarray, np.ndarray]:
        """The target's (cm/s, (3,)) and the ideal solution's (x units/s, (3,)) least-squares slopes."""
        if len(self._targets) < 2:
            return np.zeros(3), np.zeros(3)
        t = np.array([a for a, _ in self._targets])
        v = np.array([b for _, b in self._targets])
        dt = t - t.mean()
        spread = float(dt @ dt)
        if spread <= 0:
            return np.zeros(3), np.zeros(3)
        slope = dt @ (v - v.mean(axis=0)) / spread
        return slope[:3], slope[3:]

    def _lead(self, x: np.ndarray) -> np.ndarray:
        """Velocity feed-forward: x moved along the target's rate mapped through J (damped toward the ideal's
        rate where J is singular) for ``lead_s``: the drives' and the tip's lag are taken up in advance."""
        cfg = self.config
        if cfg.lead_s == 0:
            return x
        target_rate, ideal_rate = self._rates()
        J = self.jacobian(x) + (self.dJ if self._bias_x is not None else 0.0)
        lam = cfg.rate_damping ** 2
        rate = np.linalg.solve(J.T @ J + lam * np.eye(3), J.T @ target_rate + lam * ideal_rate)
        return np.minimum(np.maximum(x + cfg.lead_s * rate, self._x_low), self._x_high)

    def _invert(self, x: np.ndarray, setpoint: Joints) -> Joints:
        previous = self._command
        b = self.knob_for_tip(float(x[2]))
        tr = self.model.transmission
        t_state, r_state = self._tr_state
        t = _play_inverse(tr.translation.half_widths, t_state, float(x[0]), previous.T_mm if previous else None)
        reach = self.config.feeder_reach_mm
        if reach is not None:
            t = min(t, max(reach, setpoint.T_mm))
        r = _play_inverse(tr.rotation.half_widths, r_state, float(x[1]), previous.R_deg if previous else None)
        return Joints(t, r, b)

    def knob_for_tip(self, theta_deg: float) -> float:
        """The knob angle (deg) that gives tip angle ``theta_deg`` from the model's current play states."""
        k = self.model.knob
        h = _tip_curve_inverse(k, theta_deg)
        plays = [(float(r), float(w), float(s)) for r, w, s in zip(k.play_thresholds_deg, k.play_weights,
                                                                     self._knob_state)]
        w0 = k.direct_weight

        def h_of(z: float) -> float:
            return w0 * z + sum(w * max(z - r, min(z + r, s)) for r, w, s in plays)

        centre = sum(s for _, _, s in plays) / len(plays) if plays else 0.0
        span = max((r for r, _, _ in plays), default=0.0) + abs(h) / max(w0, 1e-3) + 1.0
        z = _bisect(h_of, h, centre - span, centre + span)
        b = _dead_zone_inverse(k, z)
        return min(max(b, self.limits.lower.B_deg), self.limits.upper.B_deg)

    def _limit(self, now: float, q: Joints, measured: Joints) -> Joints:
        q = self.limits.clamp(q)
        previous = self._command or measured
        dt = 0.0 if self._last_t is None else max(0.0, now - self._last_t)
        self._last_t = now
        v = self.limits.max_speed
        f = self.config.speed_fraction * dt
        out = Joints(_toward(previous.T_mm, q.T_mm, f * v.T_mm), _toward(previous.R_deg, q.R_deg, f * v.R_deg),
                     _toward(previous.B_deg, q.B_deg, f * v.B_deg))
        self._command = out
        return out

    def status(self) -> dict:
        return {"state": self.state, "bias_cm": [round(float(v), 4) for v in self.bias],
                "samples_used": self.samples_used, "samples_rejected": self.samples_rejected,
                "broyden_updates": self.broyden_updates,
                "jacobian_correction": round(float(np.linalg.norm(self.dJ)), 5)}


def _toward(a: float, b: float, step: float) -> float:
    return b if abs(b - a) <= step else a + math.copysign(step, b - a)


def _bisect(f, y: float, lo: float, hi: float, iterations: int = 36) -> float:
    """The smallest x in [lo, hi] with f(x) >= y for a nondecreasing f (clamped to the ends)."""
    if f(lo) >= y:
        return lo
    if f(hi) < y:
        return hi
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        if f(mid) < y:
            lo = mid
        else:
            hi = mid
    return hi


def _dead_zone_inverse(k, z: float) -> float:
    """B with dead_zone(B) = z: Newton from above on |B| (the dead zone is convex and increasing there)."""
    d, s, leak = k.dead_zone_deg, k.dead_zone_smoothing_deg, k.dead_zone_leak
    target = abs(z)
    b = target + d
    for _ in range(30):
        u = (b - d) / s
        sig = 1.0 / (1.0 + math.exp(-u)) if u > -700 else 0.0
        f = leak * b + (1.0 - leak) * s * (_softplus(u) - _softplus(-d / s)) - target
        step = f / (leak + (1.0 - leak) * sig)
        b -= step
        if abs(step) < 1e-9:
            break
    return math.copysign(max(b, 0.0), z)


def _softplus(u: float) -> float:
    return u + math.log1p(math.exp(-u)) if u > 0 else math.log1p(math.exp(u))


def _tip_curve_inverse(k, theta: float) -> float:
    """h with tip_curve(h) = theta: the J side (theta >= 0) or the F side, positive root of a quadratic."""
    a, b = (k.j_linear, k.j_quadratic) if theta >= 0 else (k.f_linear, k.f_quadratic)
    t = abs(theta)
    h = t / a if b == 0 else (-a + math.sqrt(a * a + 4 * b * t)) / (2 * b)
    return math.copysign(h, theta) if theta != 0 else 0.0


def _play_inverse(half_widths: np.ndarray, state: np.ndarray, y: float, previous: float | None) -> float:
    """A handler position giving shaft position ``y`` through the play operators from ``state``: of the
    interval of such positions, the one closest to ``previous`` (the last command)."""
    widths = [float(v) for v in half_widths]
    if not widths or max(widths) == 0:
        return y
    states = [float(v) for v in state]
    if len(widths) == 1:  # pure backlash: the interval is [y - r, y + r] at the play output, else one point
        r, s = widths[0], states[0]
        low, high = (y + r, y + r) if y > s else (y - r, y - r) if y < s else (s - r, s + r)
    else:
        n = len(widths)

        def out(x: float) -> float:
            return sum(max(x - r, min(x + r, s)) for r, s in zip(widths, states)) / n

        r = max(widths)
        lo, hi = y - r - 1.0, y + r + 1.0
        low = _bisect(out, y - 1e-9, lo, hi)  # the first x reaching y
        high = -_bisect(lambda v: -out(-v), -(y + 1e-9), -hi, -lo)  # the last x not exceeding y
    if previous is None:
        return 0.5 * (low + high)
    return min(max(previous, low), high)


__all__ = ["TipController", "TipControlConfig", "TipModel", "TipControlOutput", "CLOSED", "FALLBACK", "LOST",
           "WAITING"]
