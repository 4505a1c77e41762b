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
(pure Python otherwise: the same code, slower). The batch kernel :func:`step_batch` is what both
the single and the vector environment call.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cspr_gym.params import RobotParams

F = TypeVar("F", bound=Callable[..., Any])

try:  # numba is a dependency; the fallback keeps the package importable without it.
    from numba import njit as _njit

    HAVE_NUMBA = True

    def njit(fn: F) -> F:
        """Compile with numba (cached), or return the function unchanged without numba."""
        return _njit(cache=True, fastmath=False)(fn)  # type: ignore[return-value]

except ImportError:  # pragma: no cover - exercised only without numba
    HAVE_NUMBA = False

    def njit(fn: F) -> F:
        """Compile with numba (cached), or return the function unchanged without numba."""
        return fn


FloatArray = NDArray[np.float64]

# --- packed parameter layout -------------------------------------------------------------
P_MASS = 0
P_GRAVITY = slice(1, 4)
P_ANCHORS = slice(4, 13)
P_INERTIA = slice(13, 16)
P_VISCOUS = slice(16, 19)
P_COULOMB = slice(19, 22)
P_COULOMB_SCALE = 22
P_RADIUS = slice(23, 26)
P_LENGTH0 = slice(26, 29)
P_CABLE_MODEL = 29
P_STIFFNESS = 30
P_DAMPING = 31
N_PARAMS = 32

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
    return out


# =========================================================================================
# Compiled kernels (scalar loops: numba compiles them, Python can also run them)
# =========================================================================================


@njit
def _geometry(p: FloatArray, prm: FloatArray, lengths: FloatArray, units: FloatArray) -> None:
    """Cable lengths l_i and unit vectors u_i (rows of ``units``), anchor → mass."""
    for i in range(3):
        dx = p[0] - prm[4 + 3 * i]
        dy = p[1] - prm[5 + 3 * i]
        dz = p[2] - prm[6 + 3 * i]
        li = math.sqrt(dx * dx + dy * dy + dz * dz)
        lengths[i] = li
        units[i, 0] = dx / li
        units[i, 1] = dy / li
        units[i, 2] = dz / li


@njit
def _friction(i: int, speed: float, prm: FloatArray) -> float:
    """Friction torque of motor i: f_v·θ̇ + C·tanh(θ̇/ω_s) (N·m)."""
    return prm[16 + i] * speed + prm[19 + i] * math.tanh(speed / prm[22])


@njit
def _solve_small(a: FloatArray, b: FloatArray, n: int, x: FloatArray) -> None:
    """Solve the n×n (n <= 3) system a·x = b by Gaussian elimination with partial pivoting."""
    m = a[:n, :n].copy()
    rhs = b[:n].copy()
    for col in range(n):
        piv = col
        for r in range(col + 1, n):
            if abs(m[r, col]) > abs(m[piv, col]):
                piv = r
        if piv != col:
            for c in range(n):
                tmp = m[col, c]
                m[col, c] = m[piv, c]
                m[piv, c] = tmp
            tmp = rhs[col]
            rhs[col] = rhs[piv]
            rhs[piv] = tmp
        for r in range(col + 1, n):
            f = m[r, col] / m[col, col]
            for c in range(col, n):
                m[r, c] -= f * m[col, c]
            rhs[r] -= f * rhs[col]
    for r in range(n - 1, -1, -1):
        s = rhs[r]
        for c in range(r + 1, n):
            s -= m[r, c] * x[c]
        x[r] = s / m[r, r]


