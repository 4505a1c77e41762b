"""The paper's pose-dependent MPC with embedded integrator (Bettega et al. 2022, Sections 3.2–3.4),
and options beyond the paper: the plant-tension guarantee, the feed-forward (``mpc-ff``), a
tension-change weight scheduled by the cables' lift and a reference governor.

Per control step (period T_s):

1. Augmented state ``χ(k) = [Δχ_c(k); y_c(k)]`` with ``χ_c = [ṗ; p]`` from the measured
   velocity and position (Eq. 6, 8); the previous measured state is kept for the difference.
2. ``B_d(p)`` from the measured pose, held over the horizon; prediction ``Y = F·χ + Φ(p)·ΔT``
   (Eq. 11–12); the reference held constant over the horizon (Eq. 14).
3. The QP of Eq. 13 with ``T_min <= T(k+j) <= T_max``, ``T(k+j) = T(k-1) + Σ_{i<=j} ΔT(k+i)``,
   for ``j < N_c``, solved by a named solver (the exact 3-variable box solver of
   :mod:`.boxqp` for ``N_c = 1``, or a qpsolvers backend); the first move is applied.
4. Motor torques by Eq. 15 from the optimal tensions and the reference motor speeds and
   accelerations (inverse kinematics of the reference); no tension measurement.

Everything that does not depend on the pose is computed once. The continuous input matrix
factors as ``B_c(p) = Ḡ_c·V(p)`` with ``Ḡ_c = [-I/m; 0]`` constant, so ``B(p) = B̄·V(p)`` and
``Φ(p) = Φ̄·blockdiag(V(p), …, V(p))``: the Hessian ``Φᵀ R_Y Φ + R_ΔT`` and the linear term come
from the precomputed ``Φ̄ᵀ R_Y Φ̄``, ``Φ̄ᵀ R_Y F`` and ``Φ̄ᵀ R_Y F_des`` with a few 3×3 products.
A step is two compiled kernels on buffers kept between steps (:func:`_prepare`: the state and
the QP; :func:`_finish`: the first move, the memory and Eq. 15) around the solver; with the box
solver the three run as one compiled call.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import qpsolvers
import scipy.linalg
import scipy.sparse
from numpy.typing import ArrayLike, NDArray

from cspr_gym import physics
from cspr_gym._numba import njit_noalloc_using
from cspr_gym.params import RobotParams

from . import tension_rate
from .base import Controller, FloatArray
from .boxqp import BOX_QP_SOLVER, _box_qp3, solve_box_qp3
from .tension_rate import check_fall_ratio, fall_floor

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
    schedule: FloatArray,
) -> None:
    """The normalized QP of Eq. 13 at the pose ``position`` (m), into ``hessian``, ``linear``,
    ``lower``/``upper`` (the tension bounds minus T(k-1), tiled over N_c).

    With ``D = blockdiag(V(p))`` (Φ(p) = Φ̄·D): ``H = sym(Dᵀ·quadratic·D) + ρ(p)·change_weight``,
    ``ρ(p) = (s_0/s_z)^n`` where ``s_z² = Σ_i u_iz² < s_0²`` (``schedule`` = (s_0, n)), else 1,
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
    factor = 1.0
    if schedule[1] > 0.0:
        lift = w[2, 2] * w[2, 2] + w[3, 2] * w[3, 2] + w[4, 2] * w[4, 2]  # s_z² = Σ u_iz²
        if lift < schedule[0] * schedule[0]:
            factor = (schedule[0] * schedule[0] / max(lift, 1e-12)) ** (0.5 * schedule[1])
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
                    hessian[3 * a + i, 3 * b + j] = total + factor * change_weight[3 * a + i, 3 * b + j]
    for k in range(m):  # exact symmetry for the backends that assume it
        for j in range(k + 1, m):
            mean = 0.5 * (hessian[k, j] + hessian[j, k])
            hessian[k, j] = mean
            hessian[j, k] = mean
    for k in range(m):
        lower[k] = bounds[0, k % 3] - previous[k % 3]
        upper[k] = bounds[1, k % 3] - previous[k % 3]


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
        violation = max(violation, bounds[0, i] - t, t - bounds[1, i])
        tensions[i] = min(max(t, bounds[0, i]), bounds[1, i])  # removes the solver's tolerance only
    if not finite or violation > bounds[2, 0]:
        for i in range(3):
            tensions[i] = previous[i]  # the last feasible tensions
        return -1.0
    return violation


@njit_noalloc_using(physics)
def _ceiling_map(z: float, ceiling: FloatArray) -> tuple[float, float, float]:
    """The reference governor's height map z ↦ z_g and its first two derivatives: identity up to
    z_c - w, the constant z_c from z_c + w, C² between (``ceiling`` = (z_c, w), m)."""
    start, span = ceiling[0] - ceiling[1], 2.0 * ceiling[1]
    x = (z - start) / span
    if x <= 0.0:
        return z, 1.0, 0.0
    if x >= 1.0:
        return ceiling[0], 0.0, 0.0
    # h(x) = x - x³ + x⁴/2: h(0) = 0, h'(0) = 1, h'(1) = h''(0) = h''(1) = 0, h(1) = 1/2
    h = x - x * x * x + 0.5 * x * x * x * x
    return start + span * h, 1.0 - 3.0 * x * x + 2.0 * x * x * x, (6.0 * x * x - 6.0 * x) / span


