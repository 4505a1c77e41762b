"""The compiled kernels of one agent step of N robots, and the reward.

:class:`~cspr_gym.envs.simulation.Simulation` calls them for robots ``lo`` to ``hi - 1`` (all
of them in one call, or contiguous ranges in numba's threads through their ``*_ranges`` forms):
:func:`command` saturates the actions, :func:`advance` runs the physics
(:func:`cspr_gym.physics.step_block`: robots in SIMD lanes, the numbers of ``step_robot``),
:func:`evaluate` the clock, errors, :func:`reward` and end flags, :func:`observe` the observation.
They write into the columns of :mod:`cspr_gym.envs.layout` and allocate nothing.
"""

from __future__ import annotations

import math
import types
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cspr_gym import physics, references
from cspr_gym._numba import njit_noalloc, njit_noalloc_using, prange, rows_view
from cspr_gym.envs import layout
from cspr_gym.envs.layout import STEP_FLAGS, STEP_FLOATS
from cspr_gym.references import polyline_distance

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

# The columns of the step's results (compile-time constants for numba).
_REWARD = STEP_FLOATS["reward"].start
_TENSIONS = STEP_FLOATS["tensions"].start
_VIOLATION = STEP_FLOATS["tension_violation"].start
_COST = STEP_FLOATS["cost"].start
_TRACKING = STEP_FLOATS["tracking_error"].start
_CONTOUR = STEP_FLOATS["contour_error"].start
_REFERENCE = STEP_FLOATS["reference_position"].start
_POSITION = STEP_FLOATS["position"].start
_ANGLES = STEP_FLOATS["motor_angles"].start
_SPEEDS = STEP_FLOATS["motor_speeds"].start
_TIME = STEP_FLOATS["time"].start
_APPLIED = STEP_FLOATS["applied_torque"].start
_COMMANDED = STEP_FLOATS["commanded_torque"].start
_FORCE = STEP_FLOATS["disturbance_force"].start
_R_TRACKING = STEP_FLOATS["reward_tracking"].start
_R_TENSION = STEP_FLOATS["reward_tension"].start
_R_TORQUE = STEP_FLOATS["reward_torque_change"].start
_SLACK = STEP_FLAGS["slack"].start
_SATURATED = STEP_FLAGS["torque_saturated"].start
_TERMINATED = STEP_FLAGS["terminated"].start
_TRUNCATED = STEP_FLAGS["truncated"].start
_LEFT = STEP_FLAGS["left_workspace"].start
_NON_FINITE = STEP_FLAGS["non_finite"].start
_CLIPPED = STEP_FLAGS["observation_clipped"].start
# The padding after the last result and flag (rows of 3): written as 0 by the one-call step.
_FLOAT_PAD = max(sl.stop for sl in STEP_FLOATS.values())
_FLAG_PAD = max(sl.stop for sl in STEP_FLAGS.values())


@njit_noalloc
def _maximum(a: float, b: float) -> float:
    """``np.maximum`` of two floats (NaN propagates)."""
    if a != a:
        return a
    if b != b:
        return b
    return a if a >= b else b


#: The reward of a step after which the state is no longer finite (NaN or inf); the episode
#: terminates there ("non_finite_state"), so this is its last reward.
NON_FINITE_REWARD = -1e3


@njit_noalloc
def reward(
    tracking_error: float, tension_violation: float, torque_change: float, finite: bool, weights: FloatArray
) -> tuple[float, float, float, float]:
    """The reward of one robot's agent step, and its three terms: ``(r, r_tracking, r_tension, r_torque_change)``.

    r = r_tracking + r_tension + r_torque_change, with

    * r_tracking = -w_tracking·|p - p_ref|: ``tracking_error`` |p - p_ref| (m) at the step's end;
    * r_tension = -w_tension·Σ_i violation_i: ``tension_violation`` the sum over the cables of how
      far each tension lay outside [T_min, T_max] (N), the worst over the agent step's periods;
    * r_torque_change = -w_torque_change·|C_k - C_{k-1}|²: ``torque_change`` the squared change
      of the commanded (saturated) motor torques since the last step ((N·m)²);

    ``weights`` = (w_tracking, w_tension, w_torque_change) of
    :class:`~cspr_gym.config.RewardWeights`. If the state is not finite after the step
    (``finite`` False), r = :data:`NON_FINITE_REWARD` (-1000) instead, whatever the terms (they
    are returned as computed, NaN where the state is).
    """
    r_tracking = -weights[0] * tracking_error
    r_tension = -weights[1] * tension_violation
    r_torque_change = -weights[2] * torque_change
    if not finite:
        return NON_FINITE_REWARD, r_tracking, r_tension, r_torque_change
    return r_tracking + r_tension + r_torque_change, r_tracking, r_tension, r_torque_change


