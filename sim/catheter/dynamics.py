"""Cosserat rod dynamics by BDF-alpha in time and shooting in arc length (Till, Aloi & Rucker 2019).

State per arc-length point: ``y`` (3, 8), columns ``[p, R[:,0], R[:,1], R[:,2], n, m, q, w]``;
p, n, m in the base frame as in :mod:`sim.catheter.rod`, q (m/s) and w (rad/s) the
body-frame linear and angular velocities. In time, every derivative is replaced by

    x_t = c0 x + x_h,   x_h = c1 x(t_i-1) + c2 x(t_i-2) + d1 x_t(t_i-1)
    c0 = (1.5 + a) / (dt (1 + a)),  c1 = -2 / dt,  c2 = (0.5 + a) / (dt (1 + a)),  d1 = a / (1 + a)

(a in [-0.5, 0]; a = 0 is BDF2, a = -0.5 the trapezoidal rule), which turns the PDEs into
arc-length ODEs solved by shooting at every time step:

    p' = R v                                 R' = R u^
    n' = R (rho A (w x q + q_t) + C q|q|) - rho A g
    m' = R (rho (w x J w + J w_t) + (R^T n) x v)  (= ... - p' x n)
    q' = v_t - u x q + w x v                 w' = u_t - u x w
    v  = (K_se + c0 B_se)^-1 (n_b + K_se v* - B_se v_h)
    u  = (K_bt + c0 B_bt)^-1 (m_b + K_bt u* - B_bt u_h)

with the composite-section split n_b = R^T n - sum tau_i e3, m_b = R^T m - sum r_i x tau_i e3
(see :mod:`sim.catheter.rod`), the base clamped (p = 0, R = I, q = w = 0) and the tip
conditions n(L) = F_tip, m(L) = M_tip. The history x_h is kept at every evaluation point
of the explicit arc-length scheme (each Runge-Kutta stage of each step has its own),
so the static solution of the same scheme is an exact fixed point of the time stepping.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from sim.catheter.multiple_shooting import (
    JacobianCache,
    MultipleShootingError,
    MultipleShootingStep,
    column_scales,
    euler_transition,
    predicted_nodes,
)
from sim.catheter.params import CatheterParameterError, CatheterParams, RodLoads
from sim.catheter.rod import (
    E3,
    NEWTON_TOLERANCE,
    _check_scheme,
    euler_update,
    newton_shoot,
    shooting_batch,
    solve_static,
    tendon_body_load,
)

DEFAULT_NODES = 40
DEFAULT_DYNAMIC_SCHEME = "euler"
DEFAULT_ALPHA = -0.2
MAX_DYNAMIC_ITERATIONS = 30
# single shooting as the fallback of multiple shooting: a step neither takes in this many passes is a
# snap (the tip breaking loose from the wall's friction) that the caller retries in substeps
FALLBACK_ITERATIONS = 12
# below this scaled tip residual the last Newton step is applied by linearization: tip positions
# stay within ~0.2 um of fully converged Newton (tests/sim/test_dynamics.py), about 1.2 passes a step
DYNAMIC_LINEARIZE_BELOW = 1e-2
STAGES = {"euler": 1, "heun": 2, "rk4": 4}
# "multiple": multiple shooting (sim.catheter.multiple_shooting; euler only), falling back to "single"
# shooting (Newton on the base wrench, sim.catheter.rod.newton_shoot) when it does not converge
SOLVERS = ("multiple", "single")

# feat (k, 3, 5) = [v, u, q, w, R^T n] flattened row-major (k, 15) -> (k, 99):
#   [0:27]  H (3, 9) = [hat(w) | hat(u) | -hat(v)]
#   [27:81] Z (9, 6) = blockdiag([q, rho J w, v], [q, w], R^T n), so that
#           H @ Z = [w x q, w x rho J w, w x v, u x q, u x w, (R^T n) x v]
#   [81:99] X (3, 6) = [v, hat(u), 0, 0]
_V, _U, _Q, _W, _N = 0, 1, 2, 3, 4
FEATURES = 5


def bdf_alpha_coefficients(dt: float, alpha: float = DEFAULT_ALPHA) -> tuple[float, float, float, float]:
    """(c0, c1, c2, d1) of BDF-alpha for time step ``dt`` (s) and ``alpha`` in [-0.5, 0]."""
    if not (np.isfinite(dt) and dt > 0):
        raise CatheterParameterError(f"dt: must be finite and > 0, got {dt!r}")
    if not (-0.5 <= alpha <= 0.0):
        raise CatheterParameterError(f"alpha: must be in [-0.5, 0], got {alpha!r}")
    c0 = (1.5 + alpha) / (dt * (1.0 + alpha))
    c1 = -2.0 / dt
    c2 = (0.5 + alpha) / (dt * (1.0 + alpha))
    d1 = alpha / (1.0 + alpha)
    return c0, c1, c2, d1


def _feature_map(inertia_density: np.ndarray) -> np.ndarray:
    """Linear map (15, 99) from the features [v, u, q, w, R^T n] to H, Z and X (see above)."""
    m = np.zeros((FEATURES * 3, 99))

    def f(component: int, feature: int) -> int:
        return FEATURES * component + feature

    def put_hat(feature: int, row_stride: int, offset: int, sign: float) -> None:
        # hat(a) = [[0,-a3,a2],[a3,0,-a1],[-a2,a1,0]]; entry (i, j) at offset + i*row_stride + j
        for (i, j, comp, s) in ((0, 1, 2, -1), (0, 2, 1, 1), (1, 0, 2, 1), (1, 2, 0, -1), (2, 0, 1, -1), (2, 1, 0, 1)):
            m[f(comp, feature), offset + i * row_stride + j] += sign * s

    put_hat(_W, 9, 0, 1.0)
    put_hat(_U, 9, 3, 1.0)
    put_hat(_V, 9, 6, -1.0)
    z = 27
    for i in range(3):
        m[f(i, _Q), z + 6 * i + 0] = 1.0
        m[f(i, _W), z + 6 * i + 1] = inertia_density[i]
        m[f(i, _V), z + 6 * i + 2] = 1.0
        m[f(i, _Q), z + 6 * (3 + i) + 3] = 1.0
        m[f(i, _W), z + 6 * (3 + i) + 4] = 1.0
        m[f(i, _N), z + 6 * (6 + i) + 5] = 1.0
    x = 81
    for i in range(3):
        m[f(i, _V), x + 6 * i] = 1.0
    put_hat(_U, 6, x + 1, 1.0)
    return m


@dataclass(frozen=True)
class DynamicConstants:
    """Constants of one time step's right-hand side (see module docstring for the symbols)."""

    c0: float
    compliance: np.ndarray  # (3, 2): 1/(K_se + c0 B_se), 1/(K_bt + c0 B_bt)
    feature_map: np.ndarray  # (15, 99)
    rho_a: float
    # big (k, 111) = body_wrench (k, 6) @ map_wrench + [q, w] (k, 6) @ map_velocity + point constant
    map_wrench: np.ndarray  # (6, 111)
    map_velocity: np.ndarray  # (6, 111)
    map_offset: np.ndarray  # (6, 111): strain offsets (3, 2) -> point constant
    map_history: np.ndarray  # (12, 111): history (3, 4) -> point constant
    inertia_density: np.ndarray  # (3,) rho J
    drag: np.ndarray  # (3,)
    weight_per_length: np.ndarray  # (3,) rho A g
    has_drag: bool = True


