"""The compiled kernels of one agent step of N robots, and the reward.

:class:`~cspr_gym.envs.simulation.Simulation` calls them for robots ``lo`` to ``hi - 1`` (all
of them in one call, or contiguous ranges in numba's threads through their ``*_ranges`` forms):
:func:`command` saturates the actions, :func:`advance` runs the physics
(:func:`cspr_gym.physics.step_robot`), :func:`evaluate` the clock, errors, :func:`reward` and
end flags, :func:`observe` the observation. They write into the columns of
:mod:`cspr_gym.envs.layout` and allocate nothing.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cspr_gym import physics, references
from cspr_gym._numba import njit_noalloc, njit_noalloc_using, prange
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


@njit_noalloc_using(physics, references, layout)
def advance(
    lo: int,
    hi: int,
    thread: int,
    state: FloatArray,
    acting: FloatArray,
    force: FloatArray,
    packed: FloatArray,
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
    torques ``acting`` (N·m) and external forces ``force`` (N) (:func:`physics.step_robot`); the
    worst tension violation (N outside [t_min, t_max]) and any slack are accumulated in ``out``/``flags``.
    ``work[thread]`` and ``stages[thread]`` are this thread's scratch."""
    w = work[thread]
    s = stages[thread]
    for n in range(lo, hi):
        torque = acting[n]
        f = force[n]
        prm = packed[n]
        known = -1  # later periods reuse the derivative the last one ended with (same torque and force)
        for _ in range(periods):
            known = physics.step_robot(state, n, torque, f, prm, dt, substeps, tensions, slack, w, s, known)
            for i in range(3):
                t = tensions[n, i]
                v = _maximum(t_min - t, 0.0) + _maximum(t - t_max, 0.0)
                out[n, _VIOLATION + i] = _maximum(out[n, _VIOLATION + i], v)
                flags[n, _SLACK + i] |= slack[n, i]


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
    nominal: FloatArray,
    step_index: NDArray[np.int64],
    tables: FloatArray,
    table_start: NDArray[np.int64],
    preview_steps: int,
    preview_stride: int,
    high: NDArray[np.float32],
    pos: FloatArray,
    vel: FloatArray,
    work: FloatArray,
    obs: NDArray[np.float32],
    clipped: NDArray[np.bool_],
) -> None:
    """The flat observations of robots ``lo`` to ``hi - 1`` (see ``observation_structure``): the
    pose from the encoder readings ``angles``/``speeds`` through the nominal robot's forward
    kinematics, the readings, the reference now and its preview. A value outside the Box (e.g.
    the forward kinematics of a slack cable's encoder) is clipped to it, NaN read as 0, and
    ``clipped[n]`` says so. ``work[thread]`` is this thread's scratch."""
    w = work[thread]
    for n in range(lo, hi):
        clipped[n] = False
        physics.encoder_pose(angles, speeds, nominal, n, pos, vel, w)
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


#: Entries of the ``constants`` (float) and ``settings`` (int) arrays of :func:`step_robots`.
C_TORQUE_LIMIT, C_CONTROL_PERIOD, C_TENSION_MIN, C_TENSION_MAX, C_AGENT_PERIOD = 0, 1, 2, 3, 4
S_SUBSTEPS, S_PERIODS, S_PREVIEW_STEPS, S_PREVIEW_STRIDE = 0, 1, 2, 3


@njit_noalloc_using(physics, references, layout)
def step_robots(
    lo: int,
    hi: int,
    thread: int,
    actions: FloatArray,
    constants: FloatArray,
    settings: NDArray[np.int64],
    torque: FloatArray,
    previous: FloatArray,
    state: FloatArray,
    force: FloatArray,
    packed: FloatArray,
    tensions: FloatArray,
    slack: BoolArray,
    step_index: NDArray[np.int64],
    n_steps: NDArray[np.int64],
    table_start: NDArray[np.int64],
    path_start: NDArray[np.int64],
    path_vertices: NDArray[np.int64],
    path_hint: NDArray[np.int64],
    tables: FloatArray,
    paths: FloatArray,
    bounds: FloatArray,
    weights: FloatArray,
    nominal: FloatArray,
    high: NDArray[np.float32],
    pose: FloatArray,
    work: FloatArray,
    stages: FloatArray,
    out: FloatArray,
    flags: BoolArray,
    obs: NDArray[np.float32],
    clipped: NDArray[np.bool_],
) -> bool:
    """A whole agent step of robots ``lo`` to ``hi - 1`` in one call, when nothing happens between
    the control periods (no delays, disturbances or sensor models): :func:`command` (``torque``,
    the commanded torques, updated in place; the last ones copied to ``previous``), then
    :func:`advance`, :func:`evaluate` and :func:`observe` with the true encoder readings, exactly
    as the separate calls do. False, before anything moves, if an action is not finite.
    ``constants`` and ``settings`` hold the scalars at the ``C_*`` and ``S_*`` entries."""
    for n in range(lo, hi):
        for i in range(3):
            if not math.isfinite(actions[n, i]):
                return False
    limit = constants[C_TORQUE_LIMIT]
    for n in range(lo, hi):
        for i in range(3):
            a = actions[n, i]
            c = min(max(a, -limit), limit)
            previous[n, i] = torque[n, i]
            torque[n, i] = c
            flags[n, _SATURATED + i] = c != a
    advance(
        lo,
        hi,
        thread,
        state,
        torque,
        force,
        packed,
        constants[C_CONTROL_PERIOD],
        settings[S_SUBSTEPS],
        settings[S_PERIODS],
        constants[C_TENSION_MIN],
        constants[C_TENSION_MAX],
        tensions,
        slack,
        out,
        flags,
        work,
        stages,
    )
    evaluate(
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
        bounds,
        weights,
        constants[C_AGENT_PERIOD],
        out,
        flags,
    )
    observe(
        lo,
        hi,
        thread,
        state[:, 6:9],
        state[:, 9:12],
        nominal,
        step_index,
        tables,
        table_start,
        settings[S_PREVIEW_STEPS],
        settings[S_PREVIEW_STRIDE],
        high,
        pose[0],
        pose[1],
        work,
        obs,
        clipped,
    )
    return True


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
    for n in range(actions.shape[0]):
        for i in range(3):
            if not math.isfinite(actions[n, i]):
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