@njit_noalloc
def command(actions: FloatArray, limit: float, commanded: FloatArray, flags: BoolArray) -> bool:
    """Saturate the actions at ±``limit`` (N·m) into ``commanded``, flagging which were; False
    (and nothing written) if an action is not finite."""
    for n in range(actions.shape[0]):
        for i in range(3):
            if not math.isfinite(actions[n, i]):
                return False
    for n in range(actions.shape[0]):
        for i in range(3):
            a = actions[n, i]
            c = min(max(a, -limit), limit)
            commanded[n, i] = c
            flags[n, _SATURATED + i] = c != a
    return True


#: Fewer robots than this in a block are stepped one at a time (physics.step_robot).
_FEW_LANES = 4


@njit_noalloc_using(physics, references, layout)
def _advance_robot(
    n: int,
    state: FloatArray,
    acting: FloatArray,
    force: FloatArray,
    params: FloatArray,
    rows: NDArray[np.int64],
    dt: float,
    substeps: int,
    periods: int,
    t_min: float,
    t_max: float,
    tensions: FloatArray,
    slack: BoolArray,
    out: FloatArray,
    flags: BoolArray,
    w: FloatArray,
    s: FloatArray,
) -> None:
    """:func:`advance` of robot n alone, with :func:`physics.step_robot` (scratch ``w``, ``s``)."""
    known = -1  # later periods reuse the derivative the last one ended with (same torque and force)
    prm = params[rows[n]]
    for _ in range(periods):
        known = physics.step_robot(state, n, acting[n], force[n], prm, dt, substeps, tensions, slack, w, s, known)
        _accumulate(n, tensions, slack, t_min, t_max, out, flags)


@njit_noalloc
def _accumulate(
    n: int, tensions: FloatArray, slack: BoolArray, t_min: float, t_max: float, out: FloatArray, flags: BoolArray
) -> None:
    """The worst tension violation (N outside [t_min, t_max]) and any slack of robot n so far."""
    for i in range(3):
        t = tensions[n, i]
        v = _maximum(t_min - t, 0.0) + _maximum(t - t_max, 0.0)
        out[n, _VIOLATION + i] = _maximum(out[n, _VIOLATION + i], v)
        flags[n, _SLACK + i] |= slack[n, i]


@njit_noalloc_using(physics, references, layout)
def advance(
    lo: int,
    hi: int,
    thread: int,
    state: FloatArray,
    acting: FloatArray,
    force: FloatArray,
    params: FloatArray,
    rows: NDArray[np.int64],
    dt: float,
    substeps: int,
    periods: int,
    t_min: float,
    t_max: float,
    tensions: FloatArray,
    slack: BoolArray,
    out: FloatArray,
    flags: BoolArray,
    work: FloatArray,
    stages: FloatArray,
) -> None:
    """``periods`` control periods of ``dt`` (s) of robots ``lo`` to ``hi - 1`` under held motor
    torques ``acting`` (N·m) and external forces ``force`` (N) (:func:`physics.step_robot`), robot
    n's true robot being row ``rows[n]`` of the parameter table ``params``; the
    worst tension violation (N outside [t_min, t_max]) and any slack are accumulated in ``out``/``flags``.
    ``work[thread]`` (WORK_ROWS, 3) and ``stages[thread]`` (BLOCK_ROWS, BLOCK) are this thread's
    scratch: the robots are stepped physics.BLOCK at a time in SIMD lanes
    (:func:`physics.step_block`, the numbers of :func:`physics.step_robot`), a block of fewer
    than ``_FEW_LANES`` robots (a single env's) one by one."""
    w = work[thread]
    z = stages[thread]
    s = rows_view(z, 0, physics.N_STAGES, physics.N_STATE)
    for first in range(lo, hi, physics.BLOCK):
        nb = min(physics.BLOCK, hi - first)
        if nb < _FEW_LANES:  # too few robots to fill a SIMD register: one at a time, the same numbers
            for n in range(first, first + nb):
                _advance_robot(
                    n,
                    state,
                    acting,
                    force,
                    params,
                    rows,
                    dt,
                    substeps,
                    periods,
                    t_min,
                    t_max,
                    tensions,
                    slack,
                    out,
                    flags,
                    w,
                    s,
                )
            continue
        rigid, coulomb = physics.load_block(z, state, acting, force, params, rows, first, nb)
        for period in range(periods):  # later periods reuse the derivative the last one ended with
            physics.step_block(z, nb, rigid, coulomb, dt, substeps, params, rows, first, w, period > 0)
            for b in range(nb):
                n = first + b
                for i in range(3):
                    t = z[physics.Z_TENSION + i, b]
                    tensions[n, i] = t
                    slack[n, i] = t <= 0.0
                _accumulate(n, tensions, slack, t_min, t_max, out, flags)
        for b in range(nb):
            for j in range(physics.N_STATE):
                state[first + b, j] = z[physics.Z_X + j, b]


