"""Bounds in the learning problem: a residual on a bounded PD law, and a cost on the plant's bounds.

The agent of ``rl-bounded`` acts through two pieces, both plain transforms of the observation
so that :class:`cspr_gym.baselines.rl.RLController` applies them outside an env too:

* :class:`BoundedFeedback` (wrapper :class:`BoundedResidualFeedback`): the agent's action in
  [-1, 1]³ times ``limit`` (N) is a force added to a task-space PD law with the reference
  acceleration as feed-forward, ``F = m·p̈_ref + K_p·e + K_d·ė + limit·a``. The tensions that
  give F at the *measured* pose solve Eq. 1 (``V(p)·T = m·g - F``); they are then projected
  onto the box [T_min + margin_low, T_max - margin_high], the Euclidean projection onto the
  feasible tensions (the box is separable, so it is the element-wise clip), and turned into
  torques by Eq. 15 with the reference's motor motion. The commanded tensions never leave the
  bounds, whatever the agent does, and the margin leaves room for the difference between the
  commanded and the plant tensions (friction, payload, the drums' actual acceleration). With a
  zero action the agent is this bounded PD law: training starts from a controller that already
  tracks, and learns what it misses (the unknown payload, friction, the bounds' effect).
* :class:`LogTrackingReward`: the tracking term of the reward on a log scale (training only).
* :class:`PlantBoundsCost`: a cost on the *plant* tensions in the reward,
  ``-w·cost - w_slack·[any cable slack]``, with the env's ``info["cost"]`` (the worst violation
  of [T_min, T_max] by the simulated tensions over the agent step, N). The projection bounds
  what is commanded; only this cost tells the agent what the plant did.

Why these (docs/rl.md has the measured comparison): the projection is a guarantee on the
command at no cost to learning (the agent cannot even try an infeasible command), and it makes
the bounds part of the action space rather than something to be learned from penalties; the
plant cost is a fixed weight rather than a Lagrange multiplier, because a multiplier's own
dynamics need a cost budget and their own tuning, which a 45-minute training budget leaves no
room to find.
"""

from __future__ import annotations

import dataclasses
import importlib
import math
from dataclasses import dataclass
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from cspr_gym import physics, wrappers
from cspr_gym._numba import njit_noalloc_using
from cspr_gym.params import RobotParams, check_non_negative, check_positive
from cspr_gym.wrappers import FloatArray, Residual, ResidualFeedForward, _clip, _finite, _nominal_of, _structure_of

#: How :class:`BoundedFeedback` keeps the commanded tensions feasible: clip each cable's tension
#: (the Euclidean projection onto the box) or scale the feedback force down until they are feasible
#: (keeps the force's direction).
PROJECTIONS = ("clip", "scale")
#: The motor motion of Eq. 15: the reference's (inverse kinematics of p_ref, v_ref, p̈_ref, as the
#: PID and the MPC do), or the one the command gives (of the measured p, v and the acceleration the
#: projected tensions produce).
MOTOR_MOTIONS = ("reference", "measured")


@dataclass(frozen=True)
class BoundedFeedbackOptions:
    """The options of :class:`BoundedFeedback` and of its wrappers (:class:`BoundedResidualFeedback`,
    ``cspr_gym.vec_wrappers.VecBoundedResidualFeedback``), with their defaults;
    :class:`BoundedFeedback` checks their values."""

    #: The force of a full action (N, per axis).
    limit: float = 20.0
    #: Bandwidth ω of the PD law (rad/s): ``K_p = 3mω²``, ``K_d = 3mω``.
    bandwidth: float = 10.0
    #: The commanded tensions stay this far above T_min (N).
    margin_low: float = 1.0
    #: The commanded tensions stay this far below T_max (N).
    margin_high: float = 5.0
    #: How the tensions are kept feasible, one of :data:`PROJECTIONS`.
    projection: str = "clip"
    #: The motor motion of Eq. 15, one of :data:`MOTOR_MOTIONS`.
    motor_motion: str = "reference"
    #: The longest position error the PD law acts on (m).
    error_limit: float = 0.2

    @classmethod
    def of(cls, options: BoundedFeedbackOptions | None = None, **changes: Any) -> BoundedFeedbackOptions:
        """``options`` (default: the defaults) with ``changes`` by field name (a wrapper's keyword
        arguments, e.g. from a hyperparameter file); ValueError for a name that is not an option."""
        names = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(changes) - set(names))
        if unknown:
            raise ValueError(f"unknown bounded-feedback option(s) {unknown}; expected some of {names}")
        if options is not None and not isinstance(options, cls):
            raise ValueError(f"options must be a BoundedFeedbackOptions, got {type(options).__name__}")
        return dataclasses.replace(options or cls(), **changes)


