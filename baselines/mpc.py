"""The paper's pose-dependent MPC with embedded integrator (Bettega et al. 2022, Sections 3.2–3.4).

Per control step (period T_s):

1. Augmented state ``χ(k) = [Δχ_c(k); y_c(k)]`` with ``χ_c = [ṗ; p]`` from the measured
   velocity and position (Eq. 6, 8); the previous measured state is kept for the difference.
2. ``B_d(p)`` from the measured pose, held over the horizon; prediction ``Y = F·χ + Φ(p)·ΔT``
   (Eq. 11–12); the reference held constant over the horizon (Eq. 14).
3. The QP of Eq. 13 with ``T_min <= T(k+j) <= T_max``, ``T(k+j) = T(k-1) + Σ_{i<=j} ΔT(k+i)``,
   for ``j < N_c``, solved by a named qpsolvers backend; the first move is applied.
4. Motor torques by Eq. 15 from the optimal tensions and the reference motor speeds and
   accelerations (inverse kinematics of the reference); no tension measurement.

Everything that does not depend on the pose is computed once. The continuous input matrix
factors as ``B_c(p) = Ḡ_c·V(p)`` with ``Ḡ_c = [-I/m; 0]`` constant, so ``B(p) = B̄·V(p)`` and
``Φ(p) = Φ̄·blockdiag(V(p), …, V(p))``: the Hessian ``Φᵀ R_Y Φ + R_ΔT`` and the linear term come
from the precomputed ``Φ̄ᵀ R_Y Φ̄``, ``Φ̄ᵀ R_Y F`` and ``Φ̄ᵀ R_Y F_des`` with a few 3×3 products.
Those products, the bounds, the first move's checks and Eq. 15 run as compiled kernels on
buffers kept between steps; the QP goes to the named backend through ``qpsolvers.solve_problem``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import qpsolvers
import scipy.linalg
import scipy.sparse
from numpy.typing import ArrayLike

from cspr_gym import physics
from cspr_gym._numba import njit_noalloc_using
from cspr_gym.params import RobotParams

from .base import Controller, FloatArray

__all__ = [
    "MPC",
    "augmented_model",
    "continuous_model",
    "prediction_matrices",
    "zoh_discretize",
    "zoh_double_integrator",
]

#: Backends that take the QP's matrices as dense arrays; the others get CSC matrices.
_DENSE_SOLVERS = frozenset(qpsolvers.dense_solvers)
#: What a backend may raise on a bad or numerically hard problem: a failed solve, not a crash.
_SOLVE_ERRORS = (qpsolvers.QPError, ValueError, ArithmeticError, np.linalg.LinAlgError)
#: A solution may leave the bounds by this much (N) before it counts as a failed solve.
_BOUND_TOLERANCE = 1e-3


# =========================================================================================
# The model (Section 3.2) and the prediction matrices (Eq. 11–12)
# =========================================================================================


def continuous_model(mass: float) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Eq. 2–4 with the structure matrix factored out: ``(A_c, Ḡ_c, B_gc, C_c)``.

    State ``χ_c = [ṗ; p]`` (m/s, m); ``B_c(p) = Ḡ_c·V(p)`` with ``Ḡ_c = [-I/m; 0]`` (1/kg).
    """
    eye, zero = np.eye(3), np.zeros((3, 3))
    a_c = np.block([[zero, zero], [eye, zero]])
    g_c = np.vstack([-eye / mass, zero])
    b_gc = np.vstack([eye, zero])
    c_c = np.hstack([zero, eye])
    return a_c, g_c, b_gc, c_c


def zoh_discretize(a_c: ArrayLike, b_c: ArrayLike, dt: float) -> tuple[FloatArray, FloatArray]:
    """Zero-order-hold discretization by the matrix exponential: ``A_d = e^{A_c·dt}``,
    ``B_d = ∫_0^dt e^{A_c·s} ds·B_c``, from ``expm([[A_c, B_c], [0, 0]]·dt)``."""
    a = np.asarray(a_c, dtype=float)
    b = np.asarray(b_c, dtype=float)
    n, m = b.shape
    block = np.zeros((n + m, n + m))
    block[:n, :n] = a
    block[:n, n:] = b
    phi = scipy.linalg.expm(block * dt)
    return phi[:n, :n], phi[:n, n:]