@njit_noalloc_using(physics, references, layout)
def evaluate(
    lo: int,
    hi: int,
    thread: int,
    state: FloatArray,
    commanded: FloatArray,
    previous: FloatArray,
    acting: FloatArray,
    force: FloatArray,
    tensions: FloatArray,
    step_index: NDArray[np.int64],
    n_steps: NDArray[np.int64],
    tables: FloatArray,
    table_start: NDArray[np.int64],
    paths: FloatArray,
    path_start: NDArray[np.int64],
    path_vertices: NDArray[np.int64],
    path_hint: NDArray[np.int64],
    bounds: FloatArray,
    weights: FloatArray,
    agent_period: float,
    out: FloatArray,
    flags: BoolArray,
) -> None:
    """Advance the clock of robots ``lo`` to ``hi - 1`` and write their errors, :func:`reward` and end flags.

    ``bounds`` is the workspace box (low, high) as a (2, 3) array (m), ``weights`` the reward
    weights (tracking, tension, torque change). Tables and paths are packed by
    :class:`~cspr_gym.envs.rows.SharedRows`; the contour error is :func:`references.polyline_distance`.
    """
    for n in range(lo, hi):
        k = min(step_index[n] + 1, n_steps[n])
        step_index[n] = k
        row = table_start[n] + k
        finite = True
        for j in range(physics.N_STATE):
            if not math.isfinite(state[n, j]):
                finite = False
        inside = finite
        for a in range(3):
            p = state[n, a]
            if not (p >= bounds[0, a] and p <= bounds[1, a]):
                inside = False
        dx, dy, dz = state[n, 0] - tables[row, 0], state[n, 1] - tables[row, 1], state[n, 2] - tables[row, 2]
        tracking = math.sqrt(dx * dx + dy * dy + dz * dz)
        contour = math.nan
        if finite:
            contour, path_hint[n] = polyline_distance(
                state[n, 0], state[n, 1], state[n, 2], paths, path_start[n], path_vertices[n], path_hint[n]
            )
        violation = out[n, _VIOLATION] + out[n, _VIOLATION + 1] + out[n, _VIOLATION + 2]
        change = 0.0
        for i in range(3):
            d = commanded[n, i] - previous[n, i]
            change += d * d
        r, r_track, r_tension, r_torque = reward(tracking, violation, change, finite, weights)
        out[n, _REWARD] = r
        out[n, _COST] = violation
        out[n, _TRACKING] = tracking
        out[n, _CONTOUR] = contour
        out[n, _TIME] = k * agent_period
        out[n, _R_TRACKING] = r_track
        out[n, _R_TENSION] = r_tension
        out[n, _R_TORQUE] = r_torque
        for a in range(3):
            out[n, _TENSIONS + a] = tensions[n, a]
            out[n, _REFERENCE + a] = tables[row, a]
            out[n, _POSITION + a] = state[n, a]
            out[n, _ANGLES + a] = state[n, 6 + a]
            out[n, _SPEEDS + a] = state[n, 9 + a]
            out[n, _APPLIED + a] = acting[n, a]
            out[n, _COMMANDED + a] = commanded[n, a]
            out[n, _FORCE + a] = force[n, a]
        flags[n, _TERMINATED] = not inside
        flags[n, _TRUNCATED] = inside and k >= n_steps[n]
        flags[n, _LEFT] = finite and not inside
        flags[n, _NON_FINITE] = not finite