def linear_maps(feature_map, compliance, c0, rho_a, inertia_density):
    """The affine maps behind :func:`dynamic_rhs` (see :class:`DynamicConstants`).

    Columns of ``big``: [0:99] the feature map's H, Z, X blocks, with X's columns 4 and 5
    holding the linear parts rho A q_t and rho J w_t; [99:105] (3, 2) [v_t, u_t];
    [105:111] (3, 2) the strains [v, u].
    """
    extended = np.zeros((FEATURES * 3, 111))
    extended[:, :99] = feature_map
    history = np.zeros((12, 111))
    for i in range(3):
        extended[FEATURES * i + _Q, 81 + 6 * i + 4] = rho_a * c0
        extended[FEATURES * i + _W, 81 + 6 * i + 5] = inertia_density[i] * c0
        extended[FEATURES * i + _V, 99 + 2 * i] = c0
        extended[FEATURES * i + _U, 99 + 2 * i + 1] = c0
        extended[FEATURES * i + _V, 105 + 2 * i] = 1.0
        extended[FEATURES * i + _U, 105 + 2 * i + 1] = 1.0
        history[4 * i + _Q, 81 + 6 * i + 4] = rho_a
        history[4 * i + _W, 81 + 6 * i + 5] = inertia_density[i]
        history[4 * i + _V, 99 + 2 * i] = 1.0
        history[4 * i + _U, 99 + 2 * i + 1] = 1.0
    wrench = np.zeros((6, FEATURES * 3))  # body wrench (3, 2) [n_b, m_b] -> features
    velocity = np.zeros((6, FEATURES * 3))  # [q, w] (3, 2) -> features
    offset = np.zeros((6, FEATURES * 3))  # strain offsets (3, 2) -> features
    for i in range(3):
        wrench[2 * i, FEATURES * i + _V] = compliance[i, 0]
        wrench[2 * i + 1, FEATURES * i + _U] = compliance[i, 1]
        wrench[2 * i, FEATURES * i + _N] = 1.0
        velocity[2 * i, FEATURES * i + _Q] = 1.0
        velocity[2 * i + 1, FEATURES * i + _W] = 1.0
        offset[2 * i, FEATURES * i + _V] = 1.0
        offset[2 * i + 1, FEATURES * i + _U] = 1.0
    return wrench @ extended, velocity @ extended, offset @ extended, history