class BoundedFeedback(Residual):
    """Action in [-1, 1]³ → motor torques (N·m): bounded PD law plus the agent's force (see the module).

    Arguments: the nominal robot, the env's ``observation_structure``, and the
    :class:`BoundedFeedbackOptions` (``options``, and/or its fields by name): ``limit`` (N, the
    force of a full action), ``bandwidth`` ω (rad/s) of the PD law, ``K_p = 3mω²``, ``K_d = 3mω``
    (the PID's pole-placement gains without the integral, which the agent supplies from its
    observed integral of the error), the tension margins (N) of the projection, ``projection``
    (one of :data:`PROJECTIONS`), ``motor_motion`` (one of :data:`MOTOR_MOTIONS`) and
    ``error_limit`` (m), the longest position error the PD law acts on.
    """

    def __init__(
        self,
        params: RobotParams,
        observation_structure: dict[str, slice],
        options: BoundedFeedbackOptions | None = None,
        **changes: Any,
    ) -> None:
        opts = BoundedFeedbackOptions.of(options, **changes)
        #: The options (checked).
        self.options = opts
        super().__init__(params, observation_structure, mode="force", limit=opts.limit, bound_tensions=True)
        self.error_limit = check_positive("error_limit", opts.error_limit, "m")
        w = check_positive("bandwidth", opts.bandwidth, "rad/s")
        self.kp, self.kd = 3.0 * params.mass * w**2, 3.0 * params.mass * w
        self.tension_low = params.tension_min + check_non_negative("margin_low", opts.margin_low, "N")
        self.tension_high = params.tension_max - check_non_negative("margin_high", opts.margin_high, "N")
        if self.tension_low >= self.tension_high:
            raise ValueError(f"the margins leave no tensions: [{self.tension_low}, {self.tension_high}] N is empty")
        if opts.projection not in PROJECTIONS:
            raise ValueError(f"projection must be one of {PROJECTIONS}, got {opts.projection!r}")
        if opts.motor_motion not in MOTOR_MOTIONS:
            raise ValueError(f"motor_motion must be one of {MOTOR_MOTIONS}, got {opts.motor_motion!r}")
        self.projection = opts.projection
        self.motor_motion = opts.motor_motion
        s = observation_structure
        names = ("position", "velocity", "reference_position", "reference_velocity", "reference_acceleration")
        self._columns = np.array([s[name].start for name in names], dtype=np.int64)
        self._gains = np.array([self.kp, self.kd, self.error_limit, self.limit])
        self._packed = physics.pack_params(params)

    def torques(self, observation: NDArray[Any], action: NDArray[Any]) -> tuple[FloatArray, FloatArray]:
        """(bounded PD law, agent's correction) motor torques (N·m) for one raw observation and one
        action in [-1, 1]³, or for (N, ·) rows of both; the command is their sum.

        Compiled (:func:`_feedback_rows`, :func:`_projected_rows`, Eq. 15's kernel) around one
        LAPACK solve of Eq. 1 for the PD law's force and the agent's, with numpy's arithmetic,
        operation for operation (tests/test_vec_wrappers.py compares it with the numpy expressions)."""
        obs = _float_rows(observation)
        evaluated = self._evaluate(obs, action)
        assert evaluated is not None  # the actions are not checked
        base, correction, _ = evaluated
        shape = obs.shape[:-1] + (3,)
        return base.reshape(shape), correction.reshape(shape)

    def command(self, observation: NDArray[Any], action: NDArray[Any]) -> tuple[NDArray[np.float32], FloatArray]:
        """The commanded torques as the wrappers send them, ``float32(base + correction)`` (N·m),
        and the correction (see :meth:`torques`), computed together."""
        obs = _float_rows(observation)
        evaluated = self._evaluate(obs, action)
        assert evaluated is not None  # the actions are not checked
        _, correction, command = evaluated
        shape = obs.shape[:-1] + (3,)
        return command.reshape(shape), correction.reshape(shape)

    def finite_command(
        self, observation: NDArray[Any], action: NDArray[Any]
    ) -> tuple[NDArray[np.float32], FloatArray] | None:
        """:meth:`command`, or None if an action is not finite (checked in the law's kernel, with
        nothing computed after the check; :meth:`Residual.finite_command`)."""
        obs = _float_rows(observation)
        evaluated = self._evaluate(obs, action, check_actions=True)
        if evaluated is None:
            return None
        shape = obs.shape[:-1] + (3,)
        return evaluated[2].reshape(shape), evaluated[1].reshape(shape)

    def _work(self, k: int) -> tuple[FloatArray, ...]:
        """Scratch arrays of :meth:`_evaluate` for k rows, allocated once per k (nothing returned
        lives in them), then V (the transposed view of the unit vectors: V's columns are the
        unit vectors, as physics.structure_matrix lays them out; numpy's matmul rounds differently
        for another memory layout) and the forces as the solve's (2, k, 3, 1) right-hand sides."""
        work = self.__dict__.setdefault("_scratch", {})
        if k not in work:
            shapes = ((k, 3, 3), (k, 3), (2, k, 3), (k, 3), (k, 3), (k, 3), (8, 3), (2, k, 3))
            arrays = tuple(np.empty(shape) for shape in shapes)
            work[k] = (*arrays, arrays[0].swapaxes(-1, -2), arrays[2][..., None])
        return work[k]  # type: ignore[no-any-return]

    def _evaluate(
        self, obs: NDArray[np.floating[Any]], action: NDArray[Any], check_actions: bool = False
    ) -> tuple[FloatArray, FloatArray, NDArray[np.float32]] | None:
        """(base, correction, float32 command) torques (N·m) as (k, 3) rows for the observation
        rows (float32 or float64: the kernels read each entry as float64); with
        ``check_actions``, None if an action is not finite."""
        rows = obs if obs.ndim == 2 and obs.flags.c_contiguous else np.ascontiguousarray(obs.reshape(-1, obs.shape[-1]))
        k = rows.shape[0]
        actions = np.asarray(action, dtype=np.float64)
        if actions.shape != (k, 3) or not actions.flags.c_contiguous:
            actions = np.ascontiguousarray(actions.reshape(k, 3))
        units, feedforward, forces, pose, speed, accel, scratch, tensions, matrix, rhs = self._work(k)
        outputs = (units, feedforward, forces, pose, speed, accel, scratch)
        status = _feedback_rows(rows, actions, self._columns, self._gains, self._packed, *outputs, check_actions)
        if status == _ACTION_NOT_FINITE:
            return None
        if status == _SINGULAR:
            raise np.linalg.LinAlgError("Singular matrix: the structure matrix V(p) is singular")
        extra = _solve(matrix, rhs)  # V·ΔT = -F (Eq. 1)
        base, correction, command = np.empty((k, 3)), np.empty((k, 3)), np.empty((k, 3), dtype=np.float32)
        clip = self.projection == "clip"
        if self.motor_motion == "reference":  # Eq. 15 with the reference's motor motion
            status = _reference_torques_rows(
                feedforward, extra, self.tension_low, self.tension_high, clip, rows, self._columns, accel,
                self._packed, tensions, base, correction, command, pose, speed, scratch,
            )  # fmt: skip
            if not status:
                raise ValueError(f"tensions must be finite, got {tensions!r}")
            return base, correction, command
        _projected_rows(feedforward, extra, self.tension_low, self.tension_high, clip, tensions)
        if not np.all(np.isfinite(tensions)):  # e.g. an infinite speed reading: as physics.motion_torques says
            raise ValueError(f"tensions must be finite, got {tensions!r}")
        # Eq. 15 with the acceleration these tensions give at p: m·p̈ = m·g - V·T (Eq. 1)
        accel2 = np.concatenate(
            [accel - (matrix @ (t - feedforward)[..., None])[..., 0] / self.params.mass for t in tensions]
        )
        pose2, speed2 = np.concatenate([pose, pose]), np.concatenate([speed, speed])
        out = np.empty((2 * k, 3))
        physics.motion_torques_rows(tensions.reshape(2 * k, 3), pose2, speed2, accel2, self._packed, out, scratch[:4])
        base[:], correction[:] = out[:k], out[k:] - out[:k]
        command[:] = base + correction
        return base, correction, command


