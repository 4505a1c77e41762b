"""Physics of the 3-cable suspended robot: one implementation, pure functions.

Conventions (paper, Eq. 1 and Eq. 15):

* ``p`` is the mass position (m); cable i runs from anchor ``A_i`` to the mass, with
  length ``l_i = |p - A_i|`` and unit vector ``u_i = (p - A_i) / l_i`` (anchor → mass).
* The cable pulls the mass with ``-T_i·u_i``: ``m·p̈ = m·g - Σ T_i·u_i = m·g - V·T`` (Eq. 1),
  where the structure matrix ``V`` has the ``u_i`` as columns.
* Motor angle ``θ_i``: free cable length ``L_i = l_i0 - r_i·θ_i``, so a positive torque winds
  the cable in. Motor model ``J·θ̈ + f_v·θ̇ + C_friction + r·T = C_m`` (Eq. 15 read as the plant).
* Rigid cables: ``l_i <= L_i``; a taut cable has ``l_i = L_i``. ``gap_i = L_i - l_i >= 0`` is the
  slack length. Tensions come from a 3×3 linear complementarity problem (T >= 0, gap'' >= 0),
  so a cable that would need a negative tension goes slack and its motor spins freely; a slack
  cable that reaches its free length re-tautens with an inelastic impulse.
* Elastic cables: ``T_i = max(0, k·s_i + d·ṡ_i)`` for stretch ``s_i = l_i - L_i > 0``, else 0.

The state of one robot is 12 numbers: ``[p(3), ṗ(3), θ(3), θ̇(3)]``. Kernels take the robot's
parameters packed by :func:`pack_params` and run compiled with numba when it is installed
(pure Python otherwise: the same code, slower; see ``cspr_gym._numba``). :func:`step_robot`
advances one robot in place; the env's step kernels (``cspr_gym.envs.kernels``) call it for
the single and the vector environment alike, and :func:`step_batch` for N robots at once.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cspr_gym._numba import njit, njit_noalloc
from cspr_gym.params import RobotParams

FloatArray = NDArray[np.float64]

# --- packed parameter layout -------------------------------------------------------------
# Index of each scalar, and of the first entry of each vector (anchor A1's x, motor 1's value):
# the kernels read ``prm[P_RADIUS_1 + i]`` for motor i + 1, ``prm[P_ANCHOR_1 + 3 * i + a]`` for
# axis a of anchor A_{i+1}. The slices give the Python side the whole vectors.
P_MASS = 0
P_GRAVITY_X = 1
P_ANCHOR_1 = 4
P_INERTIA_1 = 13
P_VISCOUS_1 = 16
P_COULOMB_1 = 19
P_COULOMB_SCALE = 22
P_RADIUS_1 = 23
P_LENGTH0_1 = 26
P_CABLE_MODEL = 29
P_STIFFNESS = 30
P_DAMPING = 31
# Derived from the above by pack_params (the same numbers the kernels would compute at every
# step): r_i²/J_i of each motor, and the anchors' trilateration frame of the forward kinematics.
P_REFLECTED_1 = 32
P_FRAME = 35  # e_x (3), e_y (3), e_z (3), then d, i, j (see _forward_kinematics)
# 1/m and each motor's 1/J_i: the dynamics multiply by them instead of dividing by m and J_i at
# every stage (a division costs several multiplications; docs/speed.md, round 13).
P_INV_MASS = 47
P_INV_INERTIA_1 = 48
N_PARAMS = 51
P_GRAVITY = slice(P_GRAVITY_X, P_GRAVITY_X + 3)
P_ANCHORS = slice(P_ANCHOR_1, P_ANCHOR_1 + 9)
P_INERTIA = slice(P_INERTIA_1, P_INERTIA_1 + 3)
P_VISCOUS = slice(P_VISCOUS_1, P_VISCOUS_1 + 3)
P_COULOMB = slice(P_COULOMB_1, P_COULOMB_1 + 3)
P_RADIUS = slice(P_RADIUS_1, P_RADIUS_1 + 3)
P_LENGTH0 = slice(P_LENGTH0_1, P_LENGTH0_1 + 3)

# --- state layout ------------------------------------------------------------------------
S_POS = slice(0, 3)
S_VEL = slice(3, 6)
S_ANGLE = slice(6, 9)
S_SPEED = slice(9, 12)
N_STATE = 12

#: A rigid cable with slack length below this is taut (m).
TAUT_TOLERANCE = 1e-10
#: A taut rigid cable lengthening faster than this separates (m/s).
SEPARATION_TOLERANCE = 1e-9
#: All cables candidates (bit i set: cable i may carry tension).
ALL_CABLES = 7


def pack_params(params: RobotParams) -> FloatArray:
    """The robot's parameters as the flat float64 vector the kernels read."""
    out = np.zeros(N_PARAMS)
    out[P_MASS] = params.mass
    out[P_GRAVITY] = params.gravity_vector
    out[P_ANCHORS] = params.anchor_array.ravel()
    out[P_INERTIA] = params.motor_inertia
    out[P_VISCOUS] = params.viscous_friction
    out[P_COULOMB] = params.coulomb_friction
    out[P_COULOMB_SCALE] = params.coulomb_velocity_scale
    out[P_RADIUS] = params.drum_radius
    out[P_LENGTH0] = params.cable_lengths_at_zero
    out[P_CABLE_MODEL] = 1.0 if params.cable_model == "elastic" else 0.0
    out[P_STIFFNESS] = params.cable_stiffness
    out[P_DAMPING] = params.cable_damping
    _derive_params(out)
    return out


@njit_noalloc
def _derive_params(prm: FloatArray) -> None:
    """The derived entries of packed parameters: r_i²/J_i from ``P_REFLECTED_1`` on, 1/m and 1/J_i
    (``P_INV_MASS``, ``P_INV_INERTIA_1`` on), and the
    frame of the anchors from ``P_FRAME`` on (unit vectors e_x from A1 to A2, e_y towards A3 in
    their plane, e_z = e_x × e_y; d = |A2 - A1|, i and j the coordinates of A3 along e_x, e_y)."""
    prm[P_INV_MASS] = 1.0 / prm[P_MASS]
    for i in range(3):
        r = prm[P_RADIUS_1 + i]
        prm[P_REFLECTED_1 + i] = r * r / prm[P_INERTIA_1 + i]
        prm[P_INV_INERTIA_1 + i] = 1.0 / prm[P_INERTIA_1 + i]
    a1, a2, a3 = P_ANCHOR_1, P_ANCHOR_1 + 3, P_ANCHOR_1 + 6  # first index of each anchor
    ex0, ex1, ex2 = prm[a2] - prm[a1], prm[a2 + 1] - prm[a1 + 1], prm[a2 + 2] - prm[a1 + 2]
    d = math.sqrt(ex0**2 + ex1**2 + ex2**2)
    ex0, ex1, ex2 = ex0 / d, ex1 / d, ex2 / d
    w0, w1, w2 = prm[a3] - prm[a1], prm[a3 + 1] - prm[a1 + 1], prm[a3 + 2] - prm[a1 + 2]
    i_ = ex0 * w0 + ex1 * w1 + ex2 * w2
    ey0, ey1, ey2 = w0 - i_ * ex0, w1 - i_ * ex1, w2 - i_ * ex2
    ny = math.sqrt(ey0**2 + ey1**2 + ey2**2)
    ey0, ey1, ey2 = ey0 / ny, ey1 / ny, ey2 / ny
    j_ = ey0 * w0 + ey1 * w1 + ey2 * w2
    ez0 = ex1 * ey2 - ex2 * ey1
    ez1 = ex2 * ey0 - ex0 * ey2
    ez2 = ex0 * ey1 - ex1 * ey0
    f = P_FRAME
    prm[f], prm[f + 1], prm[f + 2] = ex0, ex1, ex2
    prm[f + 3], prm[f + 4], prm[f + 5] = ey0, ey1, ey2
    prm[f + 6], prm[f + 7], prm[f + 8] = ez0, ez1, ez2
    prm[f + 9], prm[f + 10], prm[f + 11] = d, i_, j_


# =========================================================================================
# Compiled kernels (scalar loops: numba compiles them, Python can also run them)
#
# They take whole scratch arrays and row offsets instead of slices: in numba every array view
# costs two atomic reference-count updates, which dominated the step. ``w`` is a per-robot
# scratch of rows of 3 floats, ``stages`` one of rows of N_STATE floats (RK4 stages).
# =========================================================================================


@njit_noalloc
def _geometry(x: FloatArray, xr: int, prm: FloatArray, w: FloatArray, o: int) -> None:
    """Cable lengths l_i into ``w[o, i]`` and unit vectors u_i (anchor → mass) into rows
    ``w[o + 1 + i]``, for the mass at ``x[xr, 0:3]`` (m)."""
    for i in range(3):
        dx = x[xr, 0] - prm[P_ANCHOR_1 + 3 * i]
        dy = x[xr, 1] - prm[P_ANCHOR_1 + 3 * i + 1]
        dz = x[xr, 2] - prm[P_ANCHOR_1 + 3 * i + 2]
        li = math.sqrt(dx * dx + dy * dy + dz * dz)
        w[o, i] = li
        inv = 1.0 / li  # one division, three multiplications (as _geometry_block)
        w[o + 1 + i, 0] = dx * inv
        w[o + 1 + i, 1] = dy * inv
        w[o + 1 + i, 2] = dz * inv


@njit_noalloc
def _friction(i: int, speed: float, prm: FloatArray) -> float:
    """Friction torque of motor i: f_v·θ̇ + C·tanh(θ̇/ω_s) (N·m)."""
    coulomb = prm[P_COULOMB_1 + i]
    if coulomb == 0.0:  # the default: skip tanh (the term is ±0)
        return prm[P_VISCOUS_1 + i] * speed
    return prm[P_VISCOUS_1 + i] * speed + coulomb * math.tanh(speed / prm[P_COULOMB_SCALE])


@njit_noalloc
def _gap(x: FloatArray, xr: int, prm: FloatArray, i: int, length: float) -> float:
    """Slack length of cable i, gap_i = (l_i0 - r_i·θ_i) - l_i (m); < 0 means stretched."""
    return prm[P_LENGTH0_1 + i] - prm[P_RADIUS_1 + i] * x[xr, 6 + i] - length