def point_constants(offsets: np.ndarray, histories: np.ndarray, c: DynamicConstants) -> np.ndarray:
    """Per-evaluation-point constant of ``big``: offsets (n, S, 3, 2), histories (n, S, 3, 4) -> (n, S, 111)."""
    n, stages = offsets.shape[:2]
    return (
        np.ascontiguousarray(offsets).reshape(n * stages, 6) @ c.map_offset
        + np.ascontiguousarray(histories).reshape(n * stages, 12) @ c.map_history
    ).reshape(n, stages, 111)


def dynamic_rhs(y: np.ndarray, point_constant: np.ndarray, c: DynamicConstants):
    """d y / d s for a batch ``y`` (k, 3, 8) at one evaluation point.

    point_constant (111,): this point's strain offsets and history through :func:`point_constants`.
    Returns (dy (k, 3, 8), strains (k, 3, 2) = [v, u]).
    """
    k = y.shape[0]
    rotation = y[:, :, 1:4]
    body_wrench = rotation.transpose(0, 2, 1) @ y[:, :, 4:6]
    big = body_wrench.reshape(k, 6) @ c.map_wrench + y[:, :, 6:8].reshape(k, 6) @ c.map_velocity + point_constant
    # [w x q, w x rho J w, w x v, u x q, u x w, (R^T n) x v]
    cross = big[:, 0:27].reshape(k, 3, 9) @ big[:, 27:81].reshape(k, 9, 6)
    x = big[:, 81:99].reshape(k, 3, 6)  # [v, hat(u), rho A q_t, rho J w_t] so far
    x[:, :, 4] += c.rho_a * cross[:, :, 0]
    if c.has_drag:
        q = y[:, :, 6]
        x[:, :, 4] += c.drag * q * np.abs(q)
    x[:, :, 5] += cross[:, :, 1] + cross[:, :, 5]
    dy = np.empty((k, 3, 8))
    np.matmul(rotation, x, out=dy[:, :, 0:6])
    dy[:, :, 4] -= c.weight_per_length
    dy[:, :, 6:8] = big[:, 99:105].reshape(k, 3, 2) - cross[:, :, 3:5]  # [v_t - u x q, u_t - u x w]
    dy[:, :, 6] += cross[:, :, 2]
    return dy, big[:, 105:111].reshape(k, 3, 2)


def dynamic_strains(y: np.ndarray, point_constant: np.ndarray, c: DynamicConstants) -> np.ndarray:
    """The strains (k, 3, 2) = [v, u] of :func:`dynamic_rhs` alone (without d y / d s)."""
    k = y.shape[0]
    body_wrench = y[:, :, 1:4].transpose(0, 2, 1) @ y[:, :, 4:6]
    big = (body_wrench.reshape(k, 6) @ c.map_wrench[:, 105:111] + y[:, :, 6:8].reshape(k, 6) @ c.map_velocity[:, 105:111]
           + point_constant[..., 105:111])
    return big.reshape(k, 3, 2)


