"""An exact solver of the 3-variable box-constrained QP the controllers solve every step.

    minimize ½·xᵀ·H·x + qᵀ·x   subject to   lo <= x <= hi,   H (3×3) symmetric positive definite.

The paper's MPC with ``N_c = 1`` (Eq. 13 with the tension bounds on ΔT(k)), ``mpc-ff`` and the
bound-aware PID's projection of the desired acceleration all solve this problem. Its optimum lies
in the relative interior of exactly one face of the box; on that face each variable is free, at
its lower bound or at its upper bound, so there are 3³ = 27 faces. On each face the minimizer of
the QP over the face's affine hull is one small linear solve; the optimum is, among those
minimizers that lie in the box, the one of least cost (the optimum is one of them, and every other
feasible point costs at least as much). No iteration, no tolerance on multipliers: exact up to
rounding, and about 1 µs compiled.
"""

from __future__ import annotations

import math

import numpy as np

from cspr_gym import physics
from cspr_gym._numba import njit_noalloc_using

from .base import FloatArray

__all__ = ["BOX_QP_SOLVER", "solve_box_qp3"]

#: The name under which the controllers select this solver (next to qpsolvers' backends).
BOX_QP_SOLVER = "box3"

#: A free variable may lie this far outside its bound (relative to the bound's size, 1) and still
#: count as inside: rounding of the face's linear solve, never a real violation (it is clipped).
_INSIDE = 1e-12


@njit_noalloc_using(physics)
def _box_qp3(
    hessian: FloatArray, linear: FloatArray, lower: FloatArray, upper: FloatArray, x: FloatArray, w: FloatArray
) -> bool:
    """The minimizer of ½xᵀHx + qᵀx on lo <= x <= hi into ``x[0]``; False if there is none
    (lo > hi, or no finite candidate). ``x``: (2, 3) (row 1 is scratch); ``w``: (4, 3) scratch."""
    for i in range(3):
        if not (lower[i] <= upper[i]):
            return False
    best = math.inf
    for code in range(27):
        # variable i: 0 free, 1 at its lower bound, 2 at its upper bound
        s0, s1, s2 = code % 3, (code // 3) % 3, code // 9
        states = (s0, s1, s2)
        n = 0
        for i in range(3):
            if states[i] == 1:
                x[1, i] = lower[i]
            elif states[i] == 2:
                x[1, i] = upper[i]
            else:
                n += 1
        if n > 0:  # H_FF·x_F = -(q_F + H_FA·x_A)
            a = 0
            for i in range(3):
                if states[i] != 0:
                    continue
                rhs = -linear[i]
                for j in range(3):
                    if states[j] != 0:
                        rhs -= hessian[i, j] * x[1, j]
                w[3, a] = rhs
                c = 0
                for j in range(3):
                    if states[j] == 0:
                        w[a, c] = hessian[i, j]
                        c += 1
                a += 1
            physics._solve_small(w, 0, n, w, 3)
            a = 0
            inside = True
            for i in range(3):
                if states[i] != 0:
                    continue
                v = w[3, a]
                a += 1
                if not (v >= lower[i] - _INSIDE * (1.0 + abs(lower[i]))):
                    inside = False
                if not (v <= upper[i] + _INSIDE * (1.0 + abs(upper[i]))):
                    inside = False
                x[1, i] = min(max(v, lower[i]), upper[i])
            if not inside:
                continue
        cost = 0.0
        for i in range(3):
            row = 0.0
            for j in range(3):
                row += hessian[i, j] * x[1, j]
            cost += x[1, i] * (0.5 * row + linear[i])
        if cost < best:
            best = cost
            for i in range(3):
                x[0, i] = x[1, i]
    return best < math.inf


def solve_box_qp3(hessian: FloatArray, linear: FloatArray, lower: FloatArray, upper: FloatArray) -> FloatArray | None:
    """The exact minimizer of ``½xᵀHx + qᵀx`` on ``lower <= x <= upper`` (3 variables), or None.

    ``hessian`` (3, 3) symmetric positive definite, ``linear``, ``lower``, ``upper`` (3,).
    None when the box is empty (some ``lower > upper``) or nothing finite solves it.
    """
    arrays = [np.ascontiguousarray(a, dtype=np.float64) for a in (hessian, linear, lower, upper)]
    if arrays[0].shape != (3, 3) or any(a.shape != (3,) for a in arrays[1:]):
        raise ValueError(
            f"the box QP has 3 variables: hessian (3, 3), linear/lower/upper (3,); got {[a.shape for a in arrays]}"
        )
    h, q, lo, hi = arrays
    x = np.empty((2, 3))
    if not _box_qp3(h, q, lo, hi, x, np.empty((4, 3))):
        return None
    return x[0].copy()