@njit_noalloc_using(physics, references, layout)
def observe(
    lo: int,
    hi: int,
    thread: int,
    angles: FloatArray,
    speeds: FloatArray,
    params: FloatArray,
    nominal_rows: NDArray[np.int64],
    step_index: NDArray[np.int64],
    tables: FloatArray,
    table_start: NDArray[np.int64],
    preview_steps: int,
    preview_stride: int,
    high: NDArray[np.float32],
    pos: FloatArray,
    vel: FloatArray,
    work: FloatArray,
    stages: FloatArray,
    obs: NDArray[np.float32],
    clipped: NDArray[np.bool_],
) -> None:
    """The flat observations of robots ``lo`` to ``hi - 1`` (see ``observation_structure``): the
    pose from the encoder readings ``angles``/``speeds`` through the nominal robot's forward
    kinematics (robot n's: row ``nominal_rows[n]`` of the parameter table ``params``), the
    readings, the reference now and its preview. A value outside the Box (e.g. the forward
    kinematics of a slack cable's encoder) is clipped to it, NaN read as 0, and
    ``clipped[n]`` says so. ``work[thread]`` and ``stages[thread]`` are this thread's scratch:
    the pose is computed physics.BLOCK robots at a time in SIMD lanes
    (:func:`physics.encoder_pose_block`, the numbers of :func:`physics.encoder_pose`), a block
    of fewer than ``_FEW_LANES`` robots one by one."""
    w = work[thread]
    z = stages[thread]
    for first in range(lo, hi, physics.BLOCK):
        nb = min(physics.BLOCK, hi - first)
        if nb < _FEW_LANES:
            for n in range(first, first + nb):
                physics.encoder_pose(angles, speeds, params[nominal_rows[n]], n, pos, vel, w)
        else:
            physics.encoder_pose_block(z, angles, speeds, params, nominal_rows, first, nb, pos, vel)
    for n in range(lo, hi):
        clipped[n] = False
        row = table_start[n] + step_index[n]
        for a in range(3):
            obs[n, a] = pos[n, a]
            obs[n, 3 + a] = vel[n, a]
            obs[n, 6 + a] = angles[n, a]
            obs[n, 9 + a] = speeds[n, a]
        for c in range(9):
            obs[n, 12 + c] = tables[row, c]
        for j in range(preview_steps):
            ahead = row + preview_stride * (j + 1)
            for a in range(3):
                obs[n, 21 + 3 * j + a] = tables[ahead, a]
        for c in range(obs.shape[1]):
            v = obs[n, c]
            if v != v:
                obs[n, c] = 0.0
                clipped[n] = True
            elif v > high[c]:
                obs[n, c] = high[c]
                clipped[n] = True
            elif v < -high[c]:
                obs[n, c] = -high[c]
                clipped[n] = True


def _inlined(kernel: Callable[..., Any]) -> Callable[..., Any]:
    """``kernel`` compiled into its compiled callers instead of called (the same function): the
    one-call step calls each kernel once for a whole range of robots, and passing their ~20
    arrays costs more than their work for one robot."""
    fn = getattr(kernel, "py_func", kernel)
    twin = types.FunctionType(fn.__code__, fn.__globals__, f"{fn.__name__}_inlined", fn.__defaults__, fn.__closure__)
    twin.__qualname__ = f"{fn.__qualname__}_inlined"
    return njit_noalloc_using(physics, references, layout, inline=True)(twin)


_advance, _evaluate, _observe = _inlined(advance), _inlined(evaluate), _inlined(observe)


#: The one-call step (:func:`step_robots`) reads and writes every robot's quantities in two
#: packed buffers instead of ~20 separate arrays: numba checks each array argument of a call in
#: turn, which would cost more than the arithmetic of one robot's step. ``floats`` starts with
#: :data:`N_SHARED_FLOATS` values shared by the robots (the ``C_*`` entries, the workspace box,
#: the reward weights), then holds one (N, width) block per entry of :data:`FLOAT_BLOCKS`, then
#: the parameter table (:func:`param_table`); ``ints`` starts with the :data:`N_SHARED_INTS`
#: ``S_*`` settings, then one (N,) block per entry of :data:`INT_BLOCKS`. :func:`float_block` and
#: :func:`int_block` are the views (the Simulation's arrays are such views, so both sides always
#: see the same numbers).
C_TORQUE_LIMIT, C_CONTROL_PERIOD, C_TENSION_MIN, C_TENSION_MAX, C_AGENT_PERIOD = 0, 1, 2, 3, 4
C_BOUNDS = 5  # the workspace box (low, high): 6 floats, m
C_WEIGHTS = 11  # the reward weights (tracking, tension, torque change): 3 floats
N_SHARED_FLOATS = 14
S_SUBSTEPS, S_PERIODS, S_PREVIEW_STEPS, S_PREVIEW_STRIDE = 0, 1, 2, 3
N_SHARED_INTS = 4
FLOAT_BLOCKS = (
    ("state", physics.N_STATE),
    ("torque", 3),  # the commanded torques of the last step (N·m)
    ("previous", 3),  # those of the step before it
    ("force", 3),
    ("tensions", 3),
    ("encoder_position", 3),  # scratch of the observation's pose
    ("encoder_velocity", 3),
)
#: ``param_row``: the row of the parameter table holding the robot's true robot;
#: ``nominal_row``: the row of the robot the encoders' forward kinematics uses.
INT_BLOCKS = (
    "step_index", "n_steps", "table_start", "path_start", "path_vertices", "path_hint", "param_row", "nominal_row",
)  # fmt: skip
_FLOAT_WIDTHS = tuple(width for _, width in FLOAT_BLOCKS)
N_FLOAT_BLOCKS = len(FLOAT_BLOCKS)
B_STATE, B_TORQUE, B_PREVIOUS, B_FORCE, B_TENSIONS, B_POSITION, B_VELOCITY = range(7)
I_STEP_INDEX, I_N_STEPS, I_TABLE_START, I_PATH_START, I_PATH_VERTICES, I_PATH_HINT, I_PARAM_ROW, I_NOMINAL_ROW = range(
    8
)
#: The rows of the parameter table (each :func:`physics.pack_params` of a robot): the nominal
#: robot, the true robot that the robots share unless randomized, then (randomized) one row per
#: robot from ``OWN_ROWS`` on (robot n's ``OWN_ROWS + n``). Robots that share their parameters
#: read one row (it stays in the caches), instead of two rows each of the same numbers.
NOMINAL_ROW, SHARED_ROW, OWN_ROWS = 0, 1, 2