def integrate_dynamic(y0, length, intervals, scheme, offsets, histories, c):
    """Integrate one time step's arc-length ODE. offsets (n, S, 3, 2), histories (n, S, 3, 4).

    Returns (nodes (n+1, k, 3, 8), aux (n, S, k, 3, 4) = [v, u, q, w] at every evaluation point).
    """
    h = length / intervals
    stages = STAGES[scheme]
    constants = point_constants(offsets, histories, c)
    nodes = np.empty((intervals + 1,) + y0.shape)
    aux = np.empty((intervals, stages) + y0.shape[:1] + (3, 4))
    nodes[0] = y = y0

    def evaluate(state, i, j):
        dy, aux[i, j, :, :, 0:2] = dynamic_rhs(state, constants[i, j], c)
        aux[i, j, :, :, 2:4] = state[:, :, 6:8]
        return dy

    for i in range(intervals):
        if scheme == "euler":
            y = euler_update(y, evaluate(y, i, 0), h)
        elif scheme == "heun":
            k1 = evaluate(y, i, 0)
            k2 = evaluate(y + h * k1, i, 1)
            y = y + (0.5 * h) * (k1 + k2)
        else:
            k1 = evaluate(y, i, 0)
            k2 = evaluate(y + (0.5 * h) * k1, i, 1)
            k3 = evaluate(y + (0.5 * h) * k2, i, 2)
            k4 = evaluate(y + h * k3, i, 3)
            y = y + (h / 6.0) * (k1 + 2.0 * (k2 + k3) + k4)
        nodes[i + 1] = y
    return nodes, aux


@dataclass(frozen=True)
class RodDynamicState:
    """Rod state at time ``time_s``.

    nodes (n+1, 3, 8): the arc-length nodes [p, R, n, m, q, w] (see module docstring).
    aux (n, S, 3, 4): [v, u, q, w] at every evaluation point (S stages per interval).
    history (n, S, 3, 4): the BDF-alpha history x_h for the *next* step.
    base_wrench (6,) and previous_base_wrench (6,): shooting unknowns now and one step ago.
    iterations: the step's single-shooting passes, or its multiple-shooting evaluations of the nodes.
    """

    time_s: float
    dt: float
    alpha: float
    scheme: str
    nodes: np.ndarray
    aux: np.ndarray
    history: np.ndarray
    base_wrench: np.ndarray
    previous_base_wrench: np.ndarray
    iterations: int = 0
    # the nodes one and two steps before (the multiple-shooting predictor's); None: at rest
    previous_nodes: np.ndarray | None = field(default=None, compare=False, repr=False)
    earlier_nodes: np.ndarray | None = field(default=None, compare=False, repr=False)

    @property
    def intervals(self) -> int:
        return self.nodes.shape[0] - 1

    @property
    def tip_position(self) -> np.ndarray:
        return self.nodes[-1, :, 0]

    @property
    def tip_rotation(self) -> np.ndarray:
        return self.nodes[-1, :, 1:4]

    @property
    def positions(self) -> np.ndarray:
        return self.nodes[:, :, 0]