@njit_noalloc
def _solve_small(w: FloatArray, o: int, n: int, x: FloatArray, xr: int) -> None:
    """Solve the n×n (n <= 3) system a·y = b by Gaussian elimination with partial pivoting.

    ``a`` is ``w[o:o + n, :n]``, ``b`` is ``w[o + 3, :n]`` (both overwritten); y goes to ``x[xr, :n]``.
    """
    rb = o + 3
    for col in range(n):
        piv = col
        for r in range(col + 1, n):
            if abs(w[o + r, col]) > abs(w[o + piv, col]):
                piv = r
        if piv != col:
            for c in range(n):
                tmp = w[o + col, c]
                w[o + col, c] = w[o + piv, c]
                w[o + piv, c] = tmp
            tmp = w[rb, col]
            w[rb, col] = w[rb, piv]
            w[rb, piv] = tmp
        for r in range(col + 1, n):
            f = w[o + r, col] / w[o + col, col]
            for c in range(col, n):
                w[o + r, c] -= f * w[o + col, c]
            w[rb, r] -= f * w[rb, col]
    for r in range(n - 1, -1, -1):
        s = w[rb, r]
        for c in range(r + 1, n):
            s -= w[o + r, c] * x[xr, c]
        x[xr, r] = s / w[o + r, r]


#: Scratch rows of :func:`_lcp3`: K and b (4 rows), then the reduced system (5 rows).
LCP_ROWS = 9


@njit_noalloc
def _lcp3(w: FloatArray, o: int, cand_mask: int, x: FloatArray, xr: int) -> None:
    """Solve the LCP  y >= 0, v = K·y - b >= 0, y·v = 0  over the candidate indices.

    ``K`` is ``w[o:o + 3]``, ``b`` is ``w[o + 3]``; rows ``o + 4 .. o + 8`` are scratch; y goes
    to ``x[xr]``. Candidates are the bits of ``cand_mask`` (bit i: index i); non-candidates get
    y = 0. ``K`` is symmetric positive definite, so the solution is unique; subsets are tried
    from the largest, and the first that satisfies every condition is taken.
    """
    best_mask = -1
    rb = o + 3
    sk = o + 4  # reduced K at rows sk..sk+2, its b at sk+3, its solution at sk+4
    for pc in range(3, -1, -1):  # decreasing popcount: the full candidate set (all taut) first
        for mask in range(8):
            if (mask & cand_mask) != mask:
                continue
            cnt = (mask & 1) + ((mask >> 1) & 1) + ((mask >> 2) & 1)
            if cnt != pc:
                continue
            n = 0
            i0 = 0
            i1 = 0
            i2 = 0
            for i in range(3):
                if mask & (1 << i):
                    if n == 0:
                        i0 = i
                    elif n == 1:
                        i1 = i
                    else:
                        i2 = i
                    n += 1
            idx = (i0, i1, i2)
            for a in range(n):
                w[sk + 3, a] = w[rb, idx[a]]
                for c in range(n):
                    w[sk + a, c] = w[o + idx[a], idx[c]]
            if n > 0:
                _solve_small(w, sk, n, w, sk + 4)
            ok = True
            for a in range(n):
                if w[sk + 4, a] < 0.0:
                    ok = False
            if not ok:
                continue
            for i in range(3):
                x[xr, i] = 0.0
            for a in range(n):
                x[xr, idx[a]] = w[sk + 4, a]
            for i in range(3):
                if (cand_mask >> i) & 1 and not (mask & (1 << i)):
                    v = -w[rb, i]
                    for c in range(3):
                        v += w[o + i, c] * x[xr, c]
                    if v < -1e-9 * (1.0 + abs(w[rb, i])):
                        ok = False
            if ok:
                best_mask = mask
                break
        if best_mask >= 0:
            break
    if best_mask < 0:  # numerically degenerate: no cable pulls
        for i in range(3):
            x[xr, i] = 0.0


@njit_noalloc
def _taut_mask(x: FloatArray, xr: int, prm: FloatArray, w: FloatArray, o: int, geometry: bool = False) -> int:
    """Rigid cables that are taut and not separating at state ``x[xr]``, as a bit mask: those
    the LCP may put tension on. Scratch rows ``w[o:o + 4]`` (the geometry of this position is
    left there; ``geometry``: it is there already)."""
    if not geometry:
        _geometry(x, xr, prm, w, o)
    mask = 0
    for i in range(3):
        gap = _gap(x, xr, prm, i, w[o, i])
        u = o + 1 + i
        rate = -prm[P_RADIUS_1 + i] * x[xr, 9 + i] - (w[u, 0] * x[xr, 3] + w[u, 1] * x[xr, 4] + w[u, 2] * x[xr, 5])
        if gap <= TAUT_TOLERANCE and rate <= SEPARATION_TOLERANCE:
            mask |= 1 << i
    return mask


@njit_noalloc
def _candidate_mask(x: FloatArray, xr: int, prm: FloatArray, w: FloatArray, o: int, geometry: bool = False) -> int:
    """Cables that may carry tension during a step: the taut set (rigid; the geometry is left in
    ``w``, see :func:`_taut_mask`), all (elastic)."""
    if prm[P_CABLE_MODEL] < 0.5:
        return _taut_mask(x, xr, prm, w, o, geometry)
    return ALL_CABLES


#: Scratch rows of :func:`_derivative_rows`; its tensions are row ``o + DERIV_TENSIONS``.
DERIV_ROWS = 6 + LCP_ROWS
DERIV_TENSIONS = 4


@njit_noalloc
def _derivative_rows(
    x: FloatArray,
    xr: int,
    dr: int,
    torque: FloatArray,
    load: tuple[float, float, float],
    prm: FloatArray,
    cand_mask: int,
    w: FloatArray,
    o: int,
    geometry: bool = False,
) -> None:
    """State derivative ``x[dr]`` at state ``x[xr]`` for motor torques ``torque`` (N·m) and the
    load per unit mass ``load`` (m/s², :func:`_specific_load`: gravity plus the external force
    on the mass); the cables in ``cand_mask`` may pull.

    Scratch rows ``w[o:o + DERIV_ROWS]``; the cable tensions (N) are left in ``w[o + 4]``.
    ``geometry``: the cables' geometry at this position is in ``w[o:o + 4]`` already (the same
    numbers, not computed again).
    """
    if not geometry:
        _geometry(x, xr, prm, w, o)  # lengths w[o], u_i w[o + 1 + i]
    t_row = o + DERIV_TENSIONS
    tau_row = o + 5  # net motor torque before the cable: C_m - friction
    inv_mass = prm[P_INV_MASS]
    gx, gy, gz = load
    vx, vy, vz = x[xr, 3], x[xr, 4], x[xr, 5]
    for i in range(3):
        w[tau_row, i] = torque[i] - _friction(i, x[xr, 9 + i], prm)
    if prm[P_CABLE_MODEL] > 0.5:  # elastic cables
        for i in range(3):
            r = prm[P_RADIUS_1 + i]
            u = o + 1 + i
            stretch = w[o, i] - (prm[P_LENGTH0_1 + i] - r * x[xr, 6 + i])
            rate = w[u, 0] * vx + w[u, 1] * vy + w[u, 2] * vz + r * x[xr, 9 + i]
            t = prm[P_STIFFNESS] * stretch + prm[P_DAMPING] * rate if stretch > 0.0 else 0.0
            w[t_row, i] = t if t > 0.0 else 0.0
    else:  # rigid cables: K·T = b over the taut set (see module docstring)
        kr = o + 6  # K at rows kr..kr+2, b at kr+3, LCP scratch after
        v2 = vx * vx + vy * vy + vz * vz
        for i in range(3):
            r = prm[P_RADIUS_1 + i]
            inv_j = prm[P_INV_INERTIA_1 + i]
            u = o + 1 + i
            uv = w[u, 0] * vx + w[u, 1] * vy + w[u, 2] * vz
            ug = w[u, 0] * gx + w[u, 1] * gy + w[u, 2] * gz
            centripetal = (v2 - uv * uv) / w[o, i]  # l̈ = u·p̈ + (|ṗ|² - (u·ṗ)²)/l
            w[kr + 3, i] = r * w[tau_row, i] * inv_j + ug + centripetal
            for c in range(i):  # K is symmetric: u_i·u_c is u_c·u_i to the bit (products commute)
                w[kr + i, c] = w[kr + c, i]
            for c in range(i, 3):
                uc = o + 1 + c
                dot = w[u, 0] * w[uc, 0] + w[u, 1] * w[uc, 1] + w[u, 2] * w[uc, 2]
                w[kr + i, c] = dot * inv_mass
            w[kr + i, i] += prm[P_REFLECTED_1 + i]  # r²/J
        _lcp3(w, kr, cand_mask, w, t_row)
    # Eq. 1: m·p̈ = m·g - Σ T_i·u_i (+ external force)
    g = (gx, gy, gz)
    for a in range(3):
        x[dr, a] = x[xr, 3 + a]
        acc = g[a]
        for i in range(3):
            acc -= w[t_row, i] * w[o + 1 + i, a] * inv_mass
        x[dr, 3 + a] = acc
    # Eq. 15 as the plant: J·θ̈ = C_m - f_v·θ̇ - C_friction - r·T
    for i in range(3):
        x[dr, 6 + i] = x[xr, 9 + i]
        x[dr, 9 + i] = (w[tau_row, i] - prm[P_RADIUS_1 + i] * w[t_row, i]) * prm[P_INV_INERTIA_1 + i]


@njit_noalloc
def _specific_load(force: FloatArray, prm: FloatArray) -> tuple[float, float, float]:
    """Gravity plus the external force ``force`` (N) per unit mass (m/s²): constant over a
    control period, so computed once for its RK4 stages (the same numbers at every stage)."""
    mass = prm[P_MASS]
    return (
        prm[P_GRAVITY_X] + force[0] / mass,
        prm[P_GRAVITY_X + 1] + force[1] / mass,
        prm[P_GRAVITY_X + 2] + force[2] / mass,
    )


#: Rows of the RK4 stage scratch: k1..k4, the probe state, the state being integrated.
ST_K1, ST_K2, ST_K3, ST_K4, ST_PROBE, ST_STATE = 0, 1, 2, 3, 4, 5
N_STAGES = 6