def _float_rows(observation: NDArray[Any]) -> NDArray[np.floating[Any]]:
    """The observation as float32 (as the env gives it: the kernels read each entry as float64,
    which is exact) or float64 (anything else, converted as ``numpy.asarray`` converts it)."""
    obs = np.asarray(observation)
    return obs if obs.dtype == np.float32 or obs.dtype == np.float64 else obs.astype(np.float64)


def _solve(matrix: FloatArray, rhs: FloatArray) -> FloatArray:
    """``numpy.linalg.solve(matrix, rhs)[..., 0]`` (``rhs``: stacked (3, 1) right-hand sides):
    numpy's LAPACK solve of each stacked system under numpy's error handling (LinAlgError where
    LAPACK flags a singular system), without numpy's Python checks (the shapes and the dtype are
    right by construction)."""
    if _SOLVE is None:
        return np.asarray(np.linalg.solve(matrix, rhs)[..., 0], dtype=np.float64)
    if _ERRORS_VARIABLE is None:
        with np.errstate(call=_singular, invalid="call", over="ignore", divide="ignore", under="ignore"):
            return _SOLVE(matrix, rhs, signature="dd->d")[..., 0]  # type: ignore[no-any-return]
    token = _ERRORS_VARIABLE.set(_SOLVE_ERRORS)  # numpy.errstate(call=_singular, invalid="call", ...)
    try:
        return _SOLVE(matrix, rhs, signature="dd->d")[..., 0]  # type: ignore[no-any-return]
    finally:
        _ERRORS_VARIABLE.reset(token)