def packed_sizes(num_envs: int, param_rows: int) -> tuple[int, int]:
    """Lengths of the ``floats`` and ``ints`` buffers of ``num_envs`` robots and a parameter
    table of ``param_rows`` rows."""
    floats = N_SHARED_FLOATS + num_envs * sum(_FLOAT_WIDTHS) + param_rows * physics.N_PARAMS
    return floats, N_SHARED_INTS + num_envs * len(INT_BLOCKS)


@njit_noalloc_using(physics)  # the widths come from physics (N_STATE, N_PARAMS): compiled anew when it changes
def float_block_start(n: int, k: int) -> int:
    """Where the block of entry k of :data:`FLOAT_BLOCKS` starts in a ``floats`` buffer of n
    robots (k = N_FLOAT_BLOCKS: where the parameter table starts)."""
    start = N_SHARED_FLOATS
    for j in range(k):
        start += n * _FLOAT_WIDTHS[j]
    return start


def float_block(floats: FloatArray, n: int, k: int) -> FloatArray:
    """The (n, width) block of entry k of :data:`FLOAT_BLOCKS` in a ``floats`` buffer of n robots (a view)."""
    start = float_block_start(n, k)
    return floats[start : start + n * _FLOAT_WIDTHS[k]].reshape(n, _FLOAT_WIDTHS[k])


def param_table(floats: FloatArray, n: int) -> FloatArray:
    """The parameter table (rows, N_PARAMS) at the end of a ``floats`` buffer of n robots (a
    view; its rows: :data:`NOMINAL_ROW`, ...)."""
    start = float_block_start(n, N_FLOAT_BLOCKS)
    return floats[start:].reshape(-1, physics.N_PARAMS)


def int_block(ints: NDArray[np.int64], n: int, k: int) -> NDArray[np.int64]:
    """The (n,) block of entry k of :data:`INT_BLOCKS` in an ``ints`` buffer of n robots (a view)."""
    start = N_SHARED_INTS + n * k
    return ints[start : start + n]


@njit_noalloc_using(physics, inline=True)
def _float_rows(floats: FloatArray, m: int, k: int) -> FloatArray:
    """:func:`float_block` inside a compiled kernel (compiled into it: a kernel without reference
    counting can make a view but not receive one from a call)."""
    start = float_block_start(m, k)
    return rows_view(floats, start, m, _FLOAT_WIDTHS[k])