@njit_noalloc
def _enforce_cables(x: FloatArray, xr: int, prm: FloatArray, carried: FloatArray, w: FloatArray, o: int) -> None:
    """Rigid cables after a step: close the gap of taut cables and apply re-tautening impulses.

    A cable whose slack length is (numerically) zero or negative is put exactly at its free
    length by correcting the motor angle; then an inelastic impulse P (an LCP with the same
    matrix as the tensions) removes any closing speed, conserving momentum of mass and drums.
    Complementarity holds for each cable's total impulse over the step, Q = carried + P >= 0
    (``carried``: the tension impulse it transmitted during the step, N·s): a taut cable that
    an impact elsewhere would jerk apart slower than its own pull re-closes it within the step
    stays taut (P < 0, Q > 0) instead of chattering between taut sets from step to step.
    The state is ``x[xr]`` (updated in place); scratch rows ``w[o:o + 5 + LCP_ROWS]``.
    """
    _geometry(x, xr, prm, w, o)  # lengths w[o], u_i w[o + 1 + i]
    inv_mass = prm[P_INV_MASS]
    constrained = 0
    for i in range(3):
        if _gap(x, xr, prm, i, w[o, i]) <= TAUT_TOLERANCE:
            x[xr, 6 + i] = (prm[P_LENGTH0_1 + i] - w[o, i]) / prm[P_RADIUS_1 + i]
            constrained |= 1 << i
    if constrained == 0:
        return
    kr = o + 4  # K at rows kr..kr+2, b at kr+3, LCP scratch after, total impulse at kr+LCP_ROWS
    for i in range(3):
        r = prm[P_RADIUS_1 + i]
        u = o + 1 + i
        uv = w[u, 0] * x[xr, 3] + w[u, 1] * x[xr, 4] + w[u, 2] * x[xr, 5]
        rate = -r * x[xr, 9 + i] - uv  # d(gap)/dt
        w[kr + 3, i] = -rate
        for c in range(i):  # symmetric, as in _derivative_rows
            w[kr + i, c] = w[kr + c, i]
        for c in range(i, 3):
            uc = o + 1 + c
            dot = w[u, 0] * w[uc, 0] + w[u, 1] * w[uc, 1] + w[u, 2] * w[uc, 2]
            w[kr + i, c] = dot * inv_mass
        w[kr + i, i] += prm[P_REFLECTED_1 + i]  # r²/J
    # LCP in Q: v = K·(Q - carried) + rate >= 0, Q >= 0, Q·v = 0
    for i in range(3):
        for c in range(3):
            if (constrained >> c) & 1:
                w[kr + 3, i] += w[kr + i, c] * carried[c]
    total = kr + LCP_ROWS
    _lcp3(w, kr, constrained, w, total)
    for i in range(3):
        impulse = w[total, i] - carried[i] if (constrained >> i) & 1 else 0.0
        if impulse != 0.0:
            for a in range(3):
                x[xr, 3 + a] -= impulse * w[o + 1 + i, a] * inv_mass
            x[xr, 9 + i] -= prm[P_RADIUS_1 + i] * impulse * prm[P_INV_INERTIA_1 + i]


#: Scratch rows of one robot step (``w`` of shape (WORK_ROWS, 3)): the carried impulse, then
#: what the derivative or the cable enforcement needs. With ``stages`` (N_STAGES, N_STATE),
#: the kernels allocate nothing per step.
WORK_ROWS = 1 + max(DERIV_ROWS, 5 + LCP_ROWS)


@njit_noalloc
def _rk4(
    s: FloatArray,
    torque: FloatArray,
    load: tuple[float, float, float],
    prm: FloatArray,
    h: float,
    w: FloatArray,
    known: int,
    geometry: bool = False,
) -> None:
    """One classical RK4 step of length h (s) of the state ``s[ST_STATE]``, in place, under
    ``torque`` (N·m) and ``load`` (:func:`_specific_load`); the taut set is fixed for the step.
    ``s``: (N_STAGES, N_STATE) stages; ``w``: (WORK_ROWS, 3) scratch.

    ``known`` >= 0: the first stage is already computed for this state, torque and load (by
    :func:`_outputs_rows`, which returned this candidate mask): ``s[ST_K1]`` and the tensions in
    ``w`` are reused instead of computed again (the same numbers). -1: compute it.
    ``geometry``: the cables' geometry at this state is in ``w`` (left by the cable enforcement
    of the step before)."""
    x = ST_STATE
    carried = w[0]  # tension impulse of each cable over the step (RK4 weights), N·s
    o = 1
    t_row = o + DERIV_TENSIONS
    if known >= 0:
        candidate = known
    else:
        candidate = _candidate_mask(s, x, prm, w, o, geometry)
        rigid = prm[P_CABLE_MODEL] < 0.5  # then the candidate mask left the geometry
        _derivative_rows(s, x, ST_K1, torque, load, prm, candidate, w, o, geometry or rigid)
    for i in range(3):
        carried[i] = h / 6.0 * w[t_row, i]
    for j in range(N_STATE):
        s[ST_PROBE, j] = s[x, j] + 0.5 * h * s[ST_K1, j]
    _derivative_rows(s, ST_PROBE, ST_K2, torque, load, prm, candidate, w, o)
    for i in range(3):
        carried[i] += h / 3.0 * w[t_row, i]
    for j in range(N_STATE):
        s[ST_PROBE, j] = s[x, j] + 0.5 * h * s[ST_K2, j]
    _derivative_rows(s, ST_PROBE, ST_K3, torque, load, prm, candidate, w, o)
    for i in range(3):
        carried[i] += h / 3.0 * w[t_row, i]
    for j in range(N_STATE):
        s[ST_PROBE, j] = s[x, j] + h * s[ST_K3, j]
    _derivative_rows(s, ST_PROBE, ST_K4, torque, load, prm, candidate, w, o)
    for i in range(3):
        carried[i] += h / 6.0 * w[t_row, i]
    for j in range(N_STATE):
        s[x, j] += h / 6.0 * (s[ST_K1, j] + 2.0 * s[ST_K2, j] + 2.0 * s[ST_K3, j] + s[ST_K4, j])
    if prm[P_CABLE_MODEL] < 0.5:
        _enforce_cables(s, x, prm, carried, w, o)


@njit
def _outputs(
    state: FloatArray,
    torque: FloatArray,
    force: FloatArray,
    prm: FloatArray,
    tensions: FloatArray,
    slack: NDArray[np.bool_],
) -> None:
    """Instantaneous tensions (N) and slack flags of one robot at ``state`` under ``torque``."""
    s = np.empty((N_STAGES, N_STATE))
    w = np.empty((WORK_ROWS, 3))
    s[ST_STATE] = state
    _outputs_rows(s, torque, _specific_load(force, prm), prm, w)
    for i in range(3):
        tensions[i] = w[1 + DERIV_TENSIONS, i]
        slack[i] = tensions[i] <= 0.0


@njit_noalloc
def _outputs_rows(
    s: FloatArray,
    torque: FloatArray,
    load: tuple[float, float, float],
    prm: FloatArray,
    w: FloatArray,
    geometry: bool = False,
) -> int:
    """Instantaneous tensions of the robot at ``s[ST_STATE]``, left in ``w[1 + DERIV_TENSIONS]`` (N),
    with the state derivative in ``s[ST_K1]``: the first RK4 stage from this state under the same
    torque and load (see :func:`_rk4`'s ``known``). Returns the candidate mask it used.
    ``geometry``: the cables' geometry at this position is in ``w`` already."""
    candidate = _candidate_mask(s, ST_STATE, prm, w, 1, geometry)
    rigid = prm[P_CABLE_MODEL] < 0.5  # then the candidate mask left the geometry
    _derivative_rows(s, ST_STATE, ST_K1, torque, load, prm, candidate, w, 1, geometry or rigid)
    return candidate


@njit_noalloc
def step_robot(
    states: FloatArray,
    n: int,
    torque: FloatArray,
    force: FloatArray,
    prm: FloatArray,
    dt: float,
    substeps: int,
    tensions: FloatArray,
    slack: NDArray[np.bool_],
    w: FloatArray,
    s: FloatArray,
    known: int = -1,
) -> int:
    """Advance robot n (``states[n]``, in place) by ``dt`` (s) with zero-order-hold torques.

    ``torque`` (3,) in N·m, external ``force`` on the mass (3,) in N, ``prm`` from
    :func:`pack_params`; ``w`` (WORK_ROWS, 3) and ``s`` (N_STAGES, N_STATE) are scratch. On
    return ``tensions[n]`` and ``slack[n]`` hold the cable tensions (N) and slack flags at the
    end of the step. Returns a mask to pass as ``known`` to the next call for the same robot
    under the same torque, force and parameters, with ``w`` and ``s`` untouched in between: it
    then reuses the derivative already computed at that state (-1, the default, computes it).
    """
    for j in range(N_STATE):
        s[ST_STATE, j] = states[n, j]
    h = dt / substeps
    # the cable enforcement that ends each RK4 step of rigid cables leaves the geometry of the
    # new position in w (it moves the motors and velocities, not the mass)
    rigid = prm[P_CABLE_MODEL] < 0.5
    load = _specific_load(force, prm)
    for k in range(substeps):
        _rk4(s, torque, load, prm, h, w, known if k == 0 else -1, k > 0 and rigid)
    mask = _outputs_rows(s, torque, load, prm, w, rigid)
    for j in range(N_STATE):
        states[n, j] = s[ST_STATE, j]
    for i in range(3):
        t = w[1 + DERIV_TENSIONS, i]
        tensions[n, i] = t
        slack[n, i] = t <= 0.0
    return mask


@njit
def step_batch(
    states: FloatArray,
    torques: FloatArray,
    forces: FloatArray,
    params: FloatArray,
    dt: float,
    substeps: int,
    tensions: FloatArray,
    slack: NDArray[np.bool_],
) -> None:
    """Advance N robots by ``dt`` (s) with zero-order-hold torques, in place.

    ``states`` (N, 12), ``torques`` (N, 3) in N·m, external ``forces`` on the masses (N, 3) in N,
    ``params`` (N, N_PARAMS) from
    :func:`pack_params`. On return ``tensions`` (N, 3) and ``slack`` (N, 3) hold the cable
    tensions and slack flags at the end of the step.
    """
    w = np.empty((WORK_ROWS, 3))
    s = np.empty((N_STAGES, N_STATE))
    for n in range(states.shape[0]):
        step_robot(states, n, torques[n], forces[n], params[n], dt, substeps, tensions, slack, w, s)