def _singular(err: str, flag: int) -> None:
    raise np.linalg.LinAlgError("Singular matrix")


#: numpy's gufunc behind ``numpy.linalg.solve`` (a private module: None if it moved).
_SOLVE = getattr(getattr(np.linalg, "_umath_linalg", None), "solve", None)
#: A status of :func:`_feedback_rows`: a feed-forward tension is not finite (V(p) singular).
_SINGULAR = 1
#: A status of :func:`_feedback_rows`: an action is not finite.
_ACTION_NOT_FINITE = 2


def _solve_errors() -> tuple[Any, Any]:
    """The error state of :func:`_solve` (numpy's object) made once, and the context variable
    ``numpy.errstate`` sets: what ``errstate.__enter__`` does at every call, without its Python
    (a private part of numpy: (None, None) if it moved, and :func:`_solve` then uses
    ``numpy.errstate``)."""
    try:
        config: Any = importlib.import_module("numpy._core._ufunc_config")
        errors = config._make_extobj(call=_singular, invalid="call", over="ignore", divide="ignore", under="ignore")
        return config._extobj_contextvar, errors
    except (ImportError, AttributeError, TypeError, ValueError):
        return None, None


_ERRORS_VARIABLE, _SOLVE_ERRORS = _solve_errors()


@njit_noalloc_using(physics, wrappers)
def _feedback_rows(
    obs: NDArray[np.floating[Any]],
    actions: FloatArray,
    columns: NDArray[np.int64],
    gains: FloatArray,
    prm: FloatArray,
    units: FloatArray,
    feedforward: FloatArray,
    forces: FloatArray,
    pose: FloatArray,
    velocity: FloatArray,
    accel: FloatArray,
    scratch: FloatArray,
    check_actions: bool,
) -> int:
    """Per row n of raw observations (float32 or float64, each entry read as float64): the
    negated forces (N) of the PD law alone (``forces[0, n]``) and with the agent's action
    (``forces[1, n]``), the unit vectors ``units[n, i]`` from anchor i to the mass (the columns
    of the structure matrix V) and the feed-forward tensions (Eq. 1, N) at the measured pose
    (the reference's for a reading that is not finite), that pose and velocity in ``pose[n]``,
    ``velocity[n]``, and the reference acceleration in ``accel[n]``; ``scratch``: 8 rows. False
    if a feed-forward tension is not finite (V(p) singular). Returns :data:`_SINGULAR` if a
    feed-forward tension is not finite (V(p) singular), with ``check_actions``
    :data:`_ACTION_NOT_FINITE` (before anything is computed) if an action is not finite, else 0.

    ``columns``: where position, velocity, reference position, velocity and acceleration start
    in a row; ``gains``: K_p, K_d, the error limit (m), the force of a full action (N).
    """
    cp, cv, crp, crv, cra = columns[0], columns[1], columns[2], columns[3], columns[4]
    kp, kd, error_limit, limit = gains[0], gains[1], gains[2], gains[3]
    if check_actions:
        for n in range(actions.shape[0]):
            for i in range(3):
                if not math.isfinite(actions[n, i]):
                    return _ACTION_NOT_FINITE
    for n in range(obs.shape[0]):
        for i in range(3):
            forces[0, n, i] = _finite(np.float64(obs[n, crp + i]) - np.float64(obs[n, cp + i]))  # the error, for now
        e0, e1, e2 = forces[0, n, 0], forces[0, n, 1], forces[0, n, 2]
        # a far target is approached at about ω·e_max: the error limited in length, keeping its direction
        factor = min(1.0, error_limit / max(math.sqrt((e0 * e0 + e1 * e1) + e2 * e2), 1e-12))
        finite = True
        for i in range(3):
            finite = finite and math.isfinite(obs[n, cp + i]) and math.isfinite(obs[n, cv + i])
        for i in range(3):
            velocity_error = _finite(np.float64(obs[n, crv + i]) - np.float64(obs[n, cv + i]))
            feedback = kp * (forces[0, n, i] * factor) + kd * velocity_error
            forces[0, n, i] = -feedback
            forces[1, n, i] = -(feedback + limit * _clip(actions[n, i], -1.0, 1.0))
            # a reading forward kinematics could not resolve (a slack cable): act at the reference
            pose[n, i] = np.float64(obs[n, cp + i]) if finite else np.float64(obs[n, crp + i])
            velocity[n, i] = np.float64(obs[n, cv + i]) if finite else np.float64(obs[n, crv + i])
            accel[n, i] = np.float64(obs[n, cra + i])
        for i in range(3):  # u_i, as physics.cable_geometry computes it
            dx = pose[n, 0] - prm[physics.P_ANCHOR_1 + 3 * i]
            dy = pose[n, 1] - prm[physics.P_ANCHOR_1 + 3 * i + 1]
            dz = pose[n, 2] - prm[physics.P_ANCHOR_1 + 3 * i + 2]
            length = math.sqrt((dx * dx + dy * dy) + dz * dz)
            units[n, i, 0], units[n, i, 1], units[n, i, 2] = dx / length, dy / length, dz / length
    physics._inverse_dynamics_rows(pose, accel, prm, feedforward, scratch)  # Eq. 1
    for n in range(obs.shape[0]):
        for i in range(3):
            if not math.isfinite(feedforward[n, i]):
                return _SINGULAR
    return 0