def zoh_double_integrator(mass: float, dt: float) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Exact ZOH of Eq. 2 in closed form (``A_c² = 0``): ``(A_d, Ḡ_d, B_gd)``.

    ``A_d = I + A_c·dt``, ``∫e^{A_c s}ds = I·dt + A_c·dt²/2``; so ``B_d(p) = Ḡ_d·V(p)`` with
    ``Ḡ_d = [-dt/m·I; -dt²/(2m)·I]`` and ``B_gd = [dt·I; dt²/2·I]``.
    """
    a_c, g_c, b_gc, _ = continuous_model(mass)
    integral = np.eye(6) * dt + a_c * dt**2 / 2.0
    return np.eye(6) + a_c * dt, integral @ g_c, integral @ b_gc


def augmented_model(a_d: ArrayLike, b_d: ArrayLike, c_d: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Eq. 10: the model with embedded integrator, state ``χ = [Δχ_c; y_c]``, input ``ΔT``.

    ``A = [[A_d, 0], [C_d·A_d, I]]``, ``B = [B_d; C_d·B_d]``, ``C = [0, I]``.
    """
    a = np.asarray(a_d, dtype=float)
    b = np.asarray(b_d, dtype=float)
    c = np.asarray(c_d, dtype=float)
    n, q = a.shape[0], c.shape[0]
    big_a = np.block([[a, np.zeros((n, q))], [c @ a, np.eye(q)]])
    big_b = np.vstack([b, c @ b])
    big_c = np.hstack([np.zeros((q, n)), np.eye(q)])
    return big_a, big_b, big_c


def prediction_matrices(
    a: ArrayLike, b: ArrayLike, c: ArrayLike, prediction_horizon: int, control_horizon: int
) -> tuple[FloatArray, FloatArray]:
    """Eq. 12: ``F = [CA; CA²; …; CA^{N_p}]`` and the block lower-triangular Toeplitz
    ``Φ`` with block (i, j) = ``C·A^{i-j}·B`` for ``i >= j`` (0-based), ``j < N_c``."""
    a_ = np.asarray(a, dtype=float)
    b_ = np.asarray(b, dtype=float)
    c_ = np.asarray(c, dtype=float)
    q, m = c_.shape[0], b_.shape[1]
    n_p, n_c = prediction_horizon, control_horizon
    f = np.empty((q * n_p, a_.shape[0]))
    markov = np.empty((n_p, q, m))  # C·A^i·B, i = 0 … N_p-1
    power = np.eye(a_.shape[0])
    for i in range(n_p):
        markov[i] = c_ @ power @ b_
        power = power @ a_
        f[q * i : q * (i + 1)] = c_ @ power
    phi = np.zeros((q * n_p, m * n_c))
    for j in range(n_c):
        for i in range(j, n_p):
            phi[q * i : q * (i + 1), m * j : m * (j + 1)] = markov[i - j]
    return f, phi


def _weights(value: float | Sequence[float], name: str, size: int, allow_zero: bool) -> FloatArray:
    """A scalar or per-axis/per-cable weight as a length-``size`` array, validated."""
    arr = np.atleast_1d(np.asarray(value, dtype=float))
    if arr.shape not in ((1,), (size,)):
        raise ValueError(f"{name} must be a number or {size} numbers, got shape {arr.shape}")
    bad = ~np.isfinite(arr) | (arr < 0.0) | ((arr == 0.0) & (not allow_zero))
    if np.any(bad):
        expected = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"{name} must be finite and {expected}, got {value!r}")
    return np.broadcast_to(arr, (size,)).astype(float)