@njit_noalloc_using(physics, inline=True)
def _param_rows(floats: FloatArray, m: int) -> FloatArray:
    """:func:`param_table` inside a compiled kernel (as :func:`_float_rows`); ValueError unless
    the buffer ends in whole rows (what a reshape checked)."""
    start = float_block_start(m, N_FLOAT_BLOCKS)
    if (floats.shape[0] - start) % physics.N_PARAMS != 0:
        raise ValueError("floats is not the packed buffer of the kernel's robots")
    return rows_view(floats, start, (floats.shape[0] - start) // physics.N_PARAMS, physics.N_PARAMS)


@njit_noalloc_using(inline=True)
def _int_rows(ints: NDArray[np.int64], m: int, k: int) -> NDArray[np.int64]:
    """:func:`int_block` inside a compiled kernel (as :func:`_float_rows`)."""
    start = N_SHARED_INTS + m * k
    return ints[start : start + m]


@njit_noalloc_using(physics, references, layout)
def step_robots(
    lo: int,
    hi: int,
    thread: int,
    actions: FloatArray,
    floats: FloatArray,
    ints: NDArray[np.int64],
    slack: BoolArray,
    tables: FloatArray,
    paths: FloatArray,
    high: NDArray[np.float32],
    work: FloatArray,
    stages: FloatArray,
    results: FloatArray,
    marks: BoolArray,
    obs: NDArray[np.float32],
    rewards: FloatArray,
    ends: BoolArray,
) -> bool:
    """A whole agent step of robots ``lo`` to ``hi - 1`` in one call, when nothing happens between
    the control periods (no delays, disturbances or sensor models): :func:`command` (the
    commanded torques of ``floats`` updated in place; the last ones copied to the previous), then
    :func:`advance`, :func:`evaluate` and :func:`observe` with the true encoder readings, exactly
    as the separate calls do (the observation's clipped flags go to the ``observation_clipped``
    column of the flags). The results and flags are ``results`` (N, N_STEP_FLOATS / 3, 3) and
    ``marks`` (N, N_STEP_FLAGS / 3, 3): the (N, N_STEP_FLOATS) and (N, N_STEP_FLAGS) arrays of
    :mod:`~cspr_gym.envs.layout` in rows of 3 (so that each vector result is one row), every
    entry written (they need not be initialized; the padding is 0); ``obs`` is (N, D). For one
    robot they may also be (N_STEP_FLOATS / 3, 3), (N_STEP_FLAGS / 3, 3) and (D,), the arrays
    the single env returns.
    ``rewards`` (N,) and ``ends`` (3, N) get the rewards and the flags of
    :data:`~cspr_gym.envs.layout.END_FLAGS` (rows) again, contiguous: what a vector env returns
    (gathered from the rows of ``results`` after the call, a pass over memory in Python).
    ``actions`` are the robots' (N, 3) torques flattened (robot n's at ``3n`` to ``3n + 2``).
    False, before anything moves, if an action is not finite.
    ``floats`` and ``ints`` are the packed buffers of all the robots (see :data:`FLOAT_BLOCKS`)."""
    for n in range(lo, hi):
        for i in range(3):
            if not math.isfinite(actions[3 * n + i]):
                return False
    # the blocks of the packed buffers (views, made in this kernel: _float_rows, _int_rows)
    m = actions.shape[0] // 3
    if results.size != m * layout.N_STEP_FLOATS or marks.size != m * layout.N_STEP_FLAGS or obs.size % m != 0:
        raise ValueError("step_robots: the output arrays are not those of the actions' robots")
    out = rows_view(results, 0, m, layout.N_STEP_FLOATS)
    flags = rows_view(marks, 0, m, layout.N_STEP_FLAGS)
    observations = rows_view(obs, 0, m, obs.size // m)
    state = _float_rows(floats, m, B_STATE)
    torque = _float_rows(floats, m, B_TORQUE)
    previous = _float_rows(floats, m, B_PREVIOUS)
    force = _float_rows(floats, m, B_FORCE)
    tensions = _float_rows(floats, m, B_TENSIONS)
    params = _param_rows(floats, m)
    position = _float_rows(floats, m, B_POSITION)
    velocity = _float_rows(floats, m, B_VELOCITY)
    step_index = _int_rows(ints, m, I_STEP_INDEX)
    n_steps = _int_rows(ints, m, I_N_STEPS)
    table_start = _int_rows(ints, m, I_TABLE_START)
    path_start = _int_rows(ints, m, I_PATH_START)
    path_vertices = _int_rows(ints, m, I_PATH_VERTICES)
    path_hint = _int_rows(ints, m, I_PATH_HINT)
    param_row = _int_rows(ints, m, I_PARAM_ROW)
    nominal_row = _int_rows(ints, m, I_NOMINAL_ROW)
    limit = floats[C_TORQUE_LIMIT]
    for n in range(lo, hi):
        for i in range(3):
            a = actions[3 * n + i]
            c = min(max(a, -limit), limit)
            previous[n, i] = torque[n, i]
            torque[n, i] = c
            flags[n, _SATURATED + i] = c != a
            out[n, _VIOLATION + i] = 0.0  # advance accumulates the worst over the periods
            flags[n, _SLACK + i] = False
        for c in range(_FLOAT_PAD, layout.N_STEP_FLOATS):
            out[n, c] = 0.0
        for c in range(_FLAG_PAD, layout.N_STEP_FLAGS):
            flags[n, c] = False
    _advance(
        lo,
        hi,
        thread,
        state,
        torque,
        force,
        params,
        param_row,
        floats[C_CONTROL_PERIOD],
        ints[S_SUBSTEPS],
        ints[S_PERIODS],
        floats[C_TENSION_MIN],
        floats[C_TENSION_MAX],
        tensions,
        slack,
        out,
        flags,
        work,
        stages,
    )
    _evaluate(
        lo,
        hi,
        thread,
        state,
        torque,
        previous,
        torque,
        force,
        tensions,
        step_index,
        n_steps,
        tables,
        table_start,
        paths,
        path_start,
        path_vertices,
        path_hint,
        rows_view(floats, C_BOUNDS, 2, 3),
        floats[C_WEIGHTS : C_WEIGHTS + 3],
        floats[C_AGENT_PERIOD],
        out,
        flags,
    )
    _observe(
        lo,
        hi,
        thread,
        state[:, 6:9],
        state[:, 9:12],
        params,
        nominal_row,
        step_index,
        tables,
        table_start,
        ints[S_PREVIEW_STEPS],
        ints[S_PREVIEW_STRIDE],
        high,
        position,
        velocity,
        work,
        stages,
        observations,
        flags[:, _CLIPPED],
    )
    for n in range(lo, hi):  # the order of layout.END_FLAGS
        rewards[n] = out[n, _REWARD]
        ends[0, n] = flags[n, _TERMINATED]
        ends[1, n] = flags[n, _TRUNCATED]
        ends[2, n] = flags[n, _CLIPPED]
    return True


@njit_noalloc
def reset_result_row(n: int, state: FloatArray, tensions: FloatArray, out: FloatArray, flags: BoolArray) -> None:
    """Robot n's row of a step's results ``out`` (N, N_STEP_FLOATS) and ``flags`` (N,
    N_STEP_FLAGS) as a robot just reset reads: 0 and False, except the entries of its reset
    info (position, motor angles and speeds, tensions, from ``state`` and ``tensions``; time 0)."""
    for c in range(out.shape[1]):
        out[n, c] = 0.0
    for c in range(flags.shape[1]):
        flags[n, c] = False
    for a in range(3):
        out[n, _POSITION + a] = state[n, a]
        out[n, _ANGLES + a] = state[n, 6 + a]
        out[n, _SPEEDS + a] = state[n, 9 + a]
        out[n, _TENSIONS + a] = tensions[n, a]


#: The columns of a reset robot's row of ``reset_robots``' ``starts``: where its reference
#: table and path start in the shared rows, the path's vertices, the episode's agent steps.
R_TABLE_START, R_PATH_START, R_PATH_VERTICES, R_N_STEPS = range(4)
#: The columns of a reset robot's row of ``reset_robots``' ``at_rest``: its state, holding
#: torques and static tensions.
R_STATE, R_TORQUE, R_TENSIONS = 0, physics.N_STATE, physics.N_STATE + 3
N_AT_REST = physics.N_STATE + 6


@njit_noalloc_using(physics, references, layout)
def reset_robots(
    robots: NDArray[np.int64],
    starts: NDArray[np.int64],
    at_rest: FloatArray,
    floats: FloatArray,
    ints: NDArray[np.int64],
    slack: BoolArray,
    tables: FloatArray,
    high: NDArray[np.float32],
    work: FloatArray,
    stages: FloatArray,
    out: FloatArray,
    flags: BoolArray,
    rewards: FloatArray,
    ends: BoolArray,
    obs: NDArray[np.float32],
) -> None:
    """Start a new episode of each robot ``robots[j]`` at rest: its rows of the packed buffers
    (``floats``, ``ints``, ``slack``; see :data:`FLOAT_BLOCKS`) from ``starts[j]`` (the ``R_*``
    columns) and ``at_rest[j]`` (state, holding torques, static tensions), the clock at 0, no
    external force, no slack cable, no nearest chunk of the path known. ``starts`` and
    ``at_rest`` may also hold one row, every robot's (robots on the same reference, nominal).

    With a step's results ``out`` (N, N_STEP_FLOATS) and ``flags`` (N, N_STEP_FLAGS) (else
    arrays of 0 rows), the robot's rows there become a reset robot's (:func:`reset_result_row`),
    and its reward (``rewards`` (N,)) and ``terminated`` and ``truncated`` (rows 0 and 1 of
    ``ends`` (3, N)) 0 and False;
    with an observation ``obs`` (N, D) (else 0 rows), the robot is observed into it with the
    true encoder readings (:func:`observe`), its clipped flag into the ``observation_clipped``
    column of ``flags``."""
    m = (ints.shape[0] - N_SHARED_INTS) // len(INT_BLOCKS)
    state = _float_rows(floats, m, B_STATE)
    torque = _float_rows(floats, m, B_TORQUE)
    force = _float_rows(floats, m, B_FORCE)
    tensions = _float_rows(floats, m, B_TENSIONS)
    params = _param_rows(floats, m)
    position = _float_rows(floats, m, B_POSITION)
    velocity = _float_rows(floats, m, B_VELOCITY)
    step_index = _int_rows(ints, m, I_STEP_INDEX)
    n_steps = _int_rows(ints, m, I_N_STEPS)
    table_start = _int_rows(ints, m, I_TABLE_START)
    path_start = _int_rows(ints, m, I_PATH_START)
    path_vertices = _int_rows(ints, m, I_PATH_VERTICES)
    path_hint = _int_rows(ints, m, I_PATH_HINT)
    nominal_row = _int_rows(ints, m, I_NOMINAL_ROW)
    shared = starts.shape[0] == 1  # one row for every robot
    for j in range(robots.shape[0]):
        n = robots[j]
        r = 0 if shared else j
        table_start[n] = starts[r, R_TABLE_START]
        path_start[n] = starts[r, R_PATH_START]
        path_vertices[n] = starts[r, R_PATH_VERTICES]
        path_hint[n] = -1
        n_steps[n] = starts[r, R_N_STEPS]
        step_index[n] = 0
        for c in range(physics.N_STATE):
            state[n, c] = at_rest[r, R_STATE + c]
        for a in range(3):
            torque[n, a] = at_rest[r, R_TORQUE + a]
            tensions[n, a] = at_rest[r, R_TENSIONS + a]
            slack[n, a] = False
            force[n, a] = 0.0
        if out.shape[0] > 0:
            reset_result_row(n, state, tensions, out, flags)
            rewards[n] = 0.0
            ends[0, n] = False
            ends[1, n] = False
        if obs.shape[0] > 0:
            observe(
                n,
                n + 1,
                0,
                state[:, 6:9],
                state[:, 9:12],
                params,
                nominal_row,
                step_index,
                tables,
                table_start,
                ints[S_PREVIEW_STEPS],
                ints[S_PREVIEW_STRIDE],
                high,
                position,
                velocity,
                work,
                stages,
                obs,
                flags[:, _CLIPPED],
            )


def compiled_entry(kernel: Callable[..., Any], *args: Any) -> Callable[..., Any]:
    """The compiled form of ``kernel`` that a call with ``args`` ran, to call it again without
    numba's dispatch: that checks the type of every argument at every call, a large part of a
    one-robot step. Only for arguments of exactly these types (dtype, dimensions, C order): the
    compiled form does not check them. Without numba, or if numba's dispatcher has no such form
    (the call did not run), ``kernel`` itself."""
    try:
        import numba

        signature = tuple(numba.typeof(a) for a in args)
        return kernel.overloads[signature].entry_point  # type: ignore[attr-defined, no-any-return]
    except (ImportError, AttributeError, KeyError):
        return kernel


def load_compiled(kernel: Callable[..., Any], *args: Any) -> None:
    """Make ready the compiled form of ``kernel`` for arguments of the types of ``args``, without
    calling it: loaded from numba's cache (compiled if it is not there), as its first call with
    such arguments would. Nothing without numba."""
    try:
        import numba
    except ImportError:
        return
    compile_form = getattr(kernel, "compile", None)
    if compile_form is not None:
        compile_form(tuple(numba.typeof(a) for a in args))


# One parallel form per kernel, not one generic form taking the kernel as an argument: numba
# does not cache a function that takes another compiled function (it would compile anew in
# every process).
@njit_noalloc_using(physics, references, layout, parallel=True)
def advance_ranges(bounds: NDArray[np.int64], *args: Any) -> None:
    """:func:`advance` on the robot ranges ``bounds[k]`` to ``bounds[k + 1] - 1``, in numba's threads."""
    for k in prange(bounds.shape[0] - 1):
        advance(bounds[k], bounds[k + 1], k, *args)


@njit_noalloc_using(physics, references, layout, parallel=True)
def evaluate_ranges(bounds: NDArray[np.int64], *args: Any) -> None:
    """:func:`evaluate` on the robot ranges ``bounds[k]`` to ``bounds[k + 1] - 1``, in numba's threads."""
    for k in prange(bounds.shape[0] - 1):
        evaluate(bounds[k], bounds[k + 1], k, *args)


@njit_noalloc_using(physics, references, layout, parallel=True)
def observe_ranges(bounds: NDArray[np.int64], *args: Any) -> None:
    """:func:`observe` on the robot ranges ``bounds[k]`` to ``bounds[k + 1] - 1``, in numba's threads."""
    for k in prange(bounds.shape[0] - 1):
        observe(bounds[k], bounds[k + 1], k, *args)


@njit_noalloc_using(physics, references, layout, parallel=True)
def step_robots_ranges(bounds: NDArray[np.int64], actions: FloatArray, *args: Any) -> bool:
    """:func:`step_robots` on the robot ranges ``bounds[k]`` to ``bounds[k + 1] - 1``, in numba's
    threads; False, before anything moves, if any action is not finite."""
    for j in range(actions.shape[0]):
        if not math.isfinite(actions[j]):
            return False
    for k in prange(bounds.shape[0] - 1):
        step_robots(bounds[k], bounds[k + 1], k, actions, *args)
    return True


#: Each kernel of one agent step and its multi-threaded form.
IN_RANGES: dict[Callable[..., Any], Callable[..., Any]] = {
    advance: advance_ranges,
    evaluate: evaluate_ranges,
    observe: observe_ranges,
    step_robots: step_robots_ranges,
}