@njit_noalloc_using(wrappers)
def _projected_rows(
    feedforward: FloatArray, extra: FloatArray, low: float, high: float, clip: bool, tensions: FloatArray
) -> None:
    """``tensions[j, n]``: feed-forward plus extra tensions (N) of row n, projected onto [low, high]:
    clipped cable by cable (``clip``), or the extra scaled down by the largest factor in [0, 1]
    that keeps every cable inside, the feed-forward clipped first."""
    for j in range(extra.shape[0]):
        for n in range(extra.shape[1]):
            if clip:
                for i in range(3):
                    tensions[j, n, i] = _clip(feedforward[n, i] + extra[j, n, i], low, high)
                continue
            room = math.inf
            for i in range(3):
                start, x = _clip(feedforward[n, i], low, high), extra[j, n, i]
                r = (high - start) / x if x > 0.0 else ((low - start) / x if x < 0.0 else math.inf)
                room = r if (r != r or r < room) else room  # numpy's min: NaN wins
            scale = _clip(room, 0.0, 1.0)
            for i in range(3):
                start = _clip(feedforward[n, i], low, high)
                tensions[j, n, i] = _clip(start + scale * extra[j, n, i], low, high)


@njit_noalloc_using(physics, wrappers)
def _reference_torques_rows(
    feedforward: FloatArray,
    extra: FloatArray,
    low: float,
    high: float,
    clip: bool,
    obs: NDArray[np.floating[Any]],
    columns: NDArray[np.int64],
    accel: FloatArray,
    prm: FloatArray,
    tensions: FloatArray,
    base: FloatArray,
    correction: FloatArray,
    command: NDArray[np.float32],
    pose: FloatArray,
    velocity: FloatArray,
    scratch: FloatArray,
) -> bool:
    """Row n: the projected tensions (:func:`_projected_rows`) of the PD law alone and with the
    agent's force into ``tensions[0, n]``, ``tensions[1, n]``, then Eq. 15 with the reference's
    motor motion (the reference position and velocity of observation row n, the acceleration
    ``accel[n]``): the PD law's torques ``base[n]`` (N·m), the agent's ``correction[n]`` (the
    difference) and their sum as float32, ``command[n]``; the reference's pose and velocity are
    copied to ``pose[n]``, ``velocity[n]``; ``scratch``: 4 rows. False, with
    nothing after the tensions written, if a tension is not finite (an infinite speed reading).

    The arithmetic of :func:`cspr_gym.physics.motion_torques_rows` on both sets of tensions, and
    of numpy's subtraction, sum and float32 cast: the same bits."""
    _projected_rows(feedforward, extra, low, high, clip, tensions)
    k = obs.shape[0]
    for j in range(2):
        for n in range(k):
            for i in range(3):
                if not math.isfinite(tensions[j, n, i]):
                    return False
    crp, crv = columns[2], columns[3]
    for n in range(k):
        for i in range(3):
            pose[n, i] = np.float64(obs[n, crp + i])
            velocity[n, i] = np.float64(obs[n, crv + i])
        physics._geometry(pose, n, prm, scratch, 0)
        for i in range(3):
            _, speed, acceleration = physics._motor_motion(velocity, accel, n, prm, scratch, i)
            torque = physics._motor_torque(i, tensions[0, n, i], speed, acceleration, prm)
            extra_torque = physics._motor_torque(i, tensions[1, n, i], speed, acceleration, prm) - torque
            base[n, i], correction[n, i] = torque, extra_torque
            command[n, i] = torque + extra_torque
    return True


