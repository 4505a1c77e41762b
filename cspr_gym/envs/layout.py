"""What one agent step returns for N robots: the columns of its result arrays, and their reading.

The compiled kernels (:mod:`cspr_gym.envs.kernels`) write a step's results of every robot into
two arrays, floats and flags, whose columns are named here; :class:`StepResult` reads them back
by name, and the envs turn them into reward, flags and ``info``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from cspr_gym.config import column_slices

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: Float results of a step, columns of ``StepResult.out``: name → slice (units in CSPREnv's
#: docstring). The vectors come first, so that a robot's row reads as rows of 3 (``vectors``).
STEP_FLOATS = column_slices(
    ("tensions", 3),
    ("tension_violation", 3),
    ("reference_position", 3),
    ("position", 3),
    ("motor_angles", 3),
    ("motor_speeds", 3),
    ("applied_torque", 3),
    ("commanded_torque", 3),
    ("disturbance_force", 3),
    ("reward", 1),
    ("cost", 1),
    ("tracking_error", 1),
    ("contour_error", 1),
    ("time", 1),
    ("reward_tracking", 1),
    ("reward_tension", 1),
    ("reward_torque_change", 1),
)
#: Boolean results of a step, columns of ``StepResult.flags`` (vectors first, as above).
#: ``observation_clipped`` is the observation's flag (see ``Simulation.observe``).
STEP_FLAGS = column_slices(
    ("slack", 3),
    ("torque_saturated", 3),
    ("terminated", 1),
    ("truncated", 1),
    ("left_workspace", 1),
    ("non_finite", 1),
    ("observation_clipped", 1),
)
#: Rows of 3 of the result arrays (the last row padded), and their columns.
N_FLOAT_ROWS = -(-max(sl.stop for sl in STEP_FLOATS.values()) // 3)
N_FLAG_ROWS = -(-max(sl.stop for sl in STEP_FLAGS.values()) // 3)
N_STEP_FLOATS, N_STEP_FLAGS = 3 * N_FLOAT_ROWS, 3 * N_FLAG_ROWS
#: Keys of a step's results that are not ``info`` entries (they are the step's other returns,
#: or, ``observation_clipped``, an entry the envs add from the observation).
NOT_INFO = frozenset(("reward", "terminated", "truncated", "left_workspace", "non_finite", "observation_clipped"))


#: The flags a step also gives as rows of one (3, N) array, :attr:`StepResult.ends`, in this order.
END_FLAGS = ("terminated", "truncated", "observation_clipped")


class StepResult:
    """Per-robot results of one agent step, as the compiled kernels wrote them.

    ``out`` (N, len) float64 with the columns of :data:`STEP_FLOATS`, ``flags`` (N, len) bool
    with those of :data:`STEP_FLAGS`. ``result[name]`` is a column: (N,) for a scalar, (N, 3)
    for a vector. ``rewards`` (N,) and ``ends`` (3, N) (the flags of :data:`END_FLAGS` as rows)
    hold the same numbers again, contiguous (the one-call step writes them; else they are copied
    from the columns); for a robot reset after the step, reward 0, terminated and truncated
    False, as in its rows of ``out`` and ``flags``, and observation_clipped still that of the
    observation the step made. A new result is made every step, so its arrays are never overwritten.
    """

    __slots__ = ("ends", "flags", "out", "rewards")

    def __init__(
        self, out: FloatArray, flags: BoolArray, rewards: FloatArray | None = None, ends: BoolArray | None = None
    ) -> None:
        self.out = out
        self.flags = flags
        self.rewards = out[:, STEP_FLOATS["reward"].start].copy() if rewards is None else rewards
        if ends is None:
            ends = np.ascontiguousarray(flags[:, [STEP_FLAGS[name].start for name in END_FLAGS]].T)
        self.ends = ends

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

    def returns(
        self, obs: NDArray[np.float32], i: int, tension_bounds: tuple[float, float]
    ) -> tuple[NDArray[np.float32], float, bool, bool, dict[str, Any]]:
        """Robot i's :func:`robot_returns` (``obs`` its observation)."""
        n = self.out.shape[0]
        results = self.out.reshape(n, N_FLOAT_ROWS, 3)[i]
        return robot_returns(obs, results, self.flags.reshape(n, N_FLAG_ROWS, 3)[i], tension_bounds)