def _horizon(value: int, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{name} must be an integer >= 1 (samples), got {value!r}")
    return int(value)


# =========================================================================================
# Compiled kernels of one control step (no allocation; numba when installed)
# =========================================================================================


@njit_noalloc_using(physics)
def _qp_terms(
    position: FloatArray,
    state: FloatArray,
    reference: FloatArray,
    prm: FloatArray,
    quadratic: FloatArray,
    change_weight: FloatArray,
    free_response: FloatArray,
    target_map: FloatArray,
    previous: FloatArray,
    bounds: FloatArray,
    hessian: FloatArray,
    linear: FloatArray,
    lower: FloatArray,
    upper: FloatArray,
    w: FloatArray,
) -> None:
    """The normalized QP of Eq. 13 at the pose ``position`` (m), into ``hessian``, ``linear``,
    ``lower``/``upper`` (the tension bounds minus T(k-1), tiled over N_c).

    With ``D = blockdiag(V(p))`` (Φ(p) = Φ̄·D): ``H = sym(Dᵀ·quadratic·D) + change_weight``,
    ``q = -Dᵀ·(target_map·reference - free_response·state)``. ``w``: (5 + N_c, 3) scratch.
    """
    for r in range(3):
        w[0, r] = position[r]
    physics._geometry(w, 0, prm, w, 1)  # u_i (column i of V) in row 2 + i
    m = linear.shape[0]
    n_c = m // 3
    for k in range(m):  # target - F·χ, block a in row 5 + a
        target = 0.0
        for j in range(reference.shape[0]):
            target += target_map[k, j] * reference[j]
        free = 0.0
        for j in range(state.shape[0]):
            free += free_response[k, j] * state[j]
        w[5 + k // 3, k % 3] = target - free
    for a in range(n_c):
        for i in range(3):
            linear[3 * a + i] = -(w[2 + i, 0] * w[5 + a, 0] + w[2 + i, 1] * w[5 + a, 1] + w[2 + i, 2] * w[5 + a, 2])
    for a in range(n_c):
        for b in range(n_c):
            for i in range(3):
                for j in range(3):
                    total = 0.0
                    for r in range(3):
                        row = 0.0
                        for c in range(3):
                            row += quadratic[3 * a + r, 3 * b + c] * w[2 + j, c]
                        total += w[2 + i, r] * row
                    hessian[3 * a + i, 3 * b + j] = total + change_weight[3 * a + i, 3 * b + j]
    for k in range(m):  # exact symmetry for the backends that assume it
        for j in range(k + 1, m):
            mean = 0.5 * (hessian[k, j] + hessian[j, k])
            hessian[k, j] = mean
            hessian[j, k] = mean
    for k in range(m):
        lower[k] = bounds[0] - previous[k % 3]
        upper[k] = bounds[1] - previous[k % 3]


@njit_noalloc_using(physics)
def _first_move(moves: FloatArray, previous: FloatArray, bounds: FloatArray, tensions: FloatArray) -> float:
    """T(k) = T(k-1) + ΔT(k) (N) into ``tensions``, projected on [T_min, T_max] (``bounds``).

    Returns how far the unprojected tensions lay outside the bounds (N), or -1 (and
    ``tensions`` = T(k-1)) when a move is not finite or they lie beyond ``bounds[2]`` (N).
    """
    violation = 0.0
    finite = True
    for i in range(3):
        t = previous[i] + moves[i]
        finite = finite and math.isfinite(t)
        violation = max(violation, bounds[0] - t, t - bounds[1])
        tensions[i] = min(max(t, bounds[0]), bounds[1])  # removes the solver's tolerance only
    if not finite or violation > bounds[2]:
        for i in range(3):
            tensions[i] = previous[i]  # the last feasible tensions
        return -1.0
    return violation


# =========================================================================================
# The controller (Sections 3.3–3.4)
# =========================================================================================


class MPC(Controller):
    """Pose-dependent MPC with embedded integrator, tension bounds in the QP (paper, Sec. 3).

    Args:
        params: the nominal robot (mass, anchors, motors, tension bounds, control period).
        observation_structure: the env's ``observation_structure``.
        prediction_horizon: N_p (samples); the paper's text says 90, its Table 1's
            ``R_Y = I_240`` implies 80.
        control_horizon: N_c (samples), 1 <= N_c <= N_p.
        output_weight: R_Y = diag(w) over the horizon; a number or one per axis (1/m²).
        tension_change_weight: R_ΔT = diag(w) over the control horizon; a number or one per
            cable (1/N²).
        solver: a qpsolvers backend in ``qpsolvers.available_solvers``; ``"daqp"`` (dual
            active set, dense, exact) by default.
        preview: beyond the paper. Eq. 14 holds r(k) constant over the N_p predicted samples, so
            the prediction asks the mass to be where the reference is *now* and a moving
            reference is tracked with a lag. With ``preview=True`` the desired outputs are
            ``[r(k+1); …; r(k+N_p)]`` from the observation's ``preview`` block, which must hold
            the next N_p reference positions at the control period (an env built with
            :meth:`env_requirements`). Registered as ``mpc-preview`` with N_c = 5, chosen on
            random paths that are neither the paper's nor the leaderboard's (docs/controllers.md
            gives the comparison).

    The QP's scale is irrelevant to its minimizer, so it is normalized to unit-size Hessian
    entries (solver tolerances then mean the same for every backend). A failed solve keeps the
    last tensions, sets ``last_solve_failed`` and counts in ``qp_failures`` (per episode).
    """

    name = "mpc"

    def __init__(
        self,
        params: RobotParams,
        observation_structure: dict[str, slice],
        *,
        prediction_horizon: int = 90,
        control_horizon: int = 1,
        output_weight: float | Sequence[float] = 1.0,
        tension_change_weight: float | Sequence[float] = 1e-3,
        solver: str = "daqp",
        preview: bool = False,
    ) -> None:
        super().__init__(params, observation_structure)
        n_p = _horizon(prediction_horizon, "prediction_horizon")
        if preview:
            block = observation_structure.get("preview")
            if block is None or block.stop - block.start != 3 * n_p:
                raise ValueError(
                    f"preview=True needs an observation 'preview' of the next {n_p} reference positions "
                    f"({3 * n_p} numbers); build the env with {self.env_requirements(n_p)}"
                )
        self.preview = preview
        n_c = _horizon(control_horizon, "control_horizon")
        if n_c > n_p:
            raise ValueError(f"control_horizon ({n_c}) must be <= prediction_horizon ({n_p})")
        if solver not in qpsolvers.available_solvers:
            raise ValueError(f"unknown QP solver {solver!r}; installed: {sorted(qpsolvers.available_solvers)}")
        self.prediction_horizon = n_p
        self.control_horizon = n_c
        self.solver = solver
        self.output_weight = _weights(output_weight, "output_weight", 3, allow_zero=False)
        self.tension_change_weight = _weights(tension_change_weight, "tension_change_weight", 3, allow_zero=True)

        # --- pose-independent precomputation (Eq. 5–14) -------------------------------------
        a_d, g_d, _ = zoh_double_integrator(params.mass, params.control_period)
        _, _, _, c_d = continuous_model(params.mass)
        #: Eq. 10 with B(p) = B̄·V(p).
        self.A, self.B_bar, self.C = augmented_model(a_d, g_d, c_d)
        self.A_d, self.G_d, self.C_d = a_d, g_d, c_d
        #: Eq. 12 with Φ(p) = Φ̄·blockdiag(V(p)).
        self.F, self.Phi_bar = prediction_matrices(self.A, self.B_bar, self.C, n_p, n_c)
        r_y = np.tile(self.output_weight, n_p)
        self._phi_r = self.Phi_bar.T * r_y  # Φ̄ᵀ R_Y, (3N_c, 3N_p)
        phi_r_phi = self._phi_r @ self.Phi_bar
        r_dt = np.diag(np.tile(self.tension_change_weight, n_c))
        # Normalization of the QP (same minimizer): Hessian entries of order one.
        self._scale = 1.0 / float(np.mean(np.diag(phi_r_phi + r_dt)))
        self._phi_r_phi = phi_r_phi * self._scale
        self._r_dt = r_dt * self._scale
        self._phi_r_f = (self._phi_r @ self.F) * self._scale  # Φ̄ᵀ R_Y F
        self._phi_r_fdes = (self._phi_r @ np.tile(np.eye(3), (n_p, 1))) * self._scale  # Φ̄ᵀ R_Y F_des (Eq. 14)
        # Absolute tensions over the control horizon: T(k+j) = T(k-1) + Σ_{i<=j} ΔT(k+i) = 1·T(k-1) + L·ΔT.
        self._cumulative = np.kron(np.tril(np.ones((n_c, n_c))), np.eye(3))
        self._g_ineq = np.vstack([self._cumulative, -self._cumulative])
        self._sparse = solver not in _DENSE_SOLVERS
        self._g_ineq_csc = scipy.sparse.csc_matrix(self._g_ineq)
        self._t_min, self._t_max = params.tension_min, params.tension_max
        # --- what the compiled kernels read (C-contiguous float64) ---------------------------
        self._prm = physics.pack_params(params)
        self._kernel_terms = [
            np.ascontiguousarray(m) for m in (self._phi_r_phi, self._r_dt, self._phi_r_f, self._phi_r_fdes)
        ]
        #: Φ̄ᵀ R_Y (normalized): the map of a reference per predicted sample (preview).
        self._phi_r_horizon = np.ascontiguousarray(self._phi_r * self._scale)
        #: T_min, T_max (N) and the tolerance beyond which a solution counts as failed (N).
        self._bounds = np.array([self._t_min, self._t_max, _BOUND_TOLERANCE])
        self._scratch = np.empty((5 + n_c, 3))
        #: The QP of each control step, refilled in place (qpsolvers keeps the arrays it is given).
        self._step_arrays = self._qp_arrays()
        self._step_problem = self._problem(self._step_arrays)
        self._motion_scratch = np.empty((4, 3))
        self.reset()

    # --- episode state ----------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the episode: previous state, last tensions, failure count, timings."""
        super().reset()
        self._previous_state: FloatArray | None = None
        self.last_tensions: FloatArray | None = None
        self.qp_failures = 0
        self.last_solve_failed = False
        #: How far the last solution's tensions lay outside the bounds before projection (N).
        self.last_bound_violation = 0.0
        self._steps = 0

    def stats(self) -> dict[str, Any]:
        """Counts of this episode: control steps, failed QP solves, and the solver's name."""
        return {"steps": self._steps, "qp_failures": self.qp_failures, "solver": self.solver}

    # --- the QP (Section 3.3) ---------------------------------------------------------------
    def _qp_arrays(self) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """Fresh buffers of the QP: Hessian, linear term, lower and upper bounds on the moves."""
        m = 3 * self.control_horizon
        return np.empty((m, m)), np.empty(m), np.empty(m), np.empty(m)

    def _problem(self, arrays: tuple[FloatArray, FloatArray, FloatArray, FloatArray]) -> qpsolvers.Problem:
        """The qpsolvers problem on the buffers (CSC matrices for the sparse backends)."""
        hessian, linear, lower, upper = arrays
        p_mat: Any = scipy.sparse.csc_matrix(hessian) if self._sparse else hessian
        if self.control_horizon == 1:  # the constraints are bounds on ΔT(k) itself
            return qpsolvers.Problem(p_mat, linear, lb=lower, ub=upper)
        g_mat = self._g_ineq_csc if self._sparse else self._g_ineq
        return qpsolvers.Problem(p_mat, linear, G=g_mat, h=np.concatenate([upper, -lower]))

    def _fill_qp(
        self,
        arrays: tuple[FloatArray, FloatArray, FloatArray, FloatArray],
        state: FloatArray,
        position: FloatArray,
        reference: FloatArray,
        previous_tensions: FloatArray,
    ) -> None:
        """Eq. 13 at the pose ``position`` into ``arrays`` (see :meth:`qp`)."""
        ref = np.asarray(reference, dtype=float)
        if ref.shape == (3,):
            target_map = self._kernel_terms[3]  # Φ̄ᵀ R_Y F_des (Eq. 14)
        elif ref.shape == (self.prediction_horizon, 3):
            target_map = self._phi_r_horizon
            ref = ref.reshape(-1)
        else:
            raise ValueError(f"reference must have shape (3,) or ({self.prediction_horizon}, 3) (m), got {ref.shape}")
        pos = np.asarray(position, dtype=float)
        chi = np.asarray(state, dtype=float)
        prev = np.asarray(previous_tensions, dtype=float)
        if pos.shape != (3,) or chi.shape != (9,) or prev.shape != (3,):
            raise ValueError(
                f"position (m) and previous_tensions (N) must have shape (3,) and state shape (9,), "
                f"got {pos.shape}, {prev.shape} and {chi.shape}"
            )
        quadratic, change_weight, free_response, _ = self._kernel_terms
        _qp_terms(
            pos,
            chi,
            ref,
            self._prm,
            quadratic,
            change_weight,
            free_response,
            target_map,
            prev,
            self._bounds,
            *arrays,
            self._scratch,
        )

    def augmented_state(self, position: FloatArray, velocity: FloatArray) -> FloatArray:
        """χ(k) = [Δχ_c(k); y_c(k)] (Eq. 6, 8) from the measured pose; Δ = 0 at the first step."""
        chi_c = np.concatenate([velocity, position])
        previous = chi_c if self._previous_state is None else self._previous_state
        return np.concatenate([chi_c - previous, position])

    def qp(
        self,
        state: FloatArray,
        position: FloatArray,
        reference: FloatArray,
        previous_tensions: FloatArray,
    ) -> qpsolvers.Problem:
        """The QP of Eq. 13 in ΔT_{N_c} (N), as ``½xᵀPx + qᵀx`` with the tension bounds.

        ``state`` is χ(k) (9,), ``position`` the pose for B_d(p) (m), ``reference`` r(k) (3,) held
        over the horizon (Eq. 14) or one reference per predicted sample ``(N_p, 3)``, and
        ``previous_tensions`` T(k-1) (N).
        """
        arrays = self._qp_arrays()
        self._fill_qp(arrays, state, position, reference, previous_tensions)
        return self._problem(arrays)

    def solve(self, problem: qpsolvers.Problem) -> FloatArray | None:
        """The optimal ΔT_{N_c} (N), or None when the backend finds no finite solution."""
        try:
            solution = qpsolvers.solve_problem(problem, solver=self.solver)
        except _SOLVE_ERRORS:
            return None
        if solution is None or not solution.found or solution.x is None:
            return None
        x = np.asarray(solution.x, dtype=float)
        if x.shape != (3 * self.control_horizon,) or not all(map(math.isfinite, x.tolist())):
            return None
        return x

    def optimal_tensions(self, position: FloatArray, velocity: FloatArray, reference: FloatArray) -> FloatArray:
        """T^MPC(k) (N): the first move of the QP's optimum added to T(k-1); updates the memory."""
        state = self.augmented_state(position, velocity)
        previous = self.last_tensions
        if previous is None:  # first step: the mass at rest, held by the static tensions (nominal model)
            previous = np.minimum(np.maximum(physics.static_tensions(position, self.params), self._t_min), self._t_max)
        self._fill_qp(self._step_arrays, state, position, reference, previous)
        problem = self._step_problem
        if self._sparse:
            problem.P = scipy.sparse.csc_matrix(self._step_arrays[0])
        if self.control_horizon > 1:
            problem.h = np.concatenate([self._step_arrays[3], -self._step_arrays[2]])
        moves = self.solve(problem)
        tensions = np.empty(3)
        violation = -1.0 if moves is None else _first_move(moves, previous, self._bounds, tensions)
        if violation < 0.0:
            self.qp_failures += 1
            self.last_solve_failed = True
            tensions[:] = previous  # the last feasible tensions
        else:
            self.last_solve_failed = False
            self.last_bound_violation = violation
        self._previous_state = np.concatenate([velocity, position])
        self.last_tensions = tensions
        self._steps += 1
        return tensions

    @staticmethod
    def env_requirements(prediction_horizon: int = 90) -> dict[str, Any]:
        """Env options ``preview=True`` needs: the next N_p reference positions, every 2 ms."""
        return {"preview_steps": prediction_horizon, "preview_stride": 1, "frame_skip": 1}

    # --- the control law --------------------------------------------------------------------
    def control(self, obs: dict[str, FloatArray]) -> FloatArray:
        """Motor torques (N·m): optimal tensions (Sec. 3.3), then Eq. 15 with reference motor motion."""
        target = (
            obs["preview"].reshape(self.prediction_horizon, 3) if self.preview else obs["reference_position"]
        )  # Eq. 14, or the previewed reference
        tensions = self.optimal_tensions(obs["position"], obs["velocity"], target)
        torques = np.empty((1, 3))
        physics.motion_torques_rows(  # Eq. 15 with the reference's motor speeds and accelerations
            tensions.reshape(1, 3),
            obs["reference_position"].reshape(1, 3),
            obs["reference_velocity"].reshape(1, 3),
            obs["reference_acceleration"].reshape(1, 3),
            self._prm,
            torques,
            self._motion_scratch,
        )
        return torques.reshape(3)