class BoundedResidualFeedback(ResidualFeedForward):
    """The agent corrects a bounded PD law (:class:`BoundedFeedback`) instead of commanding torques.

    Action: `Box(-1, 1, (3,), float32)`, a force of up to ``limit`` N per axis; the commanded
    tensions stay in [T_min + margin_low, T_max - margin_high]. Observations, rewards and
    ``info`` pass through; ``info["residual_torque"]`` is the agent's part of the torques (N·m).
    Wrap it directly around the env (it needs the raw observation). Arguments: the
    :class:`BoundedFeedbackOptions` (``options``, and/or its fields by name, as a hyperparameter
    file's ``env_wrapper`` gives them).
    """

    def __init__(
        self,
        env: gym.Env[NDArray[np.float32], NDArray[np.float32]],
        options: BoundedFeedbackOptions | None = None,
        **changes: Any,
    ) -> None:
        opts = BoundedFeedbackOptions.of(options, **changes)
        super().__init__(env, mode="force", limit=opts.limit)
        self.residual = BoundedFeedback(_nominal_of(env), _structure_of(env), opts)


class PlantBoundsCost(gym.Wrapper[Any, Any, Any, Any]):
    """Subtract ``weight``·``info["cost"]`` (N outside [T_min, T_max], plant tensions) and
    ``slack_penalty`` if a cable went slack during the step from the reward. For training only."""

    def __init__(
        self, env: gym.Env[Any, Any], weight: float = 0.5, slack_penalty: float = 1.0, relative: bool = False
    ) -> None:
        super().__init__(env)
        self.weight = check_non_negative("weight", weight, "reward per N")
        self.slack_penalty = check_non_negative("slack_penalty", slack_penalty, "reward")
        #: Charge the difference from the base controller's (``info["baseline"]``, see LogTrackingReward).
        self.relative = bool(relative)

    def _charge(self, terms: dict[str, Any]) -> float:
        return self.weight * float(terms["cost"]) + self.slack_penalty * float(np.any(terms["slack"]))

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """Step the env and charge the plant's bound violation and slack."""
        obs, reward, terminated, truncated, info = self.env.step(action)
        charge = self._charge(info)
        base = info.get("baseline") if self.relative else None
        if base is not None:
            charge -= self._charge(base)
        return obs, float(reward) - charge, terminated, truncated, info


