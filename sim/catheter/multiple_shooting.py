"""One BDF-alpha time step of the rod by multiple shooting: every arc-length node is an unknown.

Single shooting (:func:`sim.catheter.rod.newton_shoot`) integrates the arc-length ODE node by node,
a Python loop of small numpy calls per Newton pass (about 30 calls a node): at 20 nodes that loop
is the whole cost of a step. Here the same discrete equations of the "euler" scheme,

    y_{i+1} = Phi_i(y_i)  (i = 0..N-1),   y_0 = [0, I, n0, m0, 0, 0],   tip:  [n_N, m_N] = target + F_tip(y_N)

are solved for all nodes at once, so a residual is one vectorized evaluation of Phi over the N
intervals. Newton's matrix is block bidiagonal: the blocks A_i = dPhi_i/dy_i (24 x 24) come from
finite differences coloured by state component (all nodes perturbed together: 24 perturbed copies
of the rod in one evaluation) and are reused across iterations and steps (modified Newton), refreshed
when the residual stops falling fast. The linear system is condensed onto the six base unknowns
(dy_i = M_i dx + c_i, M_0 selects n0, m0), so a solve is one banded triangular solve (BLAS dtbsv)
plus a 6 x 6 solve; the tip's Jacobian (a contact force changes it from step to step) is taken fresh
every iteration. The predictor is the quadratic extrapolation of the last three steps' nodes, and the
last update is applied without another evaluation once the iteration before it shows it will land
below the tolerances.

Converged, the nodes are the single-shooting solution of the same scheme to the solver tolerance
(defects below ``DEFECT_TOLERANCE`` of each column's scale, the tip residual below the model's
tolerance): the tests compare the two.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg.blas import dtbsv

from sim.catheter.rod import euler_update

STATE_SIZE = 24  # one node's y (3, 8), flattened row-major
DEFECT_TOLERANCE = 1e-9  # continuity defects, per column scale (see column_scales)
FD_RELATIVE_STEP = 1e-7
MAX_ITERATIONS = 12  # Newton iterations; a step that needs more is a snap the caller retries in substeps
SLOW_CONVERGENCE = 0.2  # a residual that falls by less than this factor in an iteration refreshes the blocks
MAX_BACKTRACKS = 4
# The perturbed copies go through the transition in chunks of this many rows: OpenBLAS runs a matmul
# of more than 2^18 multiply-adds (here (rows, 6) @ (6, 111)) on several threads, which on a 2-core
# machine shared with the control loops cost more than they give (the blocks at 40 nodes: 8-15 ms
# threaded against 1.7 ms on one thread, and the spinning threads slow the calls after them).
FD_CHUNK_ROWS = 256
# an update that the last iteration's reduction takes below the tolerances by this factor is the last:
# the nodes are moved without another evaluation of the transition
LINEARIZED_BELOW = 0.5


class MultipleShootingError(RuntimeError):
    """The multiple-shooting Newton did not converge (the caller may fall back to single shooting)."""


@dataclass
class JacobianCache:
    """Blocks A (N, 24, 24) and the sensitivities M (N+1, 24, 6) (see
    :meth:`MultipleShootingStep.sensitivities`) of one model; ``refreshes`` counts their computations."""

    blocks: np.ndarray | None = None
    sensitivities: np.ndarray | None = None
    band: np.ndarray | None = None  # the blocks in band storage (see MultipleShootingStep.band)
    refreshes: int = 0


def column_scales(length_m: float, force_scale: float, moment_scale: float, c0: float) -> np.ndarray:
    """Scale (3, 8) of each state entry: p ~ L, R ~ 1, n ~ EI/L^2, m ~ EI/L, q ~ L c0, w ~ c0."""
    scale = np.ones((3, 8))
    scale[:, 0] = length_m
    scale[:, 4] = force_scale
    scale[:, 5] = moment_scale
    scale[:, 6] = length_m * max(c0, 1.0)
    scale[:, 7] = max(c0, 1.0)
    return scale


_BASE_UNKNOWNS = np.zeros((STATE_SIZE, 6))  # d y_0 / d [n0, m0]: rows of n (column 4) and m (column 5)
for _i in range(3):
    _BASE_UNKNOWNS[8 * _i + 4, _i] = 1.0
    _BASE_UNKNOWNS[8 * _i + 5, 3 + _i] = 1.0


_POSITION = np.array([0, 8, 16])  # p's entries in a flattened node
_NOT_POSITION = np.setdiff1d(np.arange(STATE_SIZE), _POSITION)


class MultipleShootingStep:
    """Solve one step's node equations. ``transition(rows (k, 3, 8), constants (k, 111))`` returns
    (next rows (k, 3, 8), strains (k, 3, 2)); ``tip_residual(tips (k, 3, 8))`` the scaled tip residual
    (k, 6); ``scale`` (3, 8) from :func:`column_scales`; ``point_constants`` (N, 111);
    ``strains(rows, constants)`` (optional) the strains (k, 3, 2) alone, for the linearized last step."""

    def __init__(self, transition, tip_residual, point_constants: np.ndarray, scale: np.ndarray, tolerance: float,
                 strains=None):
        self.transition = transition
        self.strains = strains
        self.tip_residual = tip_residual
        self.point_constants = point_constants
        self.intervals = point_constants.shape[0]
        self.scale = scale
        self.tolerance = tolerance
        self._fd_constants = np.repeat(point_constants, _NOT_POSITION.size + 1, axis=0)
        self._steps = FD_RELATIVE_STEP * scale.reshape(STATE_SIZE)
        self.evaluations = 0

    # ---- pieces -------------------------------------------------------------------------
    def residual(self, nodes: np.ndarray):
        """At ``nodes`` (N+1, 3, 8): (defects (N, 3, 8), scaled tip residual (6,), its Jacobian
        d/d y_N (6, 24) by forward differences, strains (N, 3, 2)). The tip and its perturbed copies
        go through ``tip_residual`` in one call."""
        self.evaluations += 1
        mapped, strains = self.transition(nodes[:-1], self.point_constants)
        size = STATE_SIZE
        tip = nodes[-1].reshape(size)
        steps = self._steps * (1.0 + np.abs(tip) / self.scale.reshape(size))
        rows = np.repeat(tip[None], size + 1, axis=0)
        rows[np.arange(1, size + 1), np.arange(size)] += steps
        tips = self.tip_residual(rows.reshape(size + 1, 3, 8))
        tip_jacobian = ((tips[1:] - tips[0]) / steps[:, None]).T
        return nodes[1:] - mapped, tips[0], tip_jacobian, strains

    def blocks(self, nodes: np.ndarray) -> np.ndarray:
        """A_i = dPhi_i/dy_i (N, 24, 24) by forward differences, all nodes perturbed together. Phi
        moves p by a chord that does not depend on p, so the p columns are the identity's."""
        n, size, moved = self.intervals, STATE_SIZE, _NOT_POSITION.size
        rows = np.repeat(nodes[:-1].reshape(n, 1, size), moved + 1, axis=1)  # (N, 22, 24)
        steps = self._steps[_NOT_POSITION] * (1.0 + np.abs(nodes[:-1].reshape(n, size)[:, _NOT_POSITION])
                                               / self.scale.reshape(size)[_NOT_POSITION])  # (N, 21)
        rows[:, np.arange(1, moved + 1), _NOT_POSITION] += steps
        rows = rows.reshape(n * (moved + 1), 3, 8)
        mapped = np.empty_like(rows)
        for start in range(0, rows.shape[0], FD_CHUNK_ROWS):
            chunk = slice(start, start + FD_CHUNK_ROWS)
            mapped[chunk] = self.transition(rows[chunk], self._fd_constants[chunk])[0]
        mapped = mapped.reshape(n, moved + 1, size)
        out = np.zeros((n, size, size))
        out[:, :, _NOT_POSITION] = ((mapped[:, 1:] - mapped[:, :1]) / steps[:, :, None]).transpose(0, 2, 1)
        out[:, _POSITION, _POSITION] = 1.0
        return out

    @staticmethod
    def sensitivities(blocks: np.ndarray) -> np.ndarray:
        """M_i = A_{i-1} ... A_0 P (N+1, 24, 6): how the nodes move with the base unknowns."""
        out = np.empty((blocks.shape[0] + 1, STATE_SIZE, 6))
        out[0] = _BASE_UNKNOWNS
        for i, block in enumerate(blocks):
            out[i + 1] = block @ out[i]
        return out

    @staticmethod
    def band(blocks: np.ndarray) -> np.ndarray:
        """The unit lower-triangular block-bidiagonal matrix of c_{i+1} - A_i c_i = -d_i, c_0 = 0, in
        BLAS band storage (48, (N+1)*24): entry (row, col) at [row - col, col] (the diagonal, row 0,
        is implied)."""
        n, size = blocks.shape[0], STATE_SIZE
        band = np.zeros((2 * size, (n + 1) * size), order="F")
        i, r, c = np.meshgrid(np.arange(n), np.arange(size), np.arange(size), indexing="ij")
        band[size + r - c, i * size + c] = -blocks
        return band

    def newton_update(self, defects, tip_residual, tip_jacobian, cache: JacobianCache) -> np.ndarray:
        """The Newton correction (N+1, 3, 8) of the block-bidiagonal system dy_{i+1} = A_i dy_i - d_i,
        condensed as dy_i = M_i dx + c_i (c_i: the correction with the base unknowns dx held, one
        banded triangular solve)."""
        n = self.intervals
        rhs = np.zeros((n + 1) * STATE_SIZE)
        rhs[STATE_SIZE:] = -defects.reshape(-1)
        offsets = dtbsv(2 * STATE_SIZE - 1, cache.band, rhs, lower=1, diag=1).reshape(n + 1, STATE_SIZE)
        try:
            base = np.linalg.solve(tip_jacobian @ cache.sensitivities[-1], -(tip_residual + tip_jacobian @ offsets[-1]))
        except np.linalg.LinAlgError as exc:
            raise MultipleShootingError(f"multiple shooting: singular tip system ({exc})") from None
        return (cache.sensitivities @ base + offsets).reshape(n + 1, 3, 8)

    def merit(self, defects: np.ndarray, tip_residual: np.ndarray) -> float:
        """max(scaled defects / DEFECT_TOLERANCE, tip residual / tolerance): converged below 1."""
        d = float(np.max(np.abs(defects) / self.scale)) / DEFECT_TOLERANCE
        g = float(np.max(np.abs(tip_residual))) / self.tolerance
        return max(d, g)

    # ---- the iteration ------------------------------------------------------------------
    def solve(self, guess: np.ndarray, cache: JacobianCache):
        """Iterate from ``guess`` (N+1, 3, 8) to convergence. Returns (nodes, strains (N, 3, 2), iterations).

        Raises :class:`MultipleShootingError` if the residual does not fall below the tolerances in
        ``MAX_ITERATIONS`` Newton iterations or turns non-finite."""
        nodes = guess.copy()
        defects, tip_r, tip_j, strains = self.residual(nodes)
        merit = self.merit(defects, tip_r)
        fresh = False
        if cache.blocks is None:
            self._refresh(nodes, cache)
            fresh = True
        iterations = 0
        ratio = None  # the last iteration's merit reduction
        while merit >= 1.0:
            if not np.isfinite(merit) or iterations >= MAX_ITERATIONS:
                raise MultipleShootingError(f"multiple shooting did not converge (merit {merit:.3g})")
            iterations += 1
            update = self.newton_update(defects, tip_r, tip_j, cache)
            if self.strains is not None and ratio is not None and ratio * merit < LINEARIZED_BELOW:
                # the last iteration's reduction takes this one below the tolerances: the step is taken
                # without evaluating the transition again (like single shooting's linearized last step)
                nodes = nodes + update
                return nodes, self.strains(nodes[:-1], self.point_constants), iterations
            fraction = 1.0
            for _ in range(MAX_BACKTRACKS + 1):
                trial = nodes + fraction * update
                t_defects, t_tip, t_tip_j, t_strains = self.residual(trial)
                t_merit = self.merit(t_defects, t_tip)
                if (np.isfinite(t_merit) and t_merit < merit) or not fresh:
                    break  # descent, or a stale Jacobian to refresh first
                fraction *= 0.5
            if not (np.isfinite(t_merit) and t_merit < merit):
                if fresh:
                    raise MultipleShootingError(f"multiple shooting: no descent (merit {merit:.3g})")
                self._refresh(nodes, cache)
                fresh = True
                continue
            ratio = t_merit / merit
            slow = ratio > SLOW_CONVERGENCE
            nodes, defects, tip_r, tip_j, strains, merit = trial, t_defects, t_tip, t_tip_j, t_strains, t_merit
            fresh = slow and merit >= 1.0
            if fresh:
                self._refresh(nodes, cache)
        return nodes, strains, iterations

    def _refresh(self, nodes: np.ndarray, cache: JacobianCache) -> None:
        cache.blocks = self.blocks(nodes)
        cache.sensitivities = self.sensitivities(cache.blocks)
        cache.band = self.band(cache.blocks)
        cache.refreshes += 1


PREDICTOR_ORDER = 2


def predicted_nodes(nodes: np.ndarray, previous: np.ndarray | None, earlier: np.ndarray | None) -> np.ndarray:
    """The next step's nodes extrapolated from the last ones (quadratic with three, linear with two)."""
    if previous is None:
        return nodes
    if earlier is None or PREDICTOR_ORDER < 2:
        return 2.0 * nodes - previous
    return 3.0 * (nodes - previous) + earlier


def euler_transition(constants, step_length: float):
    """Phi of the "euler" scheme: ``dynamic_rhs`` then :func:`sim.catheter.rod.euler_update`."""
    from sim.catheter.dynamics import dynamic_rhs

    def transition(rows: np.ndarray, point_constants: np.ndarray):
        dy, strains = dynamic_rhs(rows, point_constants, constants)
        return euler_update(rows, dy, step_length), strains

    return transition