def robot_returns(
    obs: NDArray[np.float32], results: FloatArray, marks: BoolArray, tension_bounds: tuple[float, float]
) -> tuple[NDArray[np.float32], float, bool, bool, dict[str, Any]]:
    """One robot's step as the single env returns it: ``obs``, the reward, terminated, truncated
    and the ``info`` (:data:`INFO_NAMES`: Python floats and bools for scalars, (3,) arrays
    otherwise), from its row of the step's results and flags in rows of 3 (``results``
    (N_FLOAT_ROWS, 3), ``marks`` (N_FLAG_ROWS, 3)) and the tension bounds (N).

    Written out rather than looped over the columns: it runs at every step of the single env,
    where each array view and dict operation counts."""
    (reward, cost, tracking), (contour, time, r_tracking), (r_tension, r_torque, _) = results[_SCALARS:].tolist()
    (terminated, truncated, left), (non_finite, clipped, _) = marks[_MARKS:].tolist()
    info = {
        "cost": cost,
        "tracking_error": tracking,
        "contour_error": contour,
        "time": time,
        "reward_tracking": r_tracking,
        "reward_tension": r_tension,
        "reward_torque_change": r_torque,
        "tensions": results[_V_TENSIONS],
        "tension_violation": results[_V_VIOLATION],
        "reference_position": results[_V_REFERENCE],
        "position": results[_V_POSITION],
        "motor_angles": results[_V_ANGLES],
        "motor_speeds": results[_V_SPEEDS],
        "applied_torque": results[_V_APPLIED],
        "commanded_torque": results[_V_COMMANDED],
        "disturbance_force": results[_V_FORCE],
        "slack": marks[_V_SLACK],
        "torque_saturated": marks[_V_SATURATED],
        "tension_min": tension_bounds[0],
        "tension_max": tension_bounds[1],
        "termination_reason": "non_finite_state" if non_finite else "left_workspace" if left else None,
        "observation_clipped": clipped,
    }
    return obs, reward, terminated, truncated, info


def _info_columns(columns: dict[str, slice], width: int) -> list[tuple[str, Any]]:
    return [
        (name, sl.start if width == 1 else sl)
        for name, sl in columns.items()
        if name not in NOT_INFO and (sl.stop - sl.start == 1) == (width == 1)
    ]


INFO_FLOAT_SCALARS = _info_columns(STEP_FLOATS, 1)
INFO_FLOAT_VECTORS = _info_columns(STEP_FLOATS, 3)
INFO_FLAG_VECTORS = _info_columns(STEP_FLAGS, 3)
assert not _info_columns(STEP_FLAGS, 1), "a scalar flag in info needs a line in StepResult.returns"
#: The single env's step ``info`` entries, in the order :func:`robot_returns` gives them.
INFO_NAMES = (
    *(name for name, _ in INFO_FLOAT_SCALARS + INFO_FLOAT_VECTORS + INFO_FLAG_VECTORS),
    "tension_min",
    "tension_max",
    "termination_reason",
    "observation_clipped",
)


def _row(name: str, columns: dict[str, slice] = STEP_FLOATS) -> int:
    return columns[name].start // 3


# What robot_returns reads: the rows of 3 of the vectors, three rows of scalars from the reward
# on and two rows of flags from terminated on (the layout above keeps them so).
_V_TENSIONS, _V_VIOLATION, _V_REFERENCE = _row("tensions"), _row("tension_violation"), _row("reference_position")
_V_POSITION, _V_ANGLES, _V_SPEEDS = _row("position"), _row("motor_angles"), _row("motor_speeds")
_V_APPLIED, _V_COMMANDED, _V_FORCE = _row("applied_torque"), _row("commanded_torque"), _row("disturbance_force")
_V_SLACK, _V_SATURATED = _row("slack", STEP_FLAGS), _row("torque_saturated", STEP_FLAGS)
_SCALARS, _MARKS = _row("reward"), _row("terminated", STEP_FLAGS)
assert [*STEP_FLOATS][-8:] == ["reward", *(name for name, _ in INFO_FLOAT_SCALARS)], "robot_returns reads them"
assert STEP_FLOATS["reward"].start % 3 == 0 and N_FLOAT_ROWS == _SCALARS + 3
assert [*STEP_FLAGS][-5:] == ["terminated", "truncated", "left_workspace", "non_finite", "observation_clipped"]
assert STEP_FLAGS["terminated"].start % 3 == 0 and N_FLAG_ROWS == _MARKS + 2
assert all(sl.start % 3 == 0 for _, sl in INFO_FLOAT_VECTORS + INFO_FLAG_VECTORS), "vectors are whole rows of 3"