@njit
def _derivative_free(
    state: FloatArray, torque: FloatArray, force: FloatArray, prm: FloatArray, deriv: FloatArray
) -> None:
    """Derivative with the taut set decided at this very state (for ODE solvers)."""
    x = np.empty((2, N_STATE))
    w = np.empty((DERIV_ROWS, 3))
    x[0] = state
    _derivative_rows(x, 0, 1, torque, _specific_load(force, prm), prm, _candidate_mask(x, 0, prm, w, 0), w, 0)
    deriv[:] = x[1]


@njit_noalloc
def _forward_kinematics(angles: FloatArray, prm: FloatArray, out: FloatArray) -> bool:
    """Mass position from motor angles by trilateration, the solution below the anchors.

    Returns False when the three cable lengths cannot meet (the point is then the closest one).
    """
    l0 = prm[P_LENGTH0_1] - prm[P_RADIUS_1] * angles[0]
    l1 = prm[P_LENGTH0_1 + 1] - prm[P_RADIUS_1 + 1] * angles[1]
    l2 = prm[P_LENGTH0_1 + 2] - prm[P_RADIUS_1 + 2] * angles[2]
    a1 = P_ANCHOR_1
    f = P_FRAME  # the frame e_x, e_y, e_z on anchor A1 (see _derive_params)
    ex0, ex1, ex2 = prm[f], prm[f + 1], prm[f + 2]
    ey0, ey1, ey2 = prm[f + 3], prm[f + 4], prm[f + 5]
    ez0, ez1, ez2 = prm[f + 6], prm[f + 7], prm[f + 8]
    d, i_, j_ = prm[f + 9], prm[f + 10], prm[f + 11]
    x = (l0**2 - l1**2 + d * d) / (2.0 * d)
    y = (l0**2 - l2**2 + i_ * i_ + j_ * j_) / (2.0 * j_) - (i_ / j_) * x
    z2 = l0**2 - x * x - y * y
    ok = z2 >= 0.0
    z = math.sqrt(z2) if ok else 0.0
    sz = (-1.0 if ez2 > 0.0 else 1.0) * z  # pick the solution below the anchors' plane
    out[0] = prm[a1] + x * ex0 + y * ey0 + sz * ez0
    out[1] = prm[a1 + 1] + x * ex1 + y * ey1 + sz * ez1
    out[2] = prm[a1 + 2] + x * ex2 + y * ey2 + sz * ez2
    return ok


@njit_noalloc
def _encoder_velocity(
    pos: FloatArray, n: int, speeds: FloatArray, prm: FloatArray, vel: FloatArray, w: FloatArray
) -> None:
    """Mass velocity ``vel[n]`` from motor speeds at ``pos[n]``: V^T·ṗ = l̇ = -r·θ̇ (taut cables).

    ``w``: 5 scratch rows.
    """
    _geometry(pos, n, prm, w, 0)  # u_i in rows 1..3: the system's rows; rhs in row 4
    for i in range(3):
        w[4, i] = -prm[P_RADIUS_1 + i] * speeds[i]
    _solve_small(w, 1, 3, vel, n)


@njit_noalloc
def encoder_pose(
    angles: FloatArray, speeds: FloatArray, prm: FloatArray, n: int, pos: FloatArray, vel: FloatArray, w: FloatArray
) -> None:
    """Pose ``pos[n]`` (m) and velocity ``vel[n]`` (m/s) of robot n from its encoder angles
    ``angles[n]`` (rad) and speeds ``speeds[n]`` (rad/s) (forward kinematics) with the packed
    parameters ``prm`` (:func:`pack_params`); ``w``: 5 scratch rows."""
    _forward_kinematics(angles[n], prm, pos[n])
    _encoder_velocity(pos, n, speeds[n], prm, vel, w)


@njit
def encoder_pose_batch(
    angles: FloatArray, speeds: FloatArray, params: FloatArray, pos: FloatArray, vel: FloatArray
) -> None:
    """Pose and velocity of N robots from encoder angles and speeds (forward kinematics)."""
    w = np.empty((5, 3))
    for n in range(angles.shape[0]):
        encoder_pose(angles, speeds, params[n], n, pos, vel, w)


# =========================================================================================
# Python-level helpers (one robot or arrays of poses; SI units)
# =========================================================================================


def _all_finite(arr: FloatArray) -> bool:
    """True if no NaN or inf (fast for the few numbers of one pose)."""
    return all(map(math.isfinite, arr.ravel().tolist())) if arr.size <= 12 else bool(np.all(np.isfinite(arr)))


def _as_points(p: ArrayLike, name: str = "p") -> FloatArray:
    arr = np.asarray(p, dtype=float)
    if arr.shape[-1:] != (3,):
        raise ValueError(f"{name} must have a last dimension of 3 (x, y, z), got shape {arr.shape}")
    if not _all_finite(arr):
        raise ValueError(f"{name} must be finite, got {arr!r}")
    return arr


def cable_geometry(p: ArrayLike, params: RobotParams) -> tuple[FloatArray, FloatArray]:
    """Cable lengths ``(..., 3)`` (m) and unit vectors ``(..., 3, 3)`` (row i is u_i) at poses ``p``."""
    pts = _as_points(p)
    diff = pts[..., None, :] - params.anchor_array
    lengths = np.linalg.norm(diff, axis=-1)
    return lengths, diff / lengths[..., None]


def structure_matrix(p: ArrayLike, params: RobotParams) -> FloatArray:
    """Structure matrix V(p) ``(..., 3, 3)``: column i is u_i; the cables' force on the mass is -V·T."""
    _, units = cable_geometry(p, params)
    return np.swapaxes(units, -1, -2)


@lru_cache(maxsize=64)
def _packed(params: RobotParams) -> FloatArray:
    """:func:`pack_params`, computed once per robot. Shared: never write to it. (Not flagged
    read-only: numba's fast dispatch does not take read-only arrays.)"""
    return pack_params(params)


def _rows(*arrays: FloatArray) -> tuple[tuple[int, ...], list[FloatArray]]:
    """The arrays broadcast together and flattened to (K, 3) rows, and their common shape."""
    if all(a.shape == (3,) for a in arrays):  # one pose: the common case, made cheap
        return (3,), [a.reshape(1, 3) for a in arrays]
    shape = np.broadcast_shapes(*(a.shape for a in arrays))
    return shape, [np.ascontiguousarray(np.broadcast_to(a, shape).reshape(-1, 3)) for a in arrays]


@njit_noalloc
def _inverse_dynamics_rows(p: FloatArray, a: FloatArray, prm: FloatArray, tensions: FloatArray, w: FloatArray) -> None:
    """Row n of ``tensions``: V(p)·T = m·(g - p̈) at ``p[n]``, ``a[n]`` (Eq. 1); ``w``: 8 scratch rows."""
    mass = prm[P_MASS]
    for n in range(p.shape[0]):
        _geometry(p, n, prm, w, 0)  # u_i in rows 1..3; V's row r is (u_0[r], u_1[r], u_2[r])
        for r in range(3):
            for i in range(3):
                w[4 + r, i] = w[1 + i, r]
            w[7, r] = mass * (prm[P_GRAVITY_X + r] - a[n, r])
        _solve_small(w, 4, 3, tensions, n)


@njit_noalloc
def _inverse_kinematics_rows(
    p: FloatArray,
    v: FloatArray,
    a: FloatArray,
    prm: FloatArray,
    angles: FloatArray,
    speeds: FloatArray,
    accels: FloatArray,
    w: FloatArray,
) -> None:
    """Rows n of motor angles, speeds, accelerations for the mass motion ``p[n], v[n], a[n]``."""
    for n in range(p.shape[0]):
        _geometry(p, n, prm, w, 0)
        for i in range(3):
            angles[n, i], speeds[n, i], accels[n, i] = _motor_motion(v, a, n, prm, w, i)


@njit_noalloc
def _motor_motion(
    v: FloatArray, a: FloatArray, n: int, prm: FloatArray, w: FloatArray, i: int
) -> tuple[float, float, float]:
    """Angle (rad), speed (rad/s), acceleration (rad/s²) of motor i for the mass motion ``v[n], a[n]``,
    with the cable geometry of the pose already in ``w`` (:func:`_geometry` at offset 0)."""
    vx, vy, vz = v[n, 0], v[n, 1], v[n, 2]
    v2 = vx * vx + vy * vy + vz * vz
    u = 1 + i
    uv = w[u, 0] * vx + w[u, 1] * vy + w[u, 2] * vz
    ua = w[u, 0] * a[n, 0] + w[u, 1] * a[n, 1] + w[u, 2] * a[n, 2]
    r = prm[P_RADIUS_1 + i]
    return (prm[P_LENGTH0_1 + i] - w[0, i]) / r, -uv / r, -(ua + (v2 - uv * uv) / w[0, i]) / r


@njit_noalloc
def _motor_torque(i: int, tension: float, speed: float, accel: float, prm: FloatArray) -> float:
    """Eq. 15 for motor i: C_m = J·θ̈ + r·T + f_v·θ̇ + C·tanh(θ̇/ω_s) (N·m)."""
    coulomb = prm[P_COULOMB_1 + i] * math.tanh(speed / prm[P_COULOMB_SCALE])
    return prm[P_INERTIA_1 + i] * accel + prm[P_RADIUS_1 + i] * tension + prm[P_VISCOUS_1 + i] * speed + coulomb


@njit_noalloc
def _motor_torques_rows(t: FloatArray, w: FloatArray, wd: FloatArray, prm: FloatArray, out: FloatArray) -> None:
    """Rows n of Eq. 15: C_m = J·θ̈ + r·T + f_v·θ̇ + C·tanh(θ̇/ω_s)."""
    for n in range(t.shape[0]):
        for i in range(3):
            out[n, i] = _motor_torque(i, t[n, i], w[n, i], wd[n, i], prm)


@njit_noalloc
def motion_torques_rows(
    t: FloatArray, p: FloatArray, v: FloatArray, a: FloatArray, prm: FloatArray, out: FloatArray, w: FloatArray
) -> None:
    """Rows n of Eq. 15 with the motor motion from inverse kinematics of ``p[n], v[n], a[n]``:
    :func:`inverse_kinematics` and :func:`motor_torques` in one compiled call; ``w``: 4 scratch rows."""
    for n in range(p.shape[0]):
        _geometry(p, n, prm, w, 0)
        for i in range(3):
            _, speed, accel = _motor_motion(v, a, n, prm, w, i)
            out[n, i] = _motor_torque(i, t[n, i], speed, accel, prm)