@njit
def _lcp3(k: FloatArray, b: FloatArray, candidate: NDArray[np.bool_], x: FloatArray) -> None:
    """Solve the LCP  x >= 0, w = k·x - b >= 0, x·w = 0  over the candidate indices.

    Non-candidates get x = 0. ``k`` is symmetric positive definite, so the solution is unique;
    subsets are tried from the largest, and the first that satisfies every condition is taken.
    """
    best_mask = -1
    sub_k = np.empty((3, 3))
    sub_b = np.empty(3)
    sub_x = np.empty(3)
    idx = np.empty(3, dtype=np.int64)
    cand_mask = 0
    for i in range(3):
        if candidate[i]:
            cand_mask |= 1 << i
    # Masks ordered by decreasing popcount: full candidate set first (the common, all-taut case).
    for pc in range(3, -1, -1):
        for mask in range(8):
            if (mask & cand_mask) != mask:
                continue
            cnt = (mask & 1) + ((mask >> 1) & 1) + ((mask >> 2) & 1)
            if cnt != pc:
                continue
            n = 0
            for i in range(3):
                if mask & (1 << i):
                    idx[n] = i
                    n += 1
            for a in range(n):
                sub_b[a] = b[idx[a]]
                for c in range(n):
                    sub_k[a, c] = k[idx[a], idx[c]]
            if n > 0:
                _solve_small(sub_k, sub_b, n, sub_x)
            ok = True
            for a in range(n):
                if sub_x[a] < 0.0:
                    ok = False
            if not ok:
                continue
            for i in range(3):
                x[i] = 0.0
            for a in range(n):
                x[idx[a]] = sub_x[a]
            for i in range(3):
                if candidate[i] and not (mask & (1 << i)):
                    w = -b[i]
                    for c in range(3):
                        w += k[i, c] * x[c]
                    if w < -1e-9 * (1.0 + abs(b[i])):
                        ok = False
            if ok:
                best_mask = mask
                break
        if best_mask >= 0:
            break
    if best_mask < 0:  # numerically degenerate: no cable pulls
        for i in range(3):
            x[i] = 0.0


@njit
def _gaps(state: FloatArray, prm: FloatArray, lengths: FloatArray, gap: FloatArray) -> None:
    """Slack length of each cable, gap_i = (l_i0 - r_i·θ_i) - l_i (m); < 0 means stretched."""
    for i in range(3):
        gap[i] = prm[26 + i] - prm[23 + i] * state[6 + i] - lengths[i]


@njit
def _taut_candidates(state: FloatArray, prm: FloatArray, candidate: NDArray[np.bool_]) -> None:
    """Rigid cables that are taut and not separating: those the LCP may put tension on."""
    lengths = np.empty(3)
    units = np.empty((3, 3))
    gap = np.empty(3)
    _geometry(state[0:3], prm, lengths, units)
    _gaps(state, prm, lengths, gap)
    for i in range(3):
        rate = -prm[23 + i] * state[9 + i] - (units[i, 0] * state[3] + units[i, 1] * state[4] + units[i, 2] * state[5])
        candidate[i] = gap[i] <= TAUT_TOLERANCE and rate <= SEPARATION_TOLERANCE


@njit
def _derivative(
    state: FloatArray,
    torque: FloatArray,
    force: FloatArray,
    prm: FloatArray,
    candidate: NDArray[np.bool_],
    deriv: FloatArray,
    tensions: FloatArray,
) -> None:
    """State derivative and cable tensions for motor torques ``torque`` (N·m) and an external
    force ``force`` on the mass (N)."""
    lengths = np.empty(3)
    units = np.empty((3, 3))
    _geometry(state[0:3], prm, lengths, units)
    mass = prm[0]
    gx = prm[1] + force[0] / mass  # gravity plus external force per unit mass
    gy = prm[2] + force[1] / mass
    gz = prm[3] + force[2] / mass
    vx, vy, vz = state[3], state[4], state[5]
    tau = np.empty(3)  # net motor torque before the cable: C_m - friction
    for i in range(3):
        tau[i] = torque[i] - _friction(i, state[9 + i], prm)
    if prm[29] > 0.5:  # elastic cables
        for i in range(3):
            r = prm[23 + i]
            stretch = lengths[i] - (prm[26 + i] - r * state[6 + i])
            rate = units[i, 0] * vx + units[i, 1] * vy + units[i, 2] * vz + r * state[9 + i]
            t = prm[30] * stretch + prm[31] * rate if stretch > 0.0 else 0.0
            tensions[i] = t if t > 0.0 else 0.0
    else:  # rigid cables: K·T = b over the taut set (see module docstring)
        k = np.empty((3, 3))
        b = np.empty(3)
        v2 = vx * vx + vy * vy + vz * vz
        for i in range(3):
            r = prm[23 + i]
            j_m = prm[13 + i]
            uv = units[i, 0] * vx + units[i, 1] * vy + units[i, 2] * vz
            ug = units[i, 0] * gx + units[i, 1] * gy + units[i, 2] * gz
            centripetal = (v2 - uv * uv) / lengths[i]  # l̈ = u·p̈ + (|ṗ|² - (u·ṗ)²)/l
            b[i] = r * tau[i] / j_m + ug + centripetal
            for c in range(3):
                dot = units[i, 0] * units[c, 0] + units[i, 1] * units[c, 1] + units[i, 2] * units[c, 2]
                k[i, c] = dot / mass
            k[i, i] += r * r / j_m
        _lcp3(k, b, candidate, tensions)
    # Eq. 1: m·p̈ = m·g - Σ T_i·u_i (+ external force)
    for a in range(3):
        deriv[a] = state[3 + a]
        acc = prm[1 + a] + force[a] / mass
        for i in range(3):
            acc -= tensions[i] * units[i, a] / mass
        deriv[3 + a] = acc
    # Eq. 15 as the plant: J·θ̈ = C_m - f_v·θ̇ - C_friction - r·T
    for i in range(3):
        deriv[6 + i] = state[9 + i]
        deriv[9 + i] = (tau[i] - prm[23 + i] * tensions[i]) / prm[13 + i]


