"""What one agent step returns for N robots: the columns of its result arrays, and their reading.

The compiled kernels (:mod:`cspr_gym.envs.kernels`) write a step's results of every robot into
two arrays, floats and flags, whose columns are named here; :class:`StepResult` reads them back
by name, and the envs turn them into reward, flags and ``info``.
"""

from __future__ import annotations

import operator
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cspr_gym.config import column_slices

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: Float results of a step, columns of ``StepResult.out``: name → slice (units in CSPREnv's docstring).
STEP_FLOATS = column_slices(
    ("reward", 1),
    ("tensions", 3),
    ("tension_violation", 3),
    ("cost", 1),
    ("tracking_error", 1),
    ("contour_error", 1),
    ("reference_position", 3),
    ("position", 3),
    ("motor_angles", 3),
    ("motor_speeds", 3),
    ("time", 1),
    ("applied_torque", 3),
    ("commanded_torque", 3),
    ("disturbance_force", 3),
    ("reward_tracking", 1),
    ("reward_tension", 1),
    ("reward_torque_change", 1),
)
#: Boolean results of a step, columns of ``StepResult.flags``.
STEP_FLAGS = column_slices(
    ("slack", 3),
    ("torque_saturated", 3),
    ("terminated", 1),
    ("truncated", 1),
    ("left_workspace", 1),
    ("non_finite", 1),
)
N_STEP_FLOATS = max(sl.stop for sl in STEP_FLOATS.values())
N_STEP_FLAGS = max(sl.stop for sl in STEP_FLAGS.values())
#: Keys of a step's results that are not ``info`` entries (they are the step's other returns).
NOT_INFO = frozenset(("reward", "terminated", "truncated", "left_workspace", "non_finite"))


class StepResult:
    """Per-robot results of one agent step, as the compiled kernels wrote them.

    ``out`` (N, len) float64 with the columns of :data:`STEP_FLOATS`, ``flags`` (N, len) bool
    with those of :data:`STEP_FLAGS`. ``result[name]`` is a column: (N,) for a scalar, (N, 3)
    for a vector. A new result is made every step, so its arrays are never overwritten.
    """

    __slots__ = ("flags", "out")

    def __init__(self, out: FloatArray, flags: BoolArray) -> None:
        self.out = out
        self.flags = flags

    def __getitem__(self, name: str) -> FloatArray | BoolArray:
        arr: FloatArray | BoolArray = self.out
        if name in STEP_FLOATS:
            sl = STEP_FLOATS[name]
        else:
            sl, arr = STEP_FLAGS[name], self.flags
        return arr[:, sl.start] if sl.stop - sl.start == 1 else arr[:, sl]

    def keys(self) -> list[str]:
        """Names of every result."""
        return [*STEP_FLOATS, *STEP_FLAGS]

    def arrays(self) -> dict[str, FloatArray | BoolArray]:
        """Every result as its column (see ``__getitem__``)."""
        return {name: self[name] for name in self.keys()}

    def info(self, i: int) -> dict[str, Any]:
        """The ``info`` entries of robot i: Python floats and bools for scalars, (3,) arrays otherwise."""
        row = self.out[i]
        info: dict[str, Any] = dict(zip(_SCALAR_NAMES, _scalar_values(row.tolist()), strict=True))
        for name, sl in INFO_FLOAT_VECTORS:
            info[name] = row[sl]
        flags = self.flags[i]
        for name, sl in INFO_FLAG_VECTORS:
            info[name] = flags[sl]
        return info


def _info_columns(columns: dict[str, slice], width: int) -> list[tuple[str, Any]]:
    return [
        (name, sl.start if width == 1 else sl)
        for name, sl in columns.items()
        if name not in NOT_INFO and (sl.stop - sl.start == 1) == (width == 1)
    ]


INFO_FLOAT_SCALARS = _info_columns(STEP_FLOATS, 1)
INFO_FLOAT_VECTORS = _info_columns(STEP_FLOATS, 3)
INFO_FLAG_VECTORS = _info_columns(STEP_FLAGS, 3)
_SCALAR_NAMES = tuple(name for name, _ in INFO_FLOAT_SCALARS)
_scalar_values = operator.itemgetter(*(c for _, c in INFO_FLOAT_SCALARS))
assert not _info_columns(STEP_FLAGS, 1), "a scalar flag in info needs a line in StepResult.info"


def termination_reason(result: StepResult, i: int) -> str | None:
    """Why robot i's episode terminated at this step: ``"non_finite_state"``, ``"left_workspace"`` or None."""
    if result.flags[i, STEP_FLAGS["non_finite"].start]:
        return "non_finite_state"
    if result.flags[i, STEP_FLAGS["left_workspace"].start]:
        return "left_workspace"
    return None