@njit_noalloc_using(physics)
def _govern(obs: FloatArray, layout: NDArray[np.int64], ceiling: FloatArray, preview: bool, out: FloatArray) -> None:
    """``obs`` into ``out`` with the reference's height passed through :func:`_ceiling_map`:
    z_g, ż_g = z_g'·ż, z̈_g = z_g'·z̈ + z_g''·ż² for the reference, z_g for every previewed position."""
    for j in range(obs.shape[0]):
        out[j] = obs[j]
    z, velocity, acceleration = obs[layout[2] + 2], obs[layout[3] + 2], obs[layout[4] + 2]
    height, slope, curvature = _ceiling_map(z, ceiling)
    out[layout[2] + 2] = height
    out[layout[3] + 2] = slope * velocity
    out[layout[4] + 2] = slope * acceleration + curvature * velocity * velocity
    if preview:
        for j in range(layout[6] // 3):
            k = layout[5] + 3 * j + 2
            out[k] = _ceiling_map(obs[k], ceiling)[0]


# --- one control step: before and after the solver --------------------------------------------

#: Rows of a step's vector scratch (``rows``, (ROWS, 3)).
R_POS, R_VEL, R_REF, R_REF_VEL, R_REF_ACC, R_FEEDFORWARD, R_PREVIOUS, R_TENSIONS = 0, 1, 2, 3, 4, 5, 6, 7
R_ACC, R_POS_AHEAD, R_VEL_AHEAD, R_ZERO, R_LENGTHS, R_UNITS = 8, 9, 10, 11, 12, 13
R_FALL = 16  # the last applied tensions, or the start pose's static ones: the fall limit's T(k-1)
ROWS = 17
#: Layout of the memory kept between steps (``memory``, (MEMORY,)).
M_STATE, M_HAS_STATE, M_TENSIONS, M_HAS_TENSIONS, M_OFFSET = 0, 6, 7, 10, 11
MEMORY = 14
#: Layout of ``mode``: feed-forward (1/0), plant-tension guarantee (1/0), look-ahead time (s),
#: anticipation of the future bounds (1/0), control period (s), T_min, T_max, the margin (N),
#: the friction allowance (N) and its speed scale (rad/s), the lift schedule (s_0, n), the fall
#: limit's ρ (0: off).
O_FEEDFORWARD, O_GUARANTEE, O_LOOKAHEAD, O_ANTICIPATE, O_PERIOD = 0, 1, 2, 3, 4
O_T_MIN, O_T_MAX, O_MARGIN, O_FRICTION_MARGIN, O_FRICTION_SCALE = 5, 6, 7, 8, 9
O_SCHEDULE = 10  # and 11: the lift schedule's s_0 and exponent n (n = 0: off)
O_FALL = 12


@njit_noalloc_using(physics, tension_rate)
def _prepare(
    obs: FloatArray,
    layout: NDArray[np.int64],
    prm: FloatArray,
    mode: FloatArray,
    memory: FloatArray,
    quadratic: FloatArray,
    change_weight: FloatArray,
    free_response: FloatArray,
    target_map: FloatArray,
    bounds: FloatArray,
    hessian: FloatArray,
    linear: FloatArray,
    lower: FloatArray,
    upper: FloatArray,
    state: FloatArray,
    rows: FloatArray,
    w: FloatArray,
    w_id: FloatArray,
) -> bool:
    """The QP of this step from the flat observation ``obs``; False if ``obs`` is not finite.

    ``layout``: where the observation's blocks start (position, velocity, reference position,
    velocity, acceleration) and the desired outputs' start and length (the reference, Eq. 14,
    or the preview). Paper: χ_c = [ṗ; p], y = p, ``rows[R_PREVIOUS]`` = T(k-1). Feed-forward:
    χ_c = [ṗ - ṙ; p - r], y = p - r, desired y = 0, T_ff = m·V(p)⁻¹·(g - r̈) (Eq. 1) into
    ``rows[R_FEEDFORWARD]`` and ``rows[R_PREVIOUS]`` = T_ff + δ(k-1). Updates the memory's state.
    """
    for j in range(obs.shape[0]):
        if not math.isfinite(obs[j]):
            return False
    for a in range(3):
        rows[R_POS, a] = obs[layout[0] + a]
        rows[R_VEL, a] = obs[layout[1] + a]
        rows[R_REF, a] = obs[layout[2] + a]
        rows[R_REF_VEL, a] = obs[layout[3] + a]
        rows[R_REF_ACC, a] = obs[layout[4] + a]
        rows[R_ZERO, a] = 0.0
    for i in range(3):  # the bounds of this step (N): margin, and the friction allowance by speed
        winding = math.tanh(obs[layout[7] + i] / mode[O_FRICTION_SCALE])
        bounds[0, i] = mode[O_T_MIN] + mode[O_MARGIN] + mode[O_FRICTION_MARGIN] * max(winding, 0.0)
        bounds[1, i] = mode[O_T_MAX] - mode[O_MARGIN] - mode[O_FRICTION_MARGIN] * max(-winding, 0.0)
    feedforward = mode[O_FEEDFORWARD] > 0.5
    for a in range(3):
        velocity, position = rows[R_VEL, a], rows[R_POS, a]
        if feedforward:  # the tracking error's motion
            velocity -= rows[R_REF_VEL, a]
            position -= rows[R_REF, a]
        has = memory[M_HAS_STATE] > 0.5
        state[a] = velocity - memory[M_STATE + a] if has else 0.0  # Δχ_c (Eq. 6)
        state[3 + a] = position - memory[M_STATE + 3 + a] if has else 0.0
        state[6 + a] = position  # y_c
        memory[M_STATE + a] = velocity
        memory[M_STATE + 3 + a] = position
    memory[M_HAS_STATE] = 1.0
    if feedforward:  # Eq. 1 at the measured pose: V(p)·T_ff = m·(g - r̈)
        physics._inverse_dynamics_rows(
            rows[R_POS : R_POS + 1], rows[R_REF_ACC : R_REF_ACC + 1], prm, rows[R_FEEDFORWARD : R_FEEDFORWARD + 1], w_id
        )
        for a in range(3):
            rows[R_PREVIOUS, a] = rows[R_FEEDFORWARD, a] + memory[M_OFFSET + a]
        target = rows[R_ZERO]
    else:
        if memory[M_HAS_TENSIONS] > 0.5:
            for a in range(3):
                rows[R_PREVIOUS, a] = memory[M_TENSIONS + a]
        else:  # first step: the mass at rest, held by the static tensions (nominal model)
            physics._inverse_dynamics_rows(
                rows[R_POS : R_POS + 1], rows[R_ZERO : R_ZERO + 1], prm, rows[R_PREVIOUS : R_PREVIOUS + 1], w_id
            )
            for a in range(3):
                rows[R_PREVIOUS, a] = min(max(rows[R_PREVIOUS, a], bounds[0, a]), bounds[1, a])
        target = obs[layout[5] : layout[5] + layout[6]]
    _qp_terms(
        rows[R_POS],
        state,
        target,
        prm,
        quadratic,
        change_weight,
        free_response,
        target_map,
        rows[R_PREVIOUS],
        bounds,
        hessian,
        linear,
        lower,
        upper,
        w,
        mode[O_SCHEDULE : O_SCHEDULE + 2],
    )
    if mode[O_FALL] > 0.0:
        _fall_bounds(rows, memory, prm, mode, bounds, lower, w_id)
    return True


@njit_noalloc_using(physics, tension_rate)
def _fall_bounds(
    rows: FloatArray,
    memory: FloatArray,
    prm: FloatArray,
    mode: FloatArray,
    bounds: FloatArray,
    lower: FloatArray,
    w_id: FloatArray,
) -> None:
    """The fall limit as an input-rate bound in the QP's box: every T(k+j) >= T_min + ρ·(T(k-1) - T_min)
    (:func:`~.tension_rate.fall_floor`, T(k-1) the last applied tensions, first the static ones of the
    measured pose within [T_min, T_max]), never above the upper bound; ``lower`` bounds the moves from
    ``rows[R_PREVIOUS]``. Over N_c > 1 the first period's floor holds for the whole control horizon."""
    if memory[M_HAS_TENSIONS] > 0.5:
        for a in range(3):
            rows[R_FALL, a] = memory[M_TENSIONS + a]
    else:  # first step: the mass at rest, held by the static tensions (nominal model, Eq. 1)
        physics._inverse_dynamics_rows(
            rows[R_POS : R_POS + 1], rows[R_ZERO : R_ZERO + 1], prm, rows[R_FALL : R_FALL + 1], w_id
        )
        for a in range(3):
            rows[R_FALL, a] = min(max(rows[R_FALL, a], mode[O_T_MIN]), mode[O_T_MAX])
    for k in range(lower.shape[0]):
        a = k % 3
        lower[k] = max(lower[k], _fall_floor_of(rows, mode, bounds, a) - rows[R_PREVIOUS, a])


@njit_noalloc_using(tension_rate, inline=True)
def _fall_floor_of(rows: FloatArray, mode: FloatArray, bounds: FloatArray, a: int) -> float:
    """Cable a's fall floor this period (N): :func:`~.tension_rate.fall_floor` of T(k-1) (``rows[R_FALL]``),
    never above its upper bound."""
    return min(fall_floor(rows[R_FALL, a], mode[O_T_MIN], mode[O_FALL]), bounds[1, a])


@njit_noalloc_using(physics, tension_rate)
def _finish(
    moves: FloatArray,
    solved: bool,
    prm: FloatArray,
    mode: FloatArray,
    bounds: FloatArray,
    memory: FloatArray,
    rows: FloatArray,
    torques: FloatArray,
    w: FloatArray,
) -> float:
    """The tensions T(k) = previous + ΔT(k) into ``rows[R_TENSIONS]``, the memory, and Eq. 15 into
    ``torques`` (1, 3) (N·m). Returns :func:`_first_move`'s violation (N), or -1 for a failed solve
    (then the previous tensions, projected on the bounds and raised to the fall limit's floor if
    ``fall_ratio`` > 0, are applied).

    Eq. 15 takes the motor motion of the reference (paper), or, with the plant-tension guarantee,
    the motion the nominal model predicts for the mass under T(k): p̈ = g - V(p)·T(k)/m (Eq. 1)
    from the measured p, ṗ, taken ``mode[O_LOOKAHEAD]`` s ahead (p + ṗ·τ + p̈·τ²/2, ṗ + p̈·τ).
    """
    tensions = rows[R_TENSIONS]
    violation = _first_move(moves, rows[R_PREVIOUS], bounds, tensions) if solved else -1.0
    if violation < 0.0:
        for a in range(3):
            tensions[a] = min(max(rows[R_PREVIOUS, a], bounds[0, a]), bounds[1, a])
            if mode[O_FALL] > 0.0:  # the fallback falls no faster than a solved step
                tensions[a] = max(tensions[a], _fall_floor_of(rows, mode, bounds, a))
    for a in range(3):
        memory[M_TENSIONS + a] = tensions[a]
        if mode[O_FEEDFORWARD] > 0.5:
            memory[M_OFFSET + a] = tensions[a] - rows[R_FEEDFORWARD, a]  # δ(k)
    memory[M_HAS_TENSIONS] = 1.0
    if mode[O_GUARANTEE] > 0.5:
        physics._geometry(rows, R_POS, prm, w, 0)  # u_i in w[1 + i]
        tau = mode[O_LOOKAHEAD]
        mass = prm[0]
        for a in range(3):
            acc = prm[1 + a] - (w[1, a] * tensions[0] + w[2, a] * tensions[1] + w[3, a] * tensions[2]) / mass
            rows[R_ACC, a] = acc
            rows[R_POS_AHEAD, a] = rows[R_POS, a] + rows[R_VEL, a] * tau + 0.5 * acc * tau * tau
            rows[R_VEL_AHEAD, a] = rows[R_VEL, a] + acc * tau
        physics.motion_torques_rows(
            rows[R_TENSIONS : R_TENSIONS + 1],
            rows[R_POS_AHEAD : R_POS_AHEAD + 1],
            rows[R_VEL_AHEAD : R_VEL_AHEAD + 1],
            rows[R_ACC : R_ACC + 1],
            prm,
            torques,
            w,
        )
    else:  # Eq. 15 with the reference's motor speeds and accelerations (inverse kinematics)
        physics.motion_torques_rows(
            rows[R_TENSIONS : R_TENSIONS + 1],
            rows[R_REF : R_REF + 1],
            rows[R_REF_VEL : R_REF_VEL + 1],
            rows[R_REF_ACC : R_REF_ACC + 1],
            prm,
            torques,
            w,
        )
    return violation


@njit_noalloc_using(physics)
def _anticipate(
    obs: FloatArray,
    layout: NDArray[np.int64],
    prm: FloatArray,
    mode: FloatArray,
    memory: FloatArray,
    bounds: FloatArray,
    saturation_map: FloatArray,
    linear: FloatArray,
    rows: FloatArray,
    points: FloatArray,
    w_id: FloatArray,
) -> None:
    """Add to the QP's ``linear`` term the predicted effect of the bounds the previewed reference
    will meet (feed-forward with preview).

    With δ held at δ(k-1), the total tensions at the future samples j >= 1 would be
    ``T_ff(k+j) + δ(k-1)``, T_ff(k+j) = m·V(p)⁻¹·(g - r̈(k+j)) (Eq. 1, V held as in the
    prediction, r̈ by central differences of the preview); where they leave the bounds, the plant
    gets the projected tensions instead, an extra input ``s_j = clip(·) - (·)``. Its predicted
    effect on the outputs is ``Φ_s·blockdiag(V)·s`` (Φ_s: the pulse response of Eq. 5, block
    (i, j) = C_d·A_d^{i-j}·Ḡ_d), so Eq. 13's linear term gains ``Vᵀ·(Φ̄ᵀR_YΦ_s)·blockdiag(V)·s``
    (``saturation_map`` = Φ̄ᵀR_YΦ_s, normalized, (3, 3N_p)). The MPC then starts to correct before
    the reference needs tensions outside the bounds. ``points``: (3, 3) scratch.
    """
    dt = mode[O_PERIOD]
    start = layout[5]
    n = layout[6] // 3
    total0 = 0.0
    total1 = 0.0
    total2 = 0.0
    physics._geometry(rows, R_POS, prm, rows, R_LENGTHS)  # u_i of V(p) into rows[R_UNITS + i]
    for j in range(1, n):
        for a in range(3):
            before = rows[R_REF, a] if j == 1 else obs[start + 3 * (j - 2) + a]
            here = obs[start + 3 * (j - 1) + a]
            after = obs[start + 3 * j + a]
            points[0, a] = here
            points[1, a] = (after - 2.0 * here + before) / (dt * dt)
        physics._inverse_dynamics_rows(points[0:1], points[1:2], prm, points[2:3], w_id)
        extra = False
        for a in range(3):
            total = points[2, a] + memory[M_OFFSET + a]
            points[2, a] = min(max(total, bounds[0, a]), bounds[1, a]) - total  # s_j
            extra = extra or points[2, a] != 0.0
        if not extra:
            continue
        for a in range(3):  # V·s_j (V's columns u_i are rows 1..3 of the geometry scratch)
            points[1, a] = 0.0
        for i in range(3):
            for a in range(3):
                points[1, a] += rows[R_UNITS + i, a] * points[2, i]
        for a in range(3):
            col = 3 * j + a
            total0 += saturation_map[0, col] * points[1, a]
            total1 += saturation_map[1, col] * points[1, a]
            total2 += saturation_map[2, col] * points[1, a]
    for i in range(3):
        linear[i] += rows[R_UNITS + i, 0] * total0 + rows[R_UNITS + i, 1] * total1 + rows[R_UNITS + i, 2] * total2


@njit_noalloc_using(physics, tension_rate)
def _box_step(
    obs: FloatArray,
    layout: NDArray[np.int64],
    prm: FloatArray,
    mode: FloatArray,
    memory: FloatArray,
    quadratic: FloatArray,
    change_weight: FloatArray,
    free_response: FloatArray,
    target_map: FloatArray,
    bounds: FloatArray,
    hessian: FloatArray,
    linear: FloatArray,
    lower: FloatArray,
    upper: FloatArray,
    state: FloatArray,
    rows: FloatArray,
    w: FloatArray,
    w_id: FloatArray,
    moves: FloatArray,
    torques: FloatArray,
    saturation_map: FloatArray,
    points: FloatArray,
) -> float:
    """:func:`_prepare`, the exact box QP (:mod:`.boxqp`), :func:`_finish` in one call; returns
    the violation of :func:`_finish`, or -2 for a non-finite observation (nothing changed then
    but the memory's state). ``moves``: (2, 3) (the solution in row 0)."""
    finite = _prepare(
        obs,
        layout,
        prm,
        mode,
        memory,
        quadratic,
        change_weight,
        free_response,
        target_map,
        bounds,
        hessian,
        linear,
        lower,
        upper,
        state,
        rows,
        w,
        w_id,
    )
    if not finite:
        return -2.0
    if mode[O_ANTICIPATE] > 0.5:
        _anticipate(obs, layout, prm, mode, memory, bounds, saturation_map, linear, rows, points, w_id)
    solved = _box_qp3(hessian, linear, lower, upper, moves, w_id)
    return _finish(moves[0], solved, prm, mode, bounds, memory, rows, torques, w_id)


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
        solver: ``"box3"``, the exact 3-variable box QP solver of :mod:`.boxqp` (default; needs
            N_c = 1, where the constraints are bounds on ΔT(k)), or a qpsolvers backend in
            ``qpsolvers.available_solvers`` (e.g. ``"daqp"``: dual active set, dense, exact).
            Named, never guessed: N_c > 1 with ``"box3"`` is a ValueError.
        preview: beyond the paper. Eq. 14 holds r(k) constant over the N_p predicted samples, so
            the prediction asks the mass to be where the reference is *now* and a moving
            reference is tracked with a lag. With ``preview=True`` the desired outputs are
            ``[r(k+1); …; r(k+N_p)]`` from the observation's ``preview`` block, which must hold
            the next N_p reference positions at the control period (an env built with
            :meth:`env_requirements`). Registered as ``mpc-preview`` with N_c = 5, chosen on
            random paths that are neither the paper's nor the leaderboard's (docs/controllers.md
            gives the comparison).
        feedforward: beyond the paper (``mpc-ff``). The tensions the reference needs at the
            measured pose, ``T_ff(k) = m·V(p)⁻¹·(g - r̈(k))`` (Eq. 1), plus a correction δ that
            the MPC decides: ``T = T_ff + δ``. With V(p) held over the horizon (as the paper holds
            B_d), T_ff over the horizon makes the model follow the reference exactly, so the
            prediction of the outputs is the reference plus the prediction of the tracking error
            e = p - r, whose model is Eq. 2–10 with input δ and no gravity: the MPC runs on
            χ_c = [ė; e] with desired output 0 (the reference over the whole horizon, not held
            as in Eq. 14), the embedded integrator on δ (ΔT = Δδ: an unknown payload or a
            steady force is integrated out), and the bounds on the *total* tensions,
            T_min <= T_ff(k) + δ(k-1) + Δδ(k) <= T_max. With ``preview=True`` as well (N_c = 1),
            the previewed reference's future tensions are checked against the bounds and the
            predicted effect of their projection enters Eq. 13 (:func:`_anticipate`), so the MPC
            corrects before the reference becomes infeasible. Registered as ``mpc-ff`` with the
            preview, the guarantee, a 0.01 N ``tension_margin``, a 1 N ``friction_margin``, the
            ``lift_schedule`` and a ``reference_ceiling`` 0.25 m below the workspace's top.
        tension_guarantee: beyond the paper. Eq. 15 with the motor motion the plant will have
            (see :func:`_finish`) instead of the reference's: on the nominal robot the plant's
            tensions are then the optimal tensions up to their drift within one control period,
            so they stay within the bounds the QP enforces (the tolerance is in docs/controllers.md).
        guarantee_lookahead: where in the control period the guarantee's motor motion is taken,
            in control periods after the measurement (0: at the measurement; 0.5: mid-period).
        tension_margin: the QP's bounds are [T_min + margin, T_max - margin] (N), room for what the
            nominal model does not know (friction, payload) between the optimal and the plant's
            tensions.
        friction_margin: more room where friction the nominal model lacks acts on the tension: a
            drum winding in (θ̇_i > 0) loses tension to friction, one paying out gains it, so cable
            i's bounds are ``T_min + margin + μ_f·max(0, tanh(θ̇_i/ω_s))`` and
            ``T_max - margin - μ_f·max(0, -tanh(θ̇_i/ω_s))`` (N; θ̇ the measured motor speed,
            ω_s the nominal ``coulomb_velocity_scale``).
        lift_schedule: beyond the paper: ``(s_0, n)`` makes R_ΔT grow where the cables flatten,
            ``R_ΔT(p) = R_ΔT·(s_0/s_z(p))^n`` where ``s_z(p)² = Σ_i u_iz² < s_0²`` (u_i the
            columns of V(p); s_z is how much the cables lift; it falls towards 0 at the anchors'
            plane). The measured pose comes from the drums, so on elastic cables a tension
            change δT moves the *measured* mass by about δT/(k·s_z) vertically while the MPC
            needs a tension change of about m·a/s_z for a vertical correction: the loop through
            the cables' stretch grows like 1/s_z², and above a height the MPC's vertical loop is
            unstable (docs/controllers.md, the hold experiment). A larger R_ΔT there lowers the
            MPC's vertical bandwidth. None (default): R_ΔT constant, as in the paper.
        reference_ceiling: beyond the paper: ``(z_c, w)`` (m), a reference governor: the MPC
            tracks the reference with its height mapped by a C² saturation (identity below
            z_c - w, z_c above z_c + w, see :func:`_ceiling_map`), its velocity and acceleration
            by the chain rule, and every previewed position alike. Near the anchors' plane holding
            the mass needs tensions beyond T_max and the loop through the elastic cables loses
            its margin; the governed reference stays where both are feasible. None (default):
            the reference as it comes.
        fall_ratio: beyond the paper: ρ in [0, 1) of the fall limit (:mod:`.tension_rate`), an
            input-rate bound in the QP's box, T(k+j) >= T_min + ρ·(T(k-1) - T_min), T(k-1) the last
            applied tensions (the start pose's static ones, Eq. 1, at the first step), so that a fast
            fall does not ring the elastic cables below T_min. Registered in ``mpc-guarantee`` with
            ρ = 0.5 (docs/controllers.md). 0 (default): no limit, as in the paper.

    The QP's scale is irrelevant to its minimizer, so it is normalized to unit-size Hessian
    entries (solver tolerances then mean the same for every backend). A failed solve keeps the
    last tensions, sets ``last_solve_failed`` and counts in ``qp_failures`` (per episode).
    """

    name = "mpc"
    require_finite = False  # checked in the compiled step

    def __init__(
        self,
        params: RobotParams,
        observation_structure: dict[str, slice],
        *,
        prediction_horizon: int = 90,
        control_horizon: int = 1,
        output_weight: float | Sequence[float] = 1.0,
        tension_change_weight: float | Sequence[float] = 1e-3,
        solver: str = BOX_QP_SOLVER,
        preview: bool = False,
        feedforward: bool = False,
        tension_guarantee: bool = False,
        guarantee_lookahead: float = 0.5,
        tension_margin: float = 0.0,
        friction_margin: float = 0.0,
        lift_schedule: tuple[float, float] | None = None,
        reference_ceiling: tuple[float, float] | None = None,
        fall_ratio: float = 0.0,
    ) -> None:
        super().__init__(params, observation_structure)
        #: ρ of the fall limit (:mod:`.tension_rate`; 0: none, the paper's MPC).
        self.fall_ratio = check_fall_ratio(fall_ratio)
        n_p = _horizon(prediction_horizon, "prediction_horizon")
        for flag, value in (
            ("preview", preview),
            ("feedforward", feedforward),
            ("tension_guarantee", tension_guarantee),
        ):
            if not isinstance(value, bool):
                raise ValueError(f"{flag} must be True or False, got {value!r}")
        if preview:
            block = observation_structure.get("preview")
            if block is None or block.stop - block.start != 3 * n_p:
                raise ValueError(
                    f"preview=True needs an observation 'preview' of the next {n_p} reference positions "
                    f"({3 * n_p} numbers); build the env with {self.env_requirements(n_p)}"
                )
        self.preview = preview
        self.feedforward = feedforward
        self.tension_guarantee = tension_guarantee
        if not (math.isfinite(guarantee_lookahead) and 0.0 <= guarantee_lookahead <= 2.0):
            raise ValueError(f"guarantee_lookahead must be in [0, 2] control periods, got {guarantee_lookahead!r}")
        self.guarantee_lookahead = float(guarantee_lookahead)
        span = params.tension_max - params.tension_min
        if not (math.isfinite(tension_margin) and 0.0 <= tension_margin < span / 2.0):
            raise ValueError(
                f"tension_margin must be in [0, {span / 2.0}) N (half of T_max - T_min), got {tension_margin!r}"
            )
        self.tension_margin = float(tension_margin)
        if not (math.isfinite(friction_margin) and 0.0 <= friction_margin < span / 2.0 - self.tension_margin):
            raise ValueError(
                f"friction_margin must be in [0, {span / 2.0 - self.tension_margin}) N, got {friction_margin!r}"
            )
        if friction_margin > 0.0 and "motor_speeds" not in observation_structure:
            raise ValueError("friction_margin needs the observation's 'motor_speeds'")
        self.friction_margin = float(friction_margin)
        if lift_schedule is not None:
            lift, exponent = (float(v) for v in lift_schedule)
            if not (0.0 < lift <= math.sqrt(3.0) and math.isfinite(exponent) and exponent > 0.0):
                raise ValueError(
                    f"lift_schedule must be (s_0, n) with 0 < s_0 <= sqrt(3) and n > 0 finite, got {lift_schedule!r}"
                )
            lift_schedule = (lift, exponent)
        #: (s_0, n) of the tension-change weight's schedule, or None (the weight is constant).
        self.lift_schedule = lift_schedule
        if reference_ceiling is not None:
            height, width = (float(v) for v in reference_ceiling)
            if not (math.isfinite(height) and math.isfinite(width) and width > 0.0):
                raise ValueError(
                    f"reference_ceiling must be (z_c, w) (m) with w > 0, both finite, got {reference_ceiling!r}"
                )
            reference_ceiling = (height, width)
        #: (z_c, w) of the reference governor (m), or None (the reference as it comes).
        self.reference_ceiling = reference_ceiling
        self._ceiling = np.array(reference_ceiling or (0.0, 1.0))
        n_c = _horizon(control_horizon, "control_horizon")
        if n_c > n_p:
            raise ValueError(f"control_horizon ({n_c}) must be <= prediction_horizon ({n_p})")
        if solver == BOX_QP_SOLVER:
            if n_c != 1:
                raise ValueError(
                    f"solver {BOX_QP_SOLVER!r} solves the 3-variable QP of control_horizon = 1; for "
                    f"control_horizon = {n_c} name a qpsolvers backend ({sorted(qpsolvers.available_solvers)})"
                )
        elif solver not in qpsolvers.available_solvers:
            raise ValueError(
                f"unknown QP solver {solver!r}; installed: {BOX_QP_SOLVER!r} (control_horizon = 1) and "
                f"{sorted(qpsolvers.available_solvers)}"
            )
        if feedforward and preview and n_c != 1:
            raise ValueError(f"feedforward with preview anticipates the bounds for control_horizon = 1, got {n_c}")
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
        self._sparse = solver != BOX_QP_SOLVER and solver not in _DENSE_SOLVERS
        self._g_ineq_csc = scipy.sparse.csc_matrix(self._g_ineq)
        self._t_min, self._t_max = params.tension_min, params.tension_max
        # --- what the compiled kernels read (C-contiguous float64) ---------------------------
        self._prm = physics.pack_params(params)
        self._kernel_terms = [
            np.ascontiguousarray(m) for m in (self._phi_r_phi, self._r_dt, self._phi_r_f, self._phi_r_fdes)
        ]
        #: Φ̄ᵀ R_Y (normalized): the map of a reference per predicted sample (preview).
        self._phi_r_horizon = np.ascontiguousarray(self._phi_r * self._scale)
        #: The QP's tension bounds (N) and the tolerance beyond which a solution counts as failed (N).
        #: Rows: lower and upper bound per cable (refilled every step), then the tolerance.
        self._bounds = np.array(
            [
                np.full(3, self._t_min + self.tension_margin),
                np.full(3, self._t_max - self.tension_margin),
                np.full(3, _BOUND_TOLERANCE),
            ]
        )
        #: The same without the friction margin (for :meth:`qp`, which has no motor speeds).
        self._static_bounds = self._bounds.copy()
        self._scratch = np.empty((5 + n_c, 3))
        self._id_scratch = np.empty((8, 3))
        #: The QP of each control step, refilled in place (qpsolvers keeps the arrays it is given).
        self._step_arrays = self._qp_arrays()
        self._step_problem = None if solver == BOX_QP_SOLVER else self._problem(self._step_arrays)
        #: Feed-forward with the preview: the future bounds anticipated (see :func:`_anticipate`).
        self.anticipation = feedforward and preview
        self._mode = np.array(
            [
                float(feedforward),
                float(tension_guarantee),
                self.guarantee_lookahead * params.control_period,
                float(self.anticipation),
                params.control_period,
                self._t_min,
                self._t_max,
                self.tension_margin,
                self.friction_margin,
                params.coulomb_velocity_scale,
                *(self.lift_schedule or (0.0, 0.0)),
                self.fall_ratio,
            ]
        )
        self._saturation_map = np.zeros((3, 3))
        if self.anticipation:
            _, steps = prediction_matrices(self.A, self.B_bar, self.C, n_p, n_p)  # a move at every sample
            pulses = steps.copy()
            pulses[:, :-3] -= steps[:, 3:]  # a pulse at j: a step at j minus a step at j + 1
            self._saturation_map = np.ascontiguousarray((self._phi_r @ pulses) * self._scale)
        self._points = np.zeros((3, 3))
        s = observation_structure
        target = s["preview"] if preview else s["reference_position"]
        self._layout = np.array(
            [
                s["position"].start,
                s["velocity"].start,
                s["reference_position"].start,
                s["reference_velocity"].start,
                s["reference_acceleration"].start,
                target.start,
                target.stop - target.start,
                s["motor_speeds"].start if "motor_speeds" in s else s["velocity"].start,
            ],
            dtype=np.int64,
        )
        self._target_map = self._phi_r_horizon if preview else self._kernel_terms[3]
        self._state = np.empty(9)
        self._governed = np.zeros(self.observation_size)
        self._rows = np.zeros((ROWS, 3))
        self._moves = np.zeros((2, 3))
        self._torques = np.empty((1, 3))
        self._memory = np.zeros(MEMORY)
        self.reset()

    # --- episode state ----------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the episode: previous state, last tensions, failure count, timings."""
        super().reset()
        self._memory[:] = 0.0
        #: T^MPC(k) of the last step (N), a fresh array every step.
        self.last_tensions: FloatArray | None = None
        #: T_ff(k) of the last step (N), with ``feedforward`` only.
        self.last_feedforward: FloatArray | None = None
        self.qp_failures = 0
        self.last_solve_failed = False
        #: How far the last solution's tensions lay outside the bounds before projection (N).
        self.last_bound_violation = 0.0
        self._steps = 0

    def set_applied_tensions(self, tensions: ArrayLike) -> None:
        """Bumpless transfer: the plant was commanded ``tensions`` (N), not this step's T^MPC(k)
        (a supervisor applied another controller's, or a blend). The next step's previous tensions
        T(k-1) (Eq. 10's embedded integrator on ΔT) and, with ``feedforward``, its correction
        δ(k) = T - T_ff(k) become those of the command, so this MPC continues from what the plant
        got rather than from its own unapplied plan. Call it after :meth:`control_observation`."""
        applied = np.asarray(tensions, dtype=np.float64).reshape(-1)
        if applied.shape != (3,) or not np.all(np.isfinite(applied)):
            raise ValueError(f"tensions must be 3 finite numbers (N), got {applied.tolist()}")
        if self.last_tensions is None:
            raise ValueError("set_applied_tensions needs a step first: call control_observation()")
        self._memory[M_TENSIONS : M_TENSIONS + 3] = applied
        self._memory[M_HAS_TENSIONS] = 1.0
        if self.feedforward and self.last_feedforward is not None:
            self._memory[M_OFFSET : M_OFFSET + 3] = applied - self.last_feedforward
        self.last_tensions = applied.copy()

    def set_fall_ratio(self, ratio: float) -> None:
        """Set ρ of the fall limit (:mod:`.tension_rate`; 0: none) for the next steps (a supervisor
        gives its MPC bases its own)."""
        self.fall_ratio = check_fall_ratio(ratio)
        self._mode[O_FALL] = self.fall_ratio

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

    def qp(
        self,
        state: FloatArray,
        position: FloatArray,
        reference: FloatArray,
        previous_tensions: FloatArray,
    ) -> qpsolvers.Problem:
        """The QP of Eq. 13 in ΔT_{N_c} (N), as ``½xᵀPx + qᵀx`` with the tension bounds (not the fall
        limit's input-rate bound, ``fall_ratio``, which :meth:`predict` adds from the last applied tensions).

        ``state`` is χ(k) (9,), ``position`` the pose for B_d(p) (m), ``reference`` r(k) (3,) held
        over the horizon (Eq. 14) or one reference per predicted sample ``(N_p, 3)``, and
        ``previous_tensions`` T(k-1) (N).
        """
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
        arrays = self._qp_arrays()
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
            self._static_bounds,
            *arrays,
            self._scratch,
            self._mode[O_SCHEDULE : O_SCHEDULE + 2],
        )
        if self.solver == BOX_QP_SOLVER:  # qpsolvers' form of the same problem
            hessian, linear, lower, upper = arrays
            return qpsolvers.Problem(hessian, linear, lb=lower, ub=upper)
        return self._problem(arrays)

    def solve(self, problem: qpsolvers.Problem) -> FloatArray | None:
        """The optimal ΔT_{N_c} (N) by the named solver, or None when it finds no finite solution."""
        if self.solver == BOX_QP_SOLVER:
            assert problem.lb is not None and problem.ub is not None
            return solve_box_qp3(problem.P, problem.q, problem.lb, problem.ub)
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

    @staticmethod
    def env_requirements(prediction_horizon: int = 90) -> dict[str, Any]:
        """Env options ``preview=True`` needs: the next N_p reference positions, every 2 ms."""
        return {"preview_steps": prediction_horizon, "preview_stride": 1, "frame_skip": 1}

    # --- the control law --------------------------------------------------------------------
    def _kernel_arguments(self, observation: FloatArray) -> tuple[Any, ...]:
        quadratic, change_weight, free_response, _ = self._kernel_terms
        return (
            observation,
            self._layout,
            self._prm,
            self._mode,
            self._memory,
            quadratic,
            change_weight,
            free_response,
            self._target_map,
            self._bounds,
            *self._step_arrays,
            self._state,
            self._rows,
            self._scratch,
            self._id_scratch,
        )

    def control_observation(self, observation: FloatArray) -> FloatArray:
        """Motor torques (N·m) for one flat float64 observation: optimal tensions (Sec. 3.3), then
        Eq. 15 (with the reference's motor motion, or the plant's with ``tension_guarantee``)."""
        if self.reference_ceiling is not None:
            _govern(observation, self._layout, self._ceiling, self.preview, self._governed)
            observation = self._governed
        args = self._kernel_arguments(observation)
        if self.solver == BOX_QP_SOLVER:
            violation = _box_step(*(args + (self._moves, self._torques, self._saturation_map, self._points)))
        elif not _prepare(*args):
            violation = -2.0
        else:
            problem = self._step_problem
            assert problem is not None
            if self._sparse:
                problem.P = scipy.sparse.csc_matrix(self._step_arrays[0])
            if self.anticipation:
                _anticipate(
                    observation,
                    self._layout,
                    self._prm,
                    self._mode,
                    self._memory,
                    self._bounds,
                    self._saturation_map,
                    self._step_arrays[1],
                    self._rows,
                    self._points,
                    self._id_scratch,
                )
            if self.control_horizon > 1:
                problem.h = np.concatenate([self._step_arrays[3], -self._step_arrays[2]])
            moves = self.solve(problem)
            solved = moves is not None
            violation = _finish(
                self._moves[0] if moves is None else moves[:3],
                solved,
                self._prm,
                self._mode,
                self._bounds,
                self._memory,
                self._rows,
                self._torques,
                self._id_scratch,
            )
        if violation == -2.0:
            raise ValueError("observation contains NaN or inf")
        if violation < 0.0:
            self.qp_failures += 1
            self.last_solve_failed = True
        else:
            self.last_solve_failed = False
            self.last_bound_violation = violation
        self.last_tensions = self._rows[R_TENSIONS].copy()
        if self.feedforward:
            self.last_feedforward = self._rows[R_FEEDFORWARD].copy()
        self._steps += 1
        return self._torques[0]

    def control(self, obs: dict[str, FloatArray]) -> FloatArray:
        """Motor torques (N·m) for one observation split into named blocks (see :meth:`control_observation`)."""
        flat = np.zeros(self.observation_size)
        for name, block in self.observation_structure.items():
            flat[block] = obs[name]
        return self.control_observation(flat).copy()