@njit
def _enforce_cables(state: FloatArray, prm: FloatArray) -> None:
    """Rigid cables after a step: close the gap of taut cables and apply re-tautening impulses.

    A cable whose slack length is (numerically) zero or negative is put exactly at its free
    length by correcting the motor angle; then an inelastic impulse P >= 0 (an LCP with the same
    matrix as the tensions) removes any closing speed, conserving momentum of mass and drums.
    """
    lengths = np.empty(3)
    units = np.empty((3, 3))
    gap = np.empty(3)
    _geometry(state[0:3], prm, lengths, units)
    _gaps(state, prm, lengths, gap)
    mass = prm[0]
    constrained = np.zeros(3, dtype=np.bool_)
    any_constrained = False
    for i in range(3):
        if gap[i] <= TAUT_TOLERANCE:
            state[6 + i] = (prm[26 + i] - lengths[i]) / prm[23 + i]
            constrained[i] = True
            any_constrained = True
    if not any_constrained:
        return
    k = np.empty((3, 3))
    rate = np.empty(3)
    for i in range(3):
        r = prm[23 + i]
        uv = units[i, 0] * state[3] + units[i, 1] * state[4] + units[i, 2] * state[5]
        rate[i] = -r * state[9 + i] - uv  # d(gap)/dt
        for c in range(3):
            dot = units[i, 0] * units[c, 0] + units[i, 1] * units[c, 1] + units[i, 2] * units[c, 2]
            k[i, c] = dot / mass
        k[i, i] += r * r / prm[13 + i]
    b = np.empty(3)
    for i in range(3):
        b[i] = -rate[i]
    impulse = np.empty(3)
    _lcp3(k, b, constrained, impulse)
    for i in range(3):
        if impulse[i] != 0.0:
            for a in range(3):
                state[3 + a] -= impulse[i] * units[i, a] / mass
            state[9 + i] -= prm[23 + i] * impulse[i] / prm[13 + i]