class CatheterDynamics:
    """BDF-alpha time stepping of the rod: ``state = model.step(state, loads)``.

    Pure: the model holds only constants (and the multiple-shooting Jacobian it reuses, which
    changes how fast a step converges, not its result); states go in and come out. ``intervals``
    arc-length steps (``intervals + 1`` nodes), time step ``dt`` (s).
    """

    def __init__(
        self,
        params: CatheterParams,
        dt: float = 0.005,
        nodes: int = DEFAULT_NODES,
        scheme: str = DEFAULT_DYNAMIC_SCHEME,
        alpha: float = DEFAULT_ALPHA,
        tolerance: float = NEWTON_TOLERANCE * 100,
        linearize_below: float = DYNAMIC_LINEARIZE_BELOW,
        solver: str | None = None,
        fallback_iterations: int = FALLBACK_ITERATIONS,
    ):
        _check_scheme(scheme)
        solver = solver or ("multiple" if scheme == "euler" else "single")
        if solver not in SOLVERS or (solver == "multiple" and scheme != "euler"):
            raise CatheterParameterError(f"solver: expected 'single', or 'multiple' with the euler scheme, got {solver!r}")
        self.solver = solver
        if not isinstance(fallback_iterations, (int, np.integer)) or fallback_iterations < 0:
            raise CatheterParameterError(f"fallback_iterations: must be an integer >= 0, got {fallback_iterations!r}")
        self.fallback_iterations = int(fallback_iterations)  # single-shooting passes after multiple shooting fails
        if not isinstance(nodes, (int, np.integer)) or nodes < 2:
            raise CatheterParameterError(f"nodes: must be an integer >= 2, got {nodes!r}")
        self.params = params
        self.dt = float(dt)
        self.alpha = float(alpha)
        self.scheme = scheme
        self.intervals = int(nodes) - 1
        self.tolerance = tolerance
        self.linearize_below = linearize_below
        self.c0, self.c1, self.c2, self.d1 = bdf_alpha_coefficients(self.dt, self.alpha)
        k_se, k_bt = params.k_se, params.k_bt
        self._k = np.stack([k_se, k_bt], axis=1)  # (3, 2)
        self._b = np.stack([params.b_se, params.b_bt], axis=1)
        self._constants = self._make_constants(self.c0, 1.0 / (self._k + self.c0 * self._b))
        self._static_constants = self._make_constants(0.0, 1.0 / self._k)
        ei_over_l = params.bending_stiffness_nm2 / params.length_m
        self._scales = np.array([ei_over_l / params.length_m] * 3 + [ei_over_l] * 3)
        self._column_scales = column_scales(params.length_m, ei_over_l / params.length_m, ei_over_l, self.c0)
        # the multiple-shooting Jacobian, reused across steps: it changes how fast a step converges,
        # not what it converges to
        self._jacobian_cache = JacobianCache()
        self._last_load_constants = None

    def _make_constants(self, c0: float, compliance: np.ndarray) -> DynamicConstants:
        params = self.params
        feature_map = _feature_map(params.inertia_density)
        maps = linear_maps(feature_map, compliance, c0, params.mass_per_length_kg_m, params.inertia_density)
        return DynamicConstants(
            c0=c0,
            compliance=compliance,
            feature_map=feature_map,
            rho_a=params.mass_per_length_kg_m,
            map_wrench=maps[0],
            map_velocity=maps[1],
            map_offset=maps[2],
            map_history=maps[3],
            inertia_density=params.inertia_density,
            drag=np.asarray(params.drag_coefficient_kg_m2, dtype=float),
            weight_per_length=np.zeros(3),
            has_drag=bool(np.any(np.asarray(params.drag_coefficient_kg_m2) > 0)),
        )

    # ---- construction ----------------------------------------------------------------
    def initial_state(self, loads: RodLoads, time_s: float = 0.0) -> RodDynamicState:
        """The state at rest in static equilibrium under ``loads`` (same arc-length scheme)."""
        static = solve_static(self.params, loads, intervals=self.intervals, scheme=self.scheme)
        return self.state_at_rest(static.base_wrench, loads, time_s)

    def state_at_rest(self, base_wrench: np.ndarray, loads: RodLoads, time_s: float = 0.0) -> RodDynamicState:
        zero_history = np.zeros((self.intervals, STAGES[self.scheme], 3, 4))
        # at rest: v_t = 0 means v_h = -c0 v; evaluate once with c0 = 0 (pure statics)
        nodes, aux = self._integrate(base_wrench, loads, zero_history, static=True)
        history = -self.c0 * aux[:, :, 0]
        return RodDynamicState(
            time_s=time_s,
            dt=self.dt,
            alpha=self.alpha,
            scheme=self.scheme,
            nodes=nodes[:, 0],
            aux=aux[:, :, 0],
            history=history,
            base_wrench=np.array(base_wrench, dtype=float),
            previous_base_wrench=np.array(base_wrench, dtype=float),
        )

    # ---- stepping --------------------------------------------------------------------
    def _offsets(self, loads: RodLoads, history: np.ndarray, static: bool) -> tuple[np.ndarray, DynamicConstants]:
        static_part, constants = self._load_constants(loads, static)
        if static:
            offsets = np.broadcast_to(static_part * constants.compliance, history.shape[:2] + (3, 2))
        else:
            offsets = (static_part - self._b * history[..., 0:2]) * constants.compliance
        return offsets, constants

    def _load_constants(self, loads: RodLoads, static: bool) -> tuple[np.ndarray, DynamicConstants]:
        """The strain offsets' static part (3, 2) and the constants with the loads' weight, kept for the
        last loads (a held knob and roll give the same ones every step)."""
        key = (static, tuple(np.asarray(loads.tendon_tension_n, dtype=float)), tuple(np.asarray(loads.gravity_m_s2, dtype=float)))
        if self._last_load_constants is not None and self._last_load_constants[0] == key:
            return self._last_load_constants[1]
        params = self.params
        tendon_force, tendon_moment = tendon_body_load(params, loads.tendon_tension_n)
        static_part = np.stack([self._k[:, 0] * E3 - tendon_force, -tendon_moment], axis=1)  # (3, 2)
        constants = self._static_constants if static else self._constants
        constants = replace(constants, weight_per_length=params.mass_per_length_kg_m * np.asarray(loads.gravity_m_s2))
        self._last_load_constants = key, (static_part, constants)
        return static_part, constants

    def _integrate(self, base_wrench, loads, history, static=False):
        offsets, constants = self._offsets(loads, history, static)
        y0 = shooting_batch(np.asarray(base_wrench, dtype=float), self._scales)[:1]
        y0 = np.concatenate([y0, np.zeros((1, 3, 2))], axis=2)
        return integrate_dynamic(y0, self.params.length_m, self.intervals, self.scheme, offsets, history, constants)

    def step(self, state: RodDynamicState, loads: RodLoads, tip_force=None) -> RodDynamicState:
        """Advance ``state`` by dt under ``loads`` (held at the new time). Returns the new state.

        ``tip_force``: an extra tip force solved implicitly with the step, ``tip_force(tips (k, 3, 8))
        -> (k, 3)`` N in the base frame from the tip states [p, R, n, m, q, w] (a wall in contact).
        ``solver`` "multiple" (the euler scheme's default) solves it by multiple shooting
        (:mod:`sim.catheter.multiple_shooting`) with single shooting as its fallback
        (``fallback_iterations`` passes; 0: none); "single" by single shooting alone.
        Raises RuntimeError when neither converges."""
        offsets, constants = self._offsets(loads, state.history, static=False)
        target = np.concatenate([loads.tip_force_n, loads.tip_moment_nm])
        if self.solver == "multiple":
            try:
                nodes, aux, x, iterations = self._solve_nodes(state, offsets, constants, target, tip_force)
            except MultipleShootingError:
                if self.fallback_iterations == 0:
                    raise
                nodes, aux, x, iterations = self._shoot(state, offsets, constants, target, tip_force,
                                                        self.fallback_iterations)
        else:
            nodes, aux, x, iterations = self._shoot(state, offsets, constants, target, tip_force)
        rates_now = self.c0 * aux + state.history
        history_next = self.c1 * aux + self.c2 * state.aux + self.d1 * rates_now
        return RodDynamicState(
            time_s=state.time_s + self.dt,
            dt=self.dt,
            alpha=self.alpha,
            scheme=self.scheme,
            nodes=nodes,
            aux=aux,
            history=history_next,
            base_wrench=x,
            previous_base_wrench=state.base_wrench,
            iterations=iterations,
            previous_nodes=state.nodes,
            earlier_nodes=state.previous_nodes,
        )

    def _tip_residual(self, target: np.ndarray, tip_force):
        """Scaled tip residual (k, 6) of tip states (k, 3, 8): [n, m] - target - [tip_force, 0]."""
        scales = self._scales

        def residual(tip: np.ndarray) -> np.ndarray:
            wanted = np.broadcast_to(target, (tip.shape[0], 6))
            if tip_force is not None:
                wanted = wanted.copy()
                wanted[:, 0:3] += tip_force(tip)
            return (np.concatenate([tip[:, :, 4], tip[:, :, 5]], axis=1) - wanted) / scales

        return residual

    def _solve_nodes(self, state, offsets, constants, target, tip_force):
        """Multiple shooting of the "euler" scheme from the extrapolated nodes. Returns (nodes, aux, base
        wrench, iterations); raises MultipleShootingError."""
        point = point_constants(offsets, state.history, constants)[:, 0]
        h = self.params.length_m / self.intervals
        solver = MultipleShootingStep(euler_transition(constants, h), self._tip_residual(target, tip_force),
                                      point, self._column_scales, self.tolerance,
                                      strains=lambda rows, pcs: dynamic_strains(rows, pcs, constants))
        guess = predicted_nodes(state.nodes, state.previous_nodes, state.earlier_nodes)
        nodes, strains, iterations = solver.solve(guess, self._jacobian_cache)
        aux = np.concatenate([strains, nodes[:-1, :, 6:8]], axis=2)[:, None]
        x = np.concatenate([nodes[0, :, 4], nodes[0, :, 5]])
        return nodes, aux, x, solver.evaluations

    def _shoot(self, state, offsets, constants, target, tip_force, max_iterations=MAX_DYNAMIC_ITERATIONS):
        """Single shooting (Newton on the base wrench). Returns (nodes, aux, base wrench, passes)."""
        scales = self._scales
        length, intervals, scheme = self.params.length_m, self.intervals, self.scheme
        tip_residual = self._tip_residual(target, tip_force)

        def residual_batch(x):
            y0 = shooting_batch(x, scales)
            y0 = np.concatenate([y0, np.zeros((7, 3, 2))], axis=2)
            nodes, aux = integrate_dynamic(y0, length, intervals, scheme, offsets, state.history, constants)
            return tip_residual(nodes[-1]), (nodes, aux)

        # linear extrapolation of the base wrench is a good predictor for smooth motion
        def correct(payload, weights):
            nodes, aux = payload
            nodes0 = nodes[:, 0] + np.tensordot(nodes[:, 1:] - nodes[:, :1], weights, axes=([1], [0]))
            aux0 = aux[:, :, 0] + np.tensordot(aux[:, :, 1:] - aux[:, :, :1], weights, axes=([2], [0]))
            return nodes0[:, None], aux0[:, :, None]

        guesses = [2.0 * state.base_wrench - state.previous_base_wrench, state.base_wrench]
        x, (nodes, aux), iterations, _ = newton_shoot(
            residual_batch, guesses, scales, self.tolerance, max_iterations, correct, self.linearize_below
        )
        return nodes[:, 0].copy(), aux[:, :, 0].copy(), x, iterations

    # ---- diagnostics -----------------------------------------------------------------
    def energy(self, state: RodDynamicState, loads: RodLoads | None = None) -> float:
        """Mechanical energy (J): kinetic + elastic (+ gravity potential if ``loads`` has gravity).

        Elastic energy from the strains at the evaluation points (the scheme's quadrature
        weights); kinetic energy from the node velocities q, w by the trapezoidal rule (so
        the fast-moving tip counts even for the one-stage Euler scheme).
        """
        params = self.params
        weights = np.asarray({"euler": [1.0], "heun": [0.5, 0.5], "rk4": [1 / 6, 1 / 3, 1 / 3, 1 / 6]}[self.scheme])
        h = params.length_m / self.intervals
        v_strain = state.aux[..., 0] - E3
        u_strain = state.aux[..., 1]
        elastic = 0.5 * np.sum(params.k_se * v_strain**2, axis=-1) + 0.5 * np.sum(params.k_bt * u_strain**2, axis=-1)
        q, w = state.nodes[:, :, 6], state.nodes[:, :, 7]
        kinetic = 0.5 * params.mass_per_length_kg_m * np.sum(q**2, axis=-1) + 0.5 * np.sum(
            params.inertia_density * w**2, axis=-1
        )
        total = float(h * np.sum(elastic * weights[None, :])) + float(h * (kinetic.sum() - 0.5 * (kinetic[0] + kinetic[-1])))
        if loads is not None:
            heights = state.positions @ np.asarray(loads.gravity_m_s2)
            total -= params.mass_per_length_kg_m * h * float(heights.sum() - 0.5 * (heights[0] + heights[-1]))
        return total