def inverse_dynamics_tensions(p: ArrayLike, acceleration: ArrayLike, params: RobotParams) -> FloatArray:
    """Tensions (N) that give the mass acceleration p̈ at p: V·T = m·(g - p̈) (Eq. 1).

    Raises ``numpy.linalg.LinAlgError`` where V is singular (the mass in the anchors' plane).
    """
    shape, (pts, acc) = _rows(_as_points(p), _as_points(acceleration, "acceleration"))
    tensions = np.empty_like(pts)
    _inverse_dynamics_rows(pts, acc, _packed(params), tensions, np.empty((8, 3)))
    if not _all_finite(tensions):
        raise np.linalg.LinAlgError("Singular matrix: the structure matrix V(p) is singular")
    return tensions.reshape(shape)


def static_tensions(p: ArrayLike, params: RobotParams) -> FloatArray:
    """Tensions (N) that hold the mass at rest at p."""
    return inverse_dynamics_tensions(p, np.zeros(3), params)


def inverse_kinematics(
    p: ArrayLike, velocity: ArrayLike, acceleration: ArrayLike, params: RobotParams
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Motor angles (rad), speeds (rad/s), accelerations (rad/s²) for a mass motion (p, ṗ, p̈).

    θ = (l0 - l)/r, θ̇ = -u·ṗ/r, θ̈ = -(u·p̈ + (|ṗ|² - (u·ṗ)²)/l)/r.
    """
    shape, (pts, vel, acc) = _rows(
        _as_points(p), _as_points(velocity, "velocity"), _as_points(acceleration, "acceleration")
    )
    angles, speeds, accels = (np.empty_like(pts) for _ in range(3))
    _inverse_kinematics_rows(pts, vel, acc, _packed(params), angles, speeds, accels, np.empty((4, 3)))
    return angles.reshape(shape), speeds.reshape(shape), accels.reshape(shape)


def motor_torques(tensions: ArrayLike, speeds: ArrayLike, accelerations: ArrayLike, params: RobotParams) -> FloatArray:
    """Eq. 15: C_m = J·θ̈ + r·T + f_v·θ̇ + C_friction(θ̇) (N·m)."""
    arrays = [np.asarray(x, dtype=float) for x in (tensions, speeds, accelerations)]
    for name, x in zip(("tensions", "speeds", "accelerations"), arrays, strict=True):
        if x.shape[-1:] != (3,):
            raise ValueError(f"{name} must have a last dimension of 3 (one per motor), got shape {x.shape}")
    shape, (t, w, wd) = _rows(*arrays)
    out = np.empty_like(t)
    _motor_torques_rows(t, w, wd, _packed(params), out)
    return out.reshape(shape)


def holding_torques(p: ArrayLike, params: RobotParams) -> FloatArray:
    """Motor torques (N·m) that keep the mass at rest at p (Eq. 15 at zero speed)."""
    zeros = np.zeros(np.shape(p))
    return motor_torques(static_tensions(p, params), zeros, zeros, params)


def motion_torques(
    tensions: ArrayLike, p: ArrayLike, velocity: ArrayLike, acceleration: ArrayLike, params: RobotParams
) -> FloatArray:
    """Eq. 15 (N·m) for tensions (N) and the motor motion of the mass motion (p, ṗ, p̈) (m, m/s, m/s²):
    :func:`motor_torques` of the speeds and accelerations of :func:`inverse_kinematics`."""
    shape, (t, pts, vel, acc) = _rows(
        _as_points(tensions, "tensions"),
        _as_points(p),
        _as_points(velocity, "velocity"),
        _as_points(acceleration, "acceleration"),
    )
    out = np.empty_like(pts)
    motion_torques_rows(t, pts, vel, acc, _packed(params), out, np.empty((4, 3)))
    return out.reshape(shape)


def feedforward(
    p: ArrayLike, velocity: ArrayLike, acceleration: ArrayLike, params: RobotParams
) -> tuple[FloatArray, FloatArray]:
    """Full inverse dynamics of a reference motion (p, ṗ, p̈) (m, m/s, m/s²): the tensions (N) by
    Eq. 1 and the motor torques (N·m) by Eq. 15, in one pass over the poses; the numbers of
    :func:`inverse_dynamics_tensions` and :func:`motion_torques`.

    Raises ``numpy.linalg.LinAlgError`` where V is singular (the mass in the anchors' plane).
    """
    shape, (pts, vel, acc) = _rows(
        _as_points(p), _as_points(velocity, "velocity"), _as_points(acceleration, "acceleration")
    )
    prm = _packed(params)
    w = np.empty((8, 3))
    tensions = np.empty_like(pts)
    _inverse_dynamics_rows(pts, acc, prm, tensions, w)
    if not _all_finite(tensions):
        raise np.linalg.LinAlgError("Singular matrix: the structure matrix V(p) is singular")
    torques = np.empty_like(pts)
    motion_torques_rows(tensions, pts, vel, acc, prm, torques, w)
    return tensions.reshape(shape), torques.reshape(shape)


def feedforward_torques(p: ArrayLike, velocity: ArrayLike, acceleration: ArrayLike, params: RobotParams) -> FloatArray:
    """Full inverse dynamics of a reference motion: tensions by Eq. 1, then torques by Eq. 15."""
    return feedforward(p, velocity, acceleration, params)[1]


def forward_kinematics(angles: ArrayLike, params: RobotParams) -> FloatArray:
    """Mass position (m) from motor angles (rad), the trilateration solution below the anchors.

    Raises ValueError when the cable lengths cannot meet at one point.
    """
    th = np.asarray(angles, dtype=float)
    if th.shape != (3,) or not np.all(np.isfinite(th)):
        raise ValueError(f"angles must be 3 finite motor angles (rad), got {angles!r}")
    out = np.empty(3)
    if not _forward_kinematics(th, pack_params(params), out):
        raise ValueError(f"motor angles {th} give cable lengths that cannot meet at one point")
    return out


def initial_state(p: ArrayLike, params: RobotParams) -> FloatArray:
    """The 12-state of the mass at rest at p, cables taut at the static tensions.

    Elastic cables are pre-stretched by T/k so that the holding torques keep the mass still.
    """
    pos = _as_points(p)
    state = np.zeros(N_STATE)
    state[S_POS] = pos
    lengths, _ = cable_geometry(pos, params)
    free = lengths
    if params.cable_model == "elastic":
        free = lengths - static_tensions(pos, params) / params.cable_stiffness
    state[S_ANGLE] = (params.cable_lengths_at_zero - free) / np.asarray(params.drum_radius)
    return state


def derivative(
    state: ArrayLike, torque: ArrayLike, params: RobotParams, force: ArrayLike = (0.0, 0.0, 0.0)
) -> FloatArray:
    """State derivative of one robot, for ODE solvers such as ``scipy.integrate.solve_ivp``."""
    out = np.empty(N_STATE)
    _derivative_free(
        np.asarray(state, dtype=float),
        np.asarray(torque, dtype=float),
        np.asarray(force, dtype=float),
        pack_params(params),
        out,
    )
    return out


def outputs(
    state: ArrayLike, torque: ArrayLike, params: RobotParams, force: ArrayLike = (0.0, 0.0, 0.0)
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Cable tensions (N) and slack flags at one robot state under motor torques (N·m)."""
    tens = np.empty(3)
    slack = np.empty(3, dtype=np.bool_)
    _outputs(
        np.asarray(state, dtype=float),
        np.asarray(torque, dtype=float),
        np.asarray(force, dtype=float),
        pack_params(params),
        tens,
        slack,
    )
    return tens, slack


def step(
    state: ArrayLike,
    torque: ArrayLike,
    params: RobotParams,
    dt: float | None = None,
    substeps: int = 1,
    force: ArrayLike = (0.0, 0.0, 0.0),
) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
    """One robot, one period: returns (new state, tensions, slack) after ``dt`` (default T_s)."""
    states = np.array(state, dtype=float).reshape(1, N_STATE)
    tens = np.empty((1, 3))
    slack = np.empty((1, 3), dtype=np.bool_)
    step_batch(
        states,
        np.asarray(torque, dtype=float).reshape(1, 3),
        np.asarray(force, dtype=float).reshape(1, 3),
        pack_params(params).reshape(1, N_PARAMS),
        params.control_period if dt is None else dt,
        substeps,
        tens,
        slack,
    )
    return states[0], tens[0], slack[0]


def mechanical_energy(state: ArrayLike, params: RobotParams) -> float:
    """Kinetic energy of mass and drums plus the mass's potential energy (J)."""
    s = np.asarray(state, dtype=float)
    kinetic = 0.5 * params.mass * float(s[S_VEL] @ s[S_VEL])
    kinetic += 0.5 * float(np.asarray(params.motor_inertia) @ (s[S_SPEED] ** 2))
    potential = -params.mass * float(params.gravity_vector @ s[S_POS])
    return kinetic + potential


# =========================================================================================
# The same robot step over a block of robots in SIMD lanes
#
# ``z`` holds one row per quantity and one column (lane) per robot of the block, so that each
# operation of the scalar kernels above runs for all the block's robots in one loop, which the
# compiler turns into packed instructions. Every lane's arithmetic is the scalar kernels'
# operation for operation (numba without fastmath neither reorders nor contracts them), so a
# block gives the bits of step_robot. The LCP runs in lanes for the index sets it meets most
# (no cable, one, all three) and falls back to the scalar _lcp3 per lane for the others. A
# block of robots falling on slack cables skips the LCPs and their matrix: the derivative's
# where no rigid lane has a candidate cable, the cable enforcement's where none is taut;
# their answer is +0.0 in every lane, which is what the lanes would compute.
# =========================================================================================

#: Robots of one block (lanes of ``z``).
BLOCK = 32
Z_X, Z_K1, Z_K2, Z_K3, Z_K4, Z_PROBE = 0, 12, 24, 36, 48, 60  # states and RK4 stages (12 rows each)
Z_LENGTH, Z_UNIT, Z_TAU, Z_TENSION = 72, 75, 84, 87  # l_i, u_i (row Z_UNIT + 3i + a), C_m - friction, T_i
Z_K, Z_B, Z_CARRIED, Z_LOAD, Z_TORQUE = 90, 99, 102, 105, 108  # K (row Z_K + 3i + c), b, carried impulse
Z_ANCHOR, Z_LENGTH0, Z_RADIUS, Z_INV_INERTIA, Z_REFLECTED = 111, 120, 123, 126, 129  # parameters, gathered
Z_INV_MASS, Z_STIFFNESS, Z_DAMPING, Z_CANDIDATE, Z_RIGID, Z_VISCOUS = 132, 133, 134, 135, 136, 137
Z_MASK, Z_SCALAR, Z_BITS = 140, 141, 142  # an LCP's index set and its lanes left to _lcp3; the taut cables (3 rows)
#: Rows of a block's scratch ``z`` (BLOCK_ROWS, BLOCK).
BLOCK_ROWS = 145


@njit_noalloc
def _one_row(rows: NDArray[np.int64], lo: int, nb: int) -> bool:
    """Whether robots ``lo`` to ``lo + nb - 1`` all read the same row of the parameter table."""
    first = rows[lo]
    same = True
    for b in range(1, nb):
        same = same and rows[lo + b] == first
    return same


@njit_noalloc
def _fill_row(z: FloatArray, row: int, nb: int, value: float) -> None:
    """Row ``row`` of the first ``nb`` lanes set to ``value``."""
    r = z[row]
    for b in range(nb):
        r[b] = value


@njit_noalloc
def load_block(
    z: FloatArray,
    states: FloatArray,
    torques: FloatArray,
    forces: FloatArray,
    params: FloatArray,
    rows: NDArray[np.int64],
    lo: int,
    nb: int,
) -> tuple[bool, bool]:
    """Robots ``lo`` to ``lo + nb - 1`` into the lanes of ``z``: state, torque (N·m), load
    (:func:`_specific_load`) and parameters (robot n's are row ``rows[n]`` of ``params``, rows
    of :func:`pack_params`). Returns whether any of them has rigid cables, and whether any has
    Coulomb friction."""
    shared = _one_row(rows, lo, nb)  # then each row of the parameters' lanes is one number
    rigid = False
    coulomb = False
    for b in range(nb):
        n = lo + b
        prm = params[rows[n]]
        for j in range(N_STATE):
            z[Z_X + j, b] = states[n, j]
        load = _specific_load(forces[n], prm)
        for i in range(3):
            z[Z_TORQUE + i, b] = torques[n, i]
            z[Z_LOAD + i, b] = load[i]
        if shared:
            continue
        for i in range(3):
            z[Z_LENGTH0 + i, b] = prm[P_LENGTH0_1 + i]
            z[Z_RADIUS + i, b] = prm[P_RADIUS_1 + i]
            z[Z_INV_INERTIA + i, b] = prm[P_INV_INERTIA_1 + i]
            z[Z_REFLECTED + i, b] = prm[P_REFLECTED_1 + i]
            z[Z_VISCOUS + i, b] = prm[P_VISCOUS_1 + i]
            coulomb = coulomb or prm[P_COULOMB_1 + i] != 0.0
        for k in range(9):
            z[Z_ANCHOR + k, b] = prm[P_ANCHOR_1 + k]
        z[Z_INV_MASS, b] = prm[P_INV_MASS]
        z[Z_STIFFNESS, b] = prm[P_STIFFNESS]
        z[Z_DAMPING, b] = prm[P_DAMPING]
        z[Z_RIGID, b] = 1.0 if prm[P_CABLE_MODEL] < 0.5 else 0.0
        rigid = rigid or prm[P_CABLE_MODEL] < 0.5
    if shared:
        prm = params[rows[lo]]
        for i in range(3):
            _fill_row(z, Z_LENGTH0 + i, nb, prm[P_LENGTH0_1 + i])
            _fill_row(z, Z_RADIUS + i, nb, prm[P_RADIUS_1 + i])
            _fill_row(z, Z_INV_INERTIA + i, nb, prm[P_INV_INERTIA_1 + i])
            _fill_row(z, Z_REFLECTED + i, nb, prm[P_REFLECTED_1 + i])
            _fill_row(z, Z_VISCOUS + i, nb, prm[P_VISCOUS_1 + i])
            coulomb = coulomb or prm[P_COULOMB_1 + i] != 0.0
        for k in range(9):
            _fill_row(z, Z_ANCHOR + k, nb, prm[P_ANCHOR_1 + k])
        _fill_row(z, Z_INV_MASS, nb, prm[P_INV_MASS])
        _fill_row(z, Z_STIFFNESS, nb, prm[P_STIFFNESS])
        _fill_row(z, Z_DAMPING, nb, prm[P_DAMPING])
        rigid = prm[P_CABLE_MODEL] < 0.5
        _fill_row(z, Z_RIGID, nb, 1.0 if rigid else 0.0)
    return rigid, coulomb


@njit_noalloc
def _copy_row(z: FloatArray, source: int, target: int, nb: int) -> None:
    """Row ``source`` of the lanes into row ``target``."""
    src, dst = z[source], z[target]
    for b in range(nb):
        dst[b] = src[b]


@njit_noalloc
def _geometry_block(z: FloatArray, xr: int, nb: int) -> None:
    """:func:`_geometry` of every lane at the positions of rows ``xr .. xr + 2``."""
    px, py, pz = z[xr], z[xr + 1], z[xr + 2]
    for i in range(3):
        ax, ay, az = z[Z_ANCHOR + 3 * i], z[Z_ANCHOR + 3 * i + 1], z[Z_ANCHOR + 3 * i + 2]
        length, ux, uy, uz = z[Z_LENGTH + i], z[Z_UNIT + 3 * i], z[Z_UNIT + 3 * i + 1], z[Z_UNIT + 3 * i + 2]
        for b in range(nb):
            dx = px[b] - ax[b]
            dy = py[b] - ay[b]
            dz = pz[b] - az[b]
            li = math.sqrt(dx * dx + dy * dy + dz * dz)
            length[b] = li
            inv = 1.0 / li
            ux[b] = dx * inv
            uy[b] = dy * inv
            uz[b] = dz * inv


@njit_noalloc
def _candidates_block(z: FloatArray, nb: int) -> None:
    """:func:`_candidate_mask` of every lane at state ``Z_X`` (its geometry in ``z``), into row
    ``Z_CANDIDATE`` (the bits as a float)."""
    mask, rigid = z[Z_CANDIDATE], z[Z_RIGID]
    vx, vy, vz = z[Z_X + 3], z[Z_X + 4], z[Z_X + 5]
    for b in range(nb):
        mask[b] = 0.0 if rigid[b] != 0.0 else float(ALL_CABLES)
    for i in range(3):
        bit = float(1 << i)
        r, l0, angle, speed, length = z[Z_RADIUS + i], z[Z_LENGTH0 + i], z[Z_X + 6 + i], z[Z_X + 9 + i], z[Z_LENGTH + i]
        ux, uy, uz = z[Z_UNIT + 3 * i], z[Z_UNIT + 3 * i + 1], z[Z_UNIT + 3 * i + 2]
        for b in range(nb):
            gap = l0[b] - r[b] * angle[b] - length[b]
            uv = ux[b] * vx[b] + uy[b] * vy[b] + uz[b] * vz[b]
            rate = -r[b] * speed[b] - uv
            taut = gap <= TAUT_TOLERANCE and rate <= SEPARATION_TOLERANCE and rigid[b] != 0.0
            mask[b] += bit if taut else 0.0


@njit_noalloc
def _matrix_block(z: FloatArray, nb: int) -> None:
    """The LCP's matrix K (rows ``Z_K``) of every lane from its unit vectors: u_i·u_c/m + r_i²/J_i on the diagonal."""
    inv_mass = z[Z_INV_MASS]
    for i in range(3):
        ui = Z_UNIT + 3 * i
        for c in range(i, 3):
            uc = Z_UNIT + 3 * c
            a0, a1, a2, c0, c1, c2 = z[ui], z[ui + 1], z[ui + 2], z[uc], z[uc + 1], z[uc + 2]
            k = z[Z_K + 3 * i + c]
            for b in range(nb):
                k[b] = (a0[b] * c0[b] + a1[b] * c1[b] + a2[b] * c2[b]) * inv_mass[b]
        kd, refl = z[Z_K + 4 * i], z[Z_REFLECTED + i]
        for b in range(nb):
            kd[b] += refl[b]
        for c in range(i):  # symmetric, as in _derivative_rows
            _copy_row(z, Z_K + 3 * c + i, Z_K + 3 * i + c, nb)


@njit_noalloc
def _lcp_lane(z: FloatArray, b: int, mask: int, w: FloatArray, out: int) -> None:
    """:func:`_lcp3` of lane b (K from rows ``Z_K``, b from ``Z_B``) in the scalar scratch ``w``;
    the solution into rows ``out .. out + 2`` of the lane."""
    for i in range(3):
        for c in range(3):
            w[i, c] = z[Z_K + 3 * i + c, b]
        w[3, i] = z[Z_B + i, b]
    _lcp3(w, 0, mask, w, LCP_ROWS)
    for i in range(3):
        z[out + i, b] = w[LCP_ROWS, i]


@njit_noalloc
def _solve3(
    k00: float,
    k01: float,
    k02: float,
    k10: float,
    k11: float,
    k12: float,
    k20: float,
    k21: float,
    k22: float,
    r0: float,
    r1: float,
    r2: float,
) -> tuple[float, float, float]:
    """:func:`_solve_small` of the 3×3 system K·y = r, written for one SIMD lane: its pivot
    choices made as selections (the same comparisons, the same rows combined in the same
    order), so a loop over lanes calling it vectorizes and gives _solve_small's bits."""
    # column 0: the row of the largest |K_i0| (the first of equals) to the top
    p1 = abs(k10) > abs(k00)
    p2 = abs(k20) > (abs(k10) if p1 else abs(k00))
    a00 = k20 if p2 else (k10 if p1 else k00)
    a01 = k21 if p2 else (k11 if p1 else k01)
    a02 = k22 if p2 else (k12 if p1 else k02)
    s0 = r2 if p2 else (r1 if p1 else r0)
    a10 = k00 if p1 and not p2 else k10
    a11 = k01 if p1 and not p2 else k11
    a12 = k02 if p1 and not p2 else k12
    s1 = r0 if p1 and not p2 else r1
    a20 = k00 if p2 else k20
    a21 = k01 if p2 else k21
    a22 = k02 if p2 else k22
    s2 = r0 if p2 else r2
    f = a10 / a00
    a11 -= f * a01
    a12 -= f * a02
    s1 -= f * s0
    f = a20 / a00
    a21 -= f * a01
    a22 -= f * a02
    s2 -= f * s0
    # column 1: rows 1 and 2 swapped if |a21| > |a11|
    q = abs(a21) > abs(a11)
    c11, c12, t1 = (a21, a22, s2) if q else (a11, a12, s1)
    c21, c22, t2 = (a11, a12, s1) if q else (a21, a22, s2)
    f = c21 / c11
    c22 -= f * c12
    t2 -= f * t1
    x2 = t2 / c22
    x1 = (t1 - c12 * x2) / c11
    x0 = (s0 - a01 * x1 - a02 * x2) / a00
    return x0, x1, x2


@njit_noalloc
def _lcp_block(z: FloatArray, nb: int, masks: int, out: int, w: FloatArray) -> None:
    """:func:`_lcp3` of every lane (K from rows ``Z_K``, b from ``Z_B``, the index set of row
    ``masks`` as a float), the solution into rows ``out .. out + 2`` (garbage in lanes of
    elastic cables, left to the caller). The index sets the LCP meets most (none, one cable,
    all three) are solved in lanes with _lcp3's operations; a lane whose answer is not that (all
    three with a tension < 0, or two cables) is solved by _lcp3 itself.

    None: y = 0. One cable i: _lcp3 takes y_i = b_i/K_ii if it is not negative, else (with y = 0
    satisfying the complementarity or not) y = 0. All three: :func:`_solve3` (_solve_small's
    elimination with partial pivoting), taken if no y_i < 0 (as _lcp3, which accepts NaN)."""
    rows = (z[out], z[out + 1], z[out + 2])
    mask, scalar = z[masks], z[Z_SCALAR]
    k00, k01, k02, k10, k11, k12 = z[Z_K], z[Z_K + 1], z[Z_K + 2], z[Z_K + 3], z[Z_K + 4], z[Z_K + 5]
    k20, k21, k22, r0, r1, r2 = z[Z_K + 6], z[Z_K + 7], z[Z_K + 8], z[Z_B], z[Z_B + 1], z[Z_B + 2]
    y0, y1, y2 = rows
    for b in range(nb):
        m = mask[b]
        x0, x1, x2 = _solve3(
            k00[b], k01[b], k02[b], k10[b], k11[b], k12[b], k20[b], k21[b], k22[b], r0[b], r1[b], r2[b]
        )
        # one cable: its own row
        one = m == 1.0 or m == 2.0 or m == 4.0
        num = r0[b] if m == 1.0 else (r1[b] if m == 2.0 else r2[b])
        den = k00[b] if m == 1.0 else (k11[b] if m == 2.0 else k22[b])
        single = num / den
        single = 0.0 if single < 0.0 else single
        full = m == 7.0
        y0[b] = x0 if full else (single if m == 1.0 else 0.0)
        y1[b] = x1 if full else (single if m == 2.0 else 0.0)
        y2[b] = x2 if full else (single if m == 4.0 else 0.0)
        solved = (full and not (x0 < 0.0 or x1 < 0.0 or x2 < 0.0)) or one or m == 0.0
        scalar[b] = 0.0 if solved else 1.0
    rigid = z[Z_RIGID]
    for b in range(nb):
        if scalar[b] != 0.0 and rigid[b] != 0.0:
            _lcp_lane(z, b, int(mask[b]), w, out)


@njit_noalloc
def _any_rigid_cable(z: FloatArray, nb: int, masks: int) -> bool:
    """Whether some rigid lane has a cable in its index set of row ``masks`` (the candidates of
    ``Z_CANDIDATE``, whose elastic lanes hold all three; the taut cables of ``Z_MASK``)."""
    mask, rigid = z[masks], z[Z_RIGID]
    found = False
    for b in range(nb):
        found = found or (rigid[b] != 0.0 and mask[b] != 0.0)
    return found


@njit_noalloc
def _derivative_block(
    z: FloatArray,
    xr: int,
    dr: int,
    nb: int,
    rigid: bool,
    coulomb: bool,
    params: FloatArray,
    rows: NDArray[np.int64],
    lo: int,
    w: FloatArray,
    geometry: bool,
    matrix: bool = False,
) -> None:
    """:func:`_derivative_rows` of every lane: the derivative of state rows ``xr`` into rows
    ``dr`` with the candidates of row ``Z_CANDIDATE``, the tensions left in rows ``Z_TENSION``.
    ``rigid``: some lane has rigid cables; ``params``/``rows``/``lo``: the lanes' parameters (friction; lane b's
    are ``params[rows[lo + b]]``).
    ``geometry``: the geometry of the position is in ``z`` already; ``matrix``: and the LCP's
    matrix K of it too (the cable enforcement's, at the same position: the same numbers); K
    and the LCP are computed only if some rigid lane has a candidate cable."""
    if not geometry:
        _geometry_block(z, xr, nb)
    for i in range(3):  # C_m - friction (_friction: viscous in lanes, then the Coulomb lanes' own)
        tau, torque, speed, viscous = z[Z_TAU + i], z[Z_TORQUE + i], z[xr + 9 + i], z[Z_VISCOUS + i]
        for b in range(nb):
            tau[b] = torque[b] - viscous[b] * speed[b]
    if coulomb:
        for b in range(nb):
            for i in range(3):
                z[Z_TAU + i, b] = z[Z_TORQUE + i, b] - _friction(i, z[xr + 9 + i, b], params[rows[lo + b]])
    vx, vy, vz = z[xr + 3], z[xr + 4], z[xr + 5]
    gx, gy, gz = z[Z_LOAD], z[Z_LOAD + 1], z[Z_LOAD + 2]
    if rigid and _any_rigid_cable(z, nb, Z_CANDIDATE):
        for i in range(3):
            ux, uy, uz = z[Z_UNIT + 3 * i], z[Z_UNIT + 3 * i + 1], z[Z_UNIT + 3 * i + 2]
            length, r, tau, rhs = z[Z_LENGTH + i], z[Z_RADIUS + i], z[Z_TAU + i], z[Z_B + i]
            inv_j = z[Z_INV_INERTIA + i]
            for b in range(nb):
                v2 = vx[b] * vx[b] + vy[b] * vy[b] + vz[b] * vz[b]
                uv = ux[b] * vx[b] + uy[b] * vy[b] + uz[b] * vz[b]
                ug = ux[b] * gx[b] + uy[b] * gy[b] + uz[b] * gz[b]
                centripetal = (v2 - uv * uv) / length[b]
                rhs[b] = r[b] * tau[b] * inv_j[b] + ug + centripetal
        if not matrix:
            _matrix_block(z, nb)
        _lcp_block(z, nb, Z_CANDIDATE, Z_TENSION, w)
    elif rigid:  # no rigid lane has a candidate: the LCP's y = 0 in every lane (_lcp_block's for the empty set)
        for i in range(3):
            _fill_row(z, Z_TENSION + i, nb, 0.0)
    for b in range(nb):
        if z[Z_RIGID, b] != 0.0:
            continue
        for i in range(3):  # elastic cables
            r = z[Z_RADIUS + i, b]
            u = Z_UNIT + 3 * i
            stretch = z[Z_LENGTH + i, b] - (z[Z_LENGTH0 + i, b] - r * z[xr + 6 + i, b])
            rate = z[u, b] * vx[b] + z[u + 1, b] * vy[b] + z[u + 2, b] * vz[b] + r * z[xr + 9 + i, b]
            t = z[Z_STIFFNESS, b] * stretch + z[Z_DAMPING, b] * rate if stretch > 0.0 else 0.0
            z[Z_TENSION + i, b] = t if t > 0.0 else 0.0
    # Eq. 1: m·p̈ = m·g - Σ T_i·u_i (+ external force)
    inv_mass = z[Z_INV_MASS]
    t0, t1, t2 = z[Z_TENSION], z[Z_TENSION + 1], z[Z_TENSION + 2]
    for a in range(3):
        _copy_row(z, xr + 3 + a, dr + a, nb)
        g, d = z[Z_LOAD + a], z[dr + 3 + a]
        u0, u1, u2 = z[Z_UNIT + a], z[Z_UNIT + 3 + a], z[Z_UNIT + 6 + a]
        for b in range(nb):
            acc = g[b]
            acc -= t0[b] * u0[b] * inv_mass[b]
            acc -= t1[b] * u1[b] * inv_mass[b]
            acc -= t2[b] * u2[b] * inv_mass[b]
            d[b] = acc
    # Eq. 15 as the plant: J·θ̈ = C_m - f_v·θ̇ - C_friction - r·T
    for i in range(3):
        _copy_row(z, xr + 9 + i, dr + 6 + i, nb)
        d, tau, r, t, inv_j = z[dr + 9 + i], z[Z_TAU + i], z[Z_RADIUS + i], z[Z_TENSION + i], z[Z_INV_INERTIA + i]
        for b in range(nb):
            d[b] = (tau[b] - r[b] * t[b]) * inv_j[b]


@njit_noalloc
def _enforce_block(z: FloatArray, nb: int, w: FloatArray) -> bool:
    """:func:`_enforce_cables` of the rigid lanes at state ``Z_X`` (the geometry of every lane's
    position is left in ``z``), lane by lane with its operations: the taut tests as 0/1 rows
    (``Z_BITS``), what it skips (the cables not constrained, a zero impulse) as selections, the
    LCP in lanes (:func:`_lcp_block`). Returns whether it left the LCP's matrix K of the
    position in ``z``: only a block with a taut cable needs it (with none, nothing moves). A
    candidate cable of the derivative that follows at this position is a taut one, so that
    derivative never needs K when this one skipped it; the flag keeps that from being assumed."""
    _geometry_block(z, Z_X, nb)
    rigid, mask, inv_mass = z[Z_RIGID], z[Z_MASK], z[Z_INV_MASS]
    vx, vy, vz = z[Z_X + 3], z[Z_X + 4], z[Z_X + 5]
    for b in range(nb):
        mask[b] = 0.0
    for i in range(3):
        bit = float(1 << i)
        taut, angle, speed, rhs = z[Z_BITS + i], z[Z_X + 6 + i], z[Z_X + 9 + i], z[Z_B + i]
        length, l0, r = z[Z_LENGTH + i], z[Z_LENGTH0 + i], z[Z_RADIUS + i]
        ux, uy, uz = z[Z_UNIT + 3 * i], z[Z_UNIT + 3 * i + 1], z[Z_UNIT + 3 * i + 2]
        for b in range(nb):
            on = rigid[b] != 0.0 and l0[b] - r[b] * angle[b] - length[b] <= TAUT_TOLERANCE
            closed = (l0[b] - length[b]) / r[b]
            angle[b] = closed if on else angle[b]
            taut[b] = 1.0 if on else 0.0
            mask[b] += bit if on else 0.0
            uv = ux[b] * vx[b] + uy[b] * vy[b] + uz[b] * vz[b]
            rate = -r[b] * speed[b] - uv  # d(gap)/dt
            rhs[b] = -rate
    if not _any_rigid_cable(z, nb, Z_MASK):  # no impulse in any lane: the velocities stay as they are
        return False
    _matrix_block(z, nb)
    # LCP in Q: v = K·(Q - carried) + rate >= 0, Q >= 0, Q·v = 0
    for i in range(3):
        rhs = z[Z_B + i]
        for c in range(3):
            k, carried, taut = z[Z_K + 3 * i + c], z[Z_CARRIED + c], z[Z_BITS + c]
            for b in range(nb):
                added = rhs[b] + k[b] * carried[b]
                rhs[b] = added if taut[b] != 0.0 else rhs[b]
    _lcp_block(z, nb, Z_MASK, Z_PROBE, w)  # the total impulse Q (the probe rows are free now)
    for i in range(3):
        total, carried, taut = z[Z_PROBE + i], z[Z_CARRIED + i], z[Z_BITS + i]
        speed, r, inv_j = z[Z_X + 9 + i], z[Z_RADIUS + i], z[Z_INV_INERTIA + i]
        ux, uy, uz = z[Z_UNIT + 3 * i], z[Z_UNIT + 3 * i + 1], z[Z_UNIT + 3 * i + 2]
        for b in range(nb):
            impulse = total[b] - carried[b] if taut[b] != 0.0 else 0.0
            moved = impulse != 0.0
            nx = vx[b] - impulse * ux[b] * inv_mass[b]
            ny = vy[b] - impulse * uy[b] * inv_mass[b]
            nz = vz[b] - impulse * uz[b] * inv_mass[b]
            ns = speed[b] - r[b] * impulse * inv_j[b]
            vx[b] = nx if moved else vx[b]
            vy[b] = ny if moved else vy[b]
            vz[b] = nz if moved else vz[b]
            speed[b] = ns if moved else speed[b]
    return True


#: Rows of the frame of the anchors (P_FRAME's 12 entries) in a block of :func:`encoder_pose_block`.
Z_FRAME = Z_K1


@njit_noalloc
def encoder_pose_block(
    z: FloatArray,
    angles: FloatArray,
    speeds: FloatArray,
    params: FloatArray,
    rows: NDArray[np.int64],
    lo: int,
    nb: int,
    pos: FloatArray,
    vel: FloatArray,
) -> None:
    """:func:`encoder_pose` of robots ``lo`` to ``lo + nb - 1`` in the lanes of ``z`` (any
    contents; overwritten), with its operations lane by lane (the trilateration's choices as
    selections, the velocity's system by :func:`_solve3`): the same bits. Robot n's parameters
    are row ``rows[n]`` of ``params``."""
    shared = _one_row(rows, lo, nb)  # then each row of the parameters' lanes is one number
    for b in range(nb):
        n = lo + b
        for i in range(3):
            z[Z_X + 6 + i, b] = angles[n, i]
            z[Z_X + 9 + i, b] = speeds[n, i]
        if shared:
            continue
        prm = params[rows[n]]
        for i in range(3):
            z[Z_LENGTH0 + i, b] = prm[P_LENGTH0_1 + i]
            z[Z_RADIUS + i, b] = prm[P_RADIUS_1 + i]
        for k in range(9):
            z[Z_ANCHOR + k, b] = prm[P_ANCHOR_1 + k]
        for k in range(12):
            z[Z_FRAME + k, b] = prm[P_FRAME + k]
    if shared:
        prm = params[rows[lo]]
        for i in range(3):
            _fill_row(z, Z_LENGTH0 + i, nb, prm[P_LENGTH0_1 + i])
            _fill_row(z, Z_RADIUS + i, nb, prm[P_RADIUS_1 + i])
        for k in range(9):
            _fill_row(z, Z_ANCHOR + k, nb, prm[P_ANCHOR_1 + k])
        for k in range(12):
            _fill_row(z, Z_FRAME + k, nb, prm[P_FRAME + k])
    # _forward_kinematics
    f = Z_FRAME
    ex0, ex1, ex2, ey0, ey1, ey2 = z[f], z[f + 1], z[f + 2], z[f + 3], z[f + 4], z[f + 5]
    ez0, ez1, ez2, dd, ii, jj = z[f + 6], z[f + 7], z[f + 8], z[f + 9], z[f + 10], z[f + 11]
    a0, a1, a2 = z[Z_ANCHOR], z[Z_ANCHOR + 1], z[Z_ANCHOR + 2]
    px, py, pz = z[Z_X], z[Z_X + 1], z[Z_X + 2]
    for b in range(nb):
        l0 = z[Z_LENGTH0, b] - z[Z_RADIUS, b] * z[Z_X + 6, b]
        l1 = z[Z_LENGTH0 + 1, b] - z[Z_RADIUS + 1, b] * z[Z_X + 7, b]
        l2 = z[Z_LENGTH0 + 2, b] - z[Z_RADIUS + 2, b] * z[Z_X + 8, b]
        d, i_, j_ = dd[b], ii[b], jj[b]
        x = (l0**2 - l1**2 + d * d) / (2.0 * d)
        y = (l0**2 - l2**2 + i_ * i_ + j_ * j_) / (2.0 * j_) - (i_ / j_) * x
        z2 = l0**2 - x * x - y * y
        root = math.sqrt(z2)
        zz = root if z2 >= 0.0 else 0.0
        sz = (-1.0 if ez2[b] > 0.0 else 1.0) * zz  # pick the solution below the anchors' plane
        px[b] = a0[b] + x * ex0[b] + y * ey0[b] + sz * ez0[b]
        py[b] = a1[b] + x * ex1[b] + y * ey1[b] + sz * ez1[b]
        pz[b] = a2[b] + x * ex2[b] + y * ey2[b] + sz * ez2[b]
    # _encoder_velocity: V^T·ṗ = l̇ = -r·θ̇, the rows of V^T the unit vectors u_i
    _geometry_block(z, Z_X, nb)
    u = Z_UNIT
    vx, vy, vz = z[Z_X + 3], z[Z_X + 4], z[Z_X + 5]
    for b in range(nb):
        v0, v1, v2 = _solve3(
            z[u, b], z[u + 1, b], z[u + 2, b], z[u + 3, b], z[u + 4, b], z[u + 5, b], z[u + 6, b], z[u + 7, b],
            z[u + 8, b], -z[Z_RADIUS, b] * z[Z_X + 9, b], -z[Z_RADIUS + 1, b] * z[Z_X + 10, b],
            -z[Z_RADIUS + 2, b] * z[Z_X + 11, b],
        )  # fmt: skip
        vx[b], vy[b], vz[b] = v0, v1, v2
    for b in range(nb):
        for a in range(3):
            pos[lo + b, a] = z[Z_X + a, b]
            vel[lo + b, a] = z[Z_X + 3 + a, b]


@njit_noalloc
def _add_stage(z: FloatArray, nb: int, row: int, k: int, scale: float) -> None:
    """Row ``row`` of the state (the probe) is x + scale·k, lane by lane."""
    for j in range(N_STATE):
        x, d, p = z[Z_X + j], z[k + j], z[Z_PROBE + j]
        for b in range(nb):
            p[b] = x[b] + scale * d[b]


@njit_noalloc
def _carry(z: FloatArray, nb: int, weight: float, first: bool) -> None:
    """The carried impulse plus ``weight``·T (or ``weight``·T alone when ``first``), lane by lane."""
    for i in range(3):
        c, t = z[Z_CARRIED + i], z[Z_TENSION + i]
        for b in range(nb):
            c[b] = weight * t[b] if first else c[b] + weight * t[b]


@njit_noalloc
def step_block(
    z: FloatArray,
    nb: int,
    rigid: bool,
    coulomb: bool,
    dt: float,
    substeps: int,
    params: FloatArray,
    rows: NDArray[np.int64],
    lo: int,
    w: FloatArray,
    known: bool,
) -> None:
    """:func:`step_robot` for the ``nb`` lanes of ``z`` (loaded by :func:`load_block`), in place;
    the tensions (N) at the end are left in rows ``Z_TENSION``, with the derivative there in
    ``Z_K1`` and the candidates in ``Z_CANDIDATE``. ``known``: they are there already from the
    call before for the same lanes, torques and loads (step_robot's ``known``, for each lane).
    ``params``/``rows``: the lanes' parameters, as for :func:`load_block`; ``w`` is a scalar
    (WORK_ROWS, 3) scratch for the LCPs."""
    h = dt / substeps
    matrix = False  # the LCP's matrix K of the state's position is in z (the cable enforcement's)
    for k in range(substeps):
        if not (known and k == 0):
            if k == 0:  # later sub-steps: the cable enforcement left the geometry
                _geometry_block(z, Z_X, nb)
            _candidates_block(z, nb)
            _derivative_block(z, Z_X, Z_K1, nb, rigid, coulomb, params, rows, lo, w, True, matrix)
        _carry(z, nb, h / 6.0, True)
        _add_stage(z, nb, Z_PROBE, Z_K1, 0.5 * h)
        _derivative_block(z, Z_PROBE, Z_K2, nb, rigid, coulomb, params, rows, lo, w, False)
        _carry(z, nb, h / 3.0, False)
        _add_stage(z, nb, Z_PROBE, Z_K2, 0.5 * h)
        _derivative_block(z, Z_PROBE, Z_K3, nb, rigid, coulomb, params, rows, lo, w, False)
        _carry(z, nb, h / 3.0, False)
        _add_stage(z, nb, Z_PROBE, Z_K3, h)
        _derivative_block(z, Z_PROBE, Z_K4, nb, rigid, coulomb, params, rows, lo, w, False)
        _carry(z, nb, h / 6.0, False)
        weight = h / 6.0
        for j in range(N_STATE):
            x, k1, k2, k3, k4 = z[Z_X + j], z[Z_K1 + j], z[Z_K2 + j], z[Z_K3 + j], z[Z_K4 + j]
            for b in range(nb):
                x[b] += weight * (k1[b] + 2.0 * k2[b] + 2.0 * k3[b] + k4[b])
        if rigid:
            matrix = _enforce_block(z, nb, w)
        else:
            _geometry_block(z, Z_X, nb)
    _candidates_block(z, nb)
    _derivative_block(z, Z_X, Z_K1, nb, rigid, coulomb, params, rows, lo, w, True, matrix)