@njit
def _rk4(state: FloatArray, torque: FloatArray, force: FloatArray, prm: FloatArray, h: float) -> None:
    """One classical RK4 step of length h (s), in place; the taut set is fixed for the step."""
    candidate = np.ones(3, dtype=np.bool_)
    if prm[29] < 0.5:
        _taut_candidates(state, prm, candidate)
    k1 = np.empty(N_STATE)
    k2 = np.empty(N_STATE)
    k3 = np.empty(N_STATE)
    k4 = np.empty(N_STATE)
    tmp = np.empty(N_STATE)
    tens = np.empty(3)
    _derivative(state, torque, force, prm, candidate, k1, tens)
    for j in range(N_STATE):
        tmp[j] = state[j] + 0.5 * h * k1[j]
    _derivative(tmp, torque, force, prm, candidate, k2, tens)
    for j in range(N_STATE):
        tmp[j] = state[j] + 0.5 * h * k2[j]
    _derivative(tmp, torque, force, prm, candidate, k3, tens)
    for j in range(N_STATE):
        tmp[j] = state[j] + h * k3[j]
    _derivative(tmp, torque, force, prm, candidate, k4, tens)
    for j in range(N_STATE):
        state[j] += h / 6.0 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j])
    if prm[29] < 0.5:
        _enforce_cables(state, prm)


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
    candidate = np.ones(3, dtype=np.bool_)
    if prm[29] < 0.5:
        _taut_candidates(state, prm, candidate)
    deriv = np.empty(N_STATE)
    _derivative(state, torque, force, prm, candidate, deriv, tensions)
    for i in range(3):
        slack[i] = tensions[i] <= 0.0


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
    h = dt / substeps
    for n in range(states.shape[0]):
        for _ in range(substeps):
            _rk4(states[n], torques[n], forces[n], params[n], h)
        _outputs(states[n], torques[n], forces[n], params[n], tensions[n], slack[n])


@njit
def _derivative_free(
    state: FloatArray, torque: FloatArray, force: FloatArray, prm: FloatArray, deriv: FloatArray
) -> None:
    """Derivative with the taut set decided at this very state (for ODE solvers)."""
    candidate = np.ones(3, dtype=np.bool_)
    if prm[29] < 0.5:
        _taut_candidates(state, prm, candidate)
    tens = np.empty(3)
    _derivative(state, torque, force, prm, candidate, deriv, tens)


@njit
def _forward_kinematics(angles: FloatArray, prm: FloatArray, out: FloatArray) -> bool:
    """Mass position from motor angles by trilateration, the solution below the anchors.

    Returns False when the three cable lengths cannot meet (the point is then the closest one).
    """
    lengths = np.empty(3)
    for i in range(3):
        lengths[i] = prm[26 + i] - prm[23 + i] * angles[i]
    a1 = prm[4:7]
    a2 = prm[7:10]
    a3 = prm[10:13]
    ex = a2 - a1
    d = math.sqrt(ex[0] ** 2 + ex[1] ** 2 + ex[2] ** 2)
    ex = ex / d
    w = a3 - a1
    i_ = ex[0] * w[0] + ex[1] * w[1] + ex[2] * w[2]
    ey = w - i_ * ex
    ey = ey / math.sqrt(ey[0] ** 2 + ey[1] ** 2 + ey[2] ** 2)
    j_ = ey[0] * w[0] + ey[1] * w[1] + ey[2] * w[2]
    ez = np.empty(3)
    ez[0] = ex[1] * ey[2] - ex[2] * ey[1]
    ez[1] = ex[2] * ey[0] - ex[0] * ey[2]
    ez[2] = ex[0] * ey[1] - ex[1] * ey[0]
    x = (lengths[0] ** 2 - lengths[1] ** 2 + d * d) / (2.0 * d)
    y = (lengths[0] ** 2 - lengths[2] ** 2 + i_ * i_ + j_ * j_) / (2.0 * j_) - (i_ / j_) * x
    z2 = lengths[0] ** 2 - x * x - y * y
    ok = z2 >= 0.0
    z = math.sqrt(z2) if ok else 0.0
    sign = -1.0 if ez[2] > 0.0 else 1.0  # pick the solution below the anchors' plane
    for a in range(3):
        out[a] = a1[a] + x * ex[a] + y * ey[a] + sign * z * ez[a]
    return ok


@njit
def _encoder_velocity(p: FloatArray, speeds: FloatArray, prm: FloatArray, out: FloatArray) -> None:
    """Mass velocity from motor speeds: V^T·ṗ = l̇ = -r·θ̇ (taut cables)."""
    lengths = np.empty(3)
    units = np.empty((3, 3))
    _geometry(p, prm, lengths, units)
    rhs = np.empty(3)
    for i in range(3):
        rhs[i] = -prm[23 + i] * speeds[i]
    _solve_small(units, rhs, 3, out)