class LogTrackingReward(gym.Wrapper[Any, Any, Any, Any]):
    """Replace the env's tracking term ``-w_tracking·|e|`` by ``-weight·log(1 + |e|/scale)``.

    The training paths mix smooth ones (millimetre errors) with steps and paths that need more
    than the bounds allow (decimetre errors). A term linear in |e| lets the large errors decide
    what the agent learns; the logarithm makes 1 → 10 mm count as much as 10 → 100 mm, so the
    precision on the smooth paths is not traded for a little less error where no controller can
    track. The env's tension and torque-change terms stay. With ``contour_weight`` > 0 the
    contour error |e_c| (m, the distance to the path, what the leaderboard ranks) adds
    ``-contour_weight·log(1 + |e_c|/scale)``: the tracking term alone also charges a lag along the
    path, which the contour error does not. For training only.

    With ``relative`` the reward is the difference from the same reward of the base controller
    alone on the same path and world (``info["baseline"]``, from a wrapper that runs it, e.g. the
    MPC residual's ``MPCResidualFeedback(baseline=True)`` in the baselines): the agent's actions do
    not change the base's reward, so the best policy is the same, but the return no longer carries
    how hard the path is, which the value function cannot see coming.
    """

    def __init__(
        self,
        env: gym.Env[Any, Any],
        weight: float = 0.2,
        scale: float = 1e-3,
        contour_weight: float = 0.0,
        relative: bool = False,
    ) -> None:
        super().__init__(env)
        self.weight = check_non_negative("weight", weight, "reward")
        self.scale = check_positive("scale", scale, "m")
        self.contour_weight = check_non_negative("contour_weight", contour_weight, "reward")
        self.relative = bool(relative)

    def _shaped(self, terms: dict[str, Any], reward: float) -> float:
        error = float(terms["tracking_error"])
        if not math.isfinite(error):
            return reward
        shaped = reward - float(terms["reward_tracking"]) - self.weight * math.log1p(error / self.scale)
        if self.contour_weight > 0.0:
            contour = float(terms["contour_error"])
            shaped -= self.contour_weight * math.log1p(contour / self.scale) if math.isfinite(contour) else 0.0
        return shaped

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """Step the env; swap the tracking term."""
        obs, reward, terminated, truncated, info = self.env.step(action)
        shaped = self._shaped(info, float(reward))
        base = info.get("baseline") if self.relative else None
        if base is not None and math.isfinite(shaped):
            shaped -= self._shaped(base, float(base["reward"]))
        return obs, shaped, terminated, truncated, info