@njit
def encoder_pose_batch(
    angles: FloatArray, speeds: FloatArray, params: FloatArray, pos: FloatArray, vel: FloatArray
) -> None:
    """Pose and velocity of N robots from encoder angles and speeds (forward kinematics)."""
    for n in range(angles.shape[0]):
        _forward_kinematics(angles[n], params[n], pos[n])
        _encoder_velocity(pos[n], speeds[n], params[n], vel[n])


# =========================================================================================
# Python-level helpers (one robot or arrays of poses; SI units)
# =========================================================================================


def _as_points(p: ArrayLike, name: str = "p") -> FloatArray:
    arr = np.asarray(p, dtype=float)
    if arr.shape[-1:] != (3,):
        raise ValueError(f"{name} must have a last dimension of 3 (x, y, z), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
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


def inverse_dynamics_tensions(p: ArrayLike, acceleration: ArrayLike, params: RobotParams) -> FloatArray:
    """Tensions (N) that give the mass acceleration p̈ at p: V·T = m·(g - p̈) (Eq. 1)."""
    acc = _as_points(acceleration, "acceleration")
    rhs = params.mass * (params.gravity_vector - acc)
    tensions = np.asarray(np.linalg.solve(structure_matrix(p, params), rhs[..., None])[..., 0], dtype=np.float64)
    return tensions


def static_tensions(p: ArrayLike, params: RobotParams) -> FloatArray:
    """Tensions (N) that hold the mass at rest at p."""
    return inverse_dynamics_tensions(p, np.zeros(3), params)


def inverse_kinematics(
    p: ArrayLike, velocity: ArrayLike, acceleration: ArrayLike, params: RobotParams
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Motor angles (rad), speeds (rad/s), accelerations (rad/s²) for a mass motion (p, ṗ, p̈).

    θ = (l0 - l)/r, θ̇ = -u·ṗ/r, θ̈ = -(u·p̈ + (|ṗ|² - (u·ṗ)²)/l)/r.
    """
    vel = _as_points(velocity, "velocity")
    acc = _as_points(acceleration, "acceleration")
    lengths, units = cable_geometry(p, params)
    r = np.asarray(params.drum_radius)
    uv = np.einsum("...ij,...j->...i", units, vel)
    ua = np.einsum("...ij,...j->...i", units, acc)
    v2 = np.sum(vel * vel, axis=-1)[..., None]
    angles = (params.cable_lengths_at_zero - lengths) / r
    speeds = -uv / r
    accels = -(ua + (v2 - uv * uv) / lengths) / r
    return angles, speeds, accels


def motor_torques(tensions: ArrayLike, speeds: ArrayLike, accelerations: ArrayLike, params: RobotParams) -> FloatArray:
    """Eq. 15: C_m = J·θ̈ + r·T + f_v·θ̇ + C_friction(θ̇) (N·m)."""
    t = np.asarray(tensions, dtype=float)
    w = np.asarray(speeds, dtype=float)
    wd = np.asarray(accelerations, dtype=float)
    coulomb = np.asarray(params.coulomb_friction) * np.tanh(w / params.coulomb_velocity_scale)
    return (
        np.asarray(params.motor_inertia) * wd
        + np.asarray(params.drum_radius) * t
        + np.asarray(params.viscous_friction) * w
        + coulomb
    )


def holding_torques(p: ArrayLike, params: RobotParams) -> FloatArray:
    """Motor torques (N·m) that keep the mass at rest at p (Eq. 15 at zero speed)."""
    zeros = np.zeros(np.shape(p))
    return motor_torques(static_tensions(p, params), zeros, zeros, params)


def feedforward_torques(p: ArrayLike, velocity: ArrayLike, acceleration: ArrayLike, params: RobotParams) -> FloatArray:
    """Full inverse dynamics of a reference motion: tensions by Eq. 1, then torques by Eq. 15."""
    _, speeds, accels = inverse_kinematics(p, velocity, acceleration, params)
    return motor_torques(inverse_dynamics_tensions(p, acceleration, params), speeds, accels, params)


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
