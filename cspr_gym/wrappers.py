"""Gymnasium wrappers that help an RL agent learn on ``CSPR-v0``; each is documented and optional.

The transforms live in small plain classes (:class:`TrackingFeatures`, :class:`Residual`) that
both the wrappers (during training) and :class:`baselines.rl.RLController` (at deployment, on
raw observations) call, so an agent sees exactly the same inputs and outputs in both places.

- :class:`ResidualFeedForward`: the agent's action in [-1, 1]³ is a *correction* added to the
  nominal model's full inverse-dynamics feed-forward torques of the reference
  (:func:`cspr_gym.physics.feedforward_torques`: tensions by Eq. 1, torques by Eq. 15). The
  correction is either a task-space force on the mass (N, mapped to tensions through the
  structure matrix at the reference pose) or motor torques (N·m).
- :class:`TrackingErrorObservation`: replaces the observation by the tracking error p_ref - p,
  the velocity error, the integral of the tracking error (clamped: anti-windup), and chosen raw
  blocks (by default the measured position and the reference acceleration).
- :class:`AliveBonus`: a constant reward per step while the episode lasts and a penalty when it
  terminates, so that leaving the workspace is never the best the agent can do under the env's
  all-negative reward.

For plain torque actions use ``gymnasium.wrappers.RescaleAction(env, -1.0, 1.0)``; for
observation normalization use SB3's ``VecNormalize`` (saved with the model).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from cspr_gym import physics
from cspr_gym._numba import njit_noalloc
from cspr_gym.params import RobotParams, check_positive
from cspr_gym.references import Reference

FloatArray = NDArray[np.float64]

#: Bound of the raw blocks kept in the features (their SI units); far beyond anything physical.
_KEEP_LIMIT = 1e4
#: Action modes of :class:`Residual`: a task-space force on the mass (N) or motor torques (N·m).
RESIDUAL_MODES = ("force", "torque")


def _structure_of(env: gym.Env[Any, Any]) -> dict[str, slice]:
    structure = getattr(env.unwrapped, "observation_structure", None)
    if not isinstance(structure, dict):
        raise ValueError("the wrapped env must provide observation_structure (a CSPR-v0 env)")
    return dict(structure)


def _nominal_of(env: gym.Env[Any, Any]) -> RobotParams:
    params = getattr(env.unwrapped, "nominal_params", None)
    if not isinstance(params, RobotParams):
        raise ValueError("the wrapped env must provide nominal_params (a CSPR-v0 env)")
    return params


# --- residual action ------------------------------------------------------------------------


class Residual:
    """Action in [-1, 1]³ → motor torques (N·m): nominal feed-forward plus a bounded correction.

    ``mode="force"``: the action times ``limit`` (N) is an extra force ΔF on the mass; the extra
    tensions solve -V·ΔT = ΔF (Eq. 1, V the nominal structure matrix at the reference pose)
    and the extra torques are r·ΔT (Eq. 15's tension term). ``mode="torque"``: the action times
    ``limit`` (N·m) is added to the torques directly (ΔT = ΔC/r). With ``bound_tensions`` the
    extra tensions are clipped so that the commanded tensions of the nominal model, feed-forward
    T_ff plus ΔT, stay in [T_min, T_max] (the constraint the paper's MPC enforces); the agent
    then cannot command a cable slack. Uses only the observation and the nominal robot, so a
    controller can apply it outside an env.
    """

    def __init__(
        self,
        params: RobotParams,
        observation_structure: dict[str, slice],
        mode: str = "force",
        limit: float = 10.0,
        bound_tensions: bool = True,
    ) -> None:
        if mode not in RESIDUAL_MODES:
            raise ValueError(f"residual mode must be one of {RESIDUAL_MODES}, got {mode!r}")
        unit = "N" if mode == "force" else "N·m"
        self.limit = check_positive("residual limit", limit, unit)
        self.mode = mode
        self.bound_tensions = bool(bound_tensions)
        self.params = params
        self.structure = observation_structure
        self.radius = np.asarray(params.drum_radius, dtype=float)

    def torques(self, observation: NDArray[Any], action: NDArray[Any]) -> tuple[FloatArray, FloatArray]:
        """(feed-forward, correction) motor torques (N·m) for one raw observation and one action in
        [-1, 1]³, or for (N, ·) rows of both (a batch of robots, row by row the same numbers); the
        command is their sum."""
        obs = np.asarray(observation, dtype=np.float64)
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(obs.shape[:-1] + (3,)), -1.0, 1.0)
        s = self.structure
        p = obs[..., s["reference_position"]]
        v, acc = obs[..., s["reference_velocity"]], obs[..., s["reference_acceleration"]]
        t_ff, torque = physics.feedforward(p, v, acc, self.params)  # Eq. 1, Eq. 15
        if self.mode == "torque":
            extra_tensions = self.limit * a / self.radius
        else:
            # the structure matrix at the reference pose: always inside the workspace and well
            # conditioned, unlike the measured pose of a robot that went astray
            matrix = physics.structure_matrix(p, self.params)
            extra_tensions = np.linalg.solve(matrix, (-self.limit * a)[..., None])[..., 0]  # Eq. 1
        if self.bound_tensions:
            extra_tensions = np.clip(extra_tensions, self.params.tension_min - t_ff, self.params.tension_max - t_ff)
        return torque, self.radius * extra_tensions  # r·ΔT (Eq. 15)

    def command(self, observation: NDArray[Any], action: NDArray[Any]) -> tuple[NDArray[np.float32], FloatArray]:
        """The commanded torques as the wrappers send them, ``float32(feed-forward + correction)``
        (N·m), and the correction (see :meth:`torques`)."""
        feedforward, correction = self.torques(observation, action)
        return (feedforward + correction).astype(np.float32), correction

    def finite_command(
        self, observation: NDArray[Any], action: NDArray[Any]
    ) -> tuple[NDArray[np.float32], FloatArray] | None:
        """:meth:`command`, or None (nothing computed) if an action is not finite."""
        if not np.isfinite(action).all():
            return None
        return self.command(observation, action)


class ResidualFeedForward(gym.Wrapper[NDArray[np.float32], NDArray[np.float32], NDArray[np.float32], Any]):
    """The agent corrects the nominal inverse-dynamics feed-forward instead of commanding raw torques.

    Action: `Box(-1, 1, (3,), float32)`, scaled by ``limit`` (N for ``mode="force"``, N·m for
    ``mode="torque"``) and added to :func:`cspr_gym.physics.feedforward_torques` of the reference
    in the observation (see :class:`Residual`); with ``bound_tensions`` the correction keeps the
    nominal commanded tensions in [T_min, T_max]. The env saturates the sum at its torque limit.
    Observations, rewards and ``info`` pass through unchanged; ``info["residual_torque"]`` is the
    correction actually added (N·m). With a zero action the agent *is* the feed-forward controller,
    so it starts from a working controller and learns the feedback that the model misses.
    Wrap it directly around the env (it needs the raw observation).
    """

    def __init__(
        self,
        env: gym.Env[NDArray[np.float32], NDArray[np.float32]],
        mode: str = "force",
        limit: float = 10.0,
        bound_tensions: bool = True,
    ):
        super().__init__(env)
        self.residual = Residual(_nominal_of(env), _structure_of(env), mode, limit, bound_tensions)
        self.action_space = spaces.Box(-1.0, 1.0, (3,), dtype=np.float32)
        self._last_obs: NDArray[np.float32] | None = None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[NDArray[np.float32], dict[str, Any]]:
        """Reset the env and remember the observation the next action is based on."""
        obs, info = self.env.reset(seed=seed, options=options)
        self._last_obs = obs
        return obs, info

    def step(
        self, action: NDArray[np.float32]
    ) -> tuple[NDArray[np.float32], SupportsFloat, bool, bool, dict[str, Any]]:
        """Apply feed-forward + correction; ValueError for a non-finite or misshapen action."""
        if self._last_obs is None:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(action, dtype=np.float64)
        if a.size != 3 or not np.all(np.isfinite(a)):
            raise ValueError(f"action must be 3 finite numbers in [-1, 1], got {a.tolist()}")
        command, correction = self.residual.command(self._last_obs, a)
        obs, reward, terminated, truncated, info = self.env.step(command)
        info["residual_torque"] = correction
        self._last_obs = obs
        return obs, reward, terminated, truncated, info


# --- tracking-error observation -------------------------------------------------------------


@dataclass(frozen=True)
class FeatureOptions:
    """The options of :class:`TrackingFeatures` and of the wrappers that build it
    (:class:`TrackingErrorObservation`, ``cspr_gym.vec_wrappers.VecTrackingErrorObservation``,
    the RL controller), with their defaults; :class:`TrackingFeatures` checks their values."""

    #: Add the integral of the tracking error (m·s).
    integral: bool = True
    #: Raw observation blocks appended as they are.
    keep: Sequence[str] = ("position", "reference_acceleration")
    #: Clip of the tracking error (m).
    error_limit: float = 0.05
    #: Clip of the velocity error (m/s).
    velocity_error_limit: float = 0.5
    #: Clip of the integral (m·s): anti-windup.
    integral_limit: float = 0.01
    #: (r_e, r_v, r_i) of the symlog compression (m, m/s, m·s), or None for none.
    resolution: Sequence[float] | None = None

    @classmethod
    def from_dict(cls, options: dict[str, Any]) -> FeatureOptions:
        """The options given by name; ValueError for a name that is not an option."""
        names = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(options) - set(names))
        if unknown:
            raise ValueError(f"unknown tracking-feature option(s) {unknown}; expected some of {names}")
        return cls(**options)


class TrackingFeatures:
    """Raw ``CSPR-v0`` observations → the agent's features, with the integral's state.

    Features, in order (see :attr:`structure`): ``error`` p_ref - p (m), ``velocity_error``
    v_ref - v (m/s), ``integral_error`` ∫(p_ref - p) dt (m·s) if ``integral``, then each block of
    ``keep`` from the raw observation. The errors are clipped to ±``error_limit`` and
    ±``velocity_error_limit``, the integral to ±``integral_limit`` (anti-windup), so a far-off
    state (e.g. a step of the reference) looks like a large but familiar one. With
    ``resolution = (r_e, r_v, r_i)`` (m, m/s, m·s) each of the three is then compressed as
    sign(x)·log(1 + |x|/r) ("symlog"): millimetre errors stay visible next to decimetre ones,
    which a linear scaling (or ``VecNormalize`` alone, whose statistics the early large errors
    dominate) hides. ``dt`` is the agent period (s), the time between two calls.

    ``num_envs``: None for one robot (an observation is a vector), else the number of robots of
    a batch (observations are rows; each robot has its own integral, and ``rows`` selects some).
    ``options``: the fields of :class:`FeatureOptions` (``integral``, ``keep``, ``error_limit``,
    ``velocity_error_limit``, ``integral_limit``, ``resolution``), its defaults for those not given.
    """

    def __init__(
        self, observation_structure: dict[str, slice], dt: float, num_envs: int | None = None, **options: Any
    ) -> None:
        opts = FeatureOptions.from_dict(options)
        self.dt = check_positive("dt", dt, "s")
        if num_envs is not None and not (isinstance(num_envs, int) and num_envs >= 1):
            raise ValueError(f"num_envs must be None or an integer >= 1, got {num_envs!r}")
        self._shape = (3,) if num_envs is None else (num_envs, 3)
        if opts.resolution is None:
            self.resolution: tuple[float, ...] | None = None
        else:
            if len(opts.resolution) != 3:
                raise ValueError(f"resolution must be 3 numbers (m, m/s, m·s), got {opts.resolution!r}")
            units = ("m", "m/s", "m·s")
            self.resolution = tuple(
                check_positive(f"resolution[{i}]", r, units[i]) for i, r in enumerate(opts.resolution)
            )
        self.error_limit = check_positive("error_limit", opts.error_limit, "m")
        self.velocity_error_limit = check_positive("velocity_error_limit", opts.velocity_error_limit, "m/s")
        self.integral_limit = check_positive("integral_limit", opts.integral_limit, "m·s")
        unknown = [k for k in opts.keep if k not in observation_structure]
        if unknown:
            raise ValueError(
                f"keep lists unknown observation blocks {unknown}; available: {sorted(observation_structure)}"
            )
        self.source = dict(observation_structure)
        self.integral = bool(opts.integral)
        self.keep = tuple(opts.keep)
        blocks = [("error", 3), ("velocity_error", 3)] + ([("integral_error", 3)] if self.integral else [])
        blocks += [(k, observation_structure[k].stop - observation_structure[k].start) for k in self.keep]
        self.structure: dict[str, slice] = {}
        start = 0
        for name, size in blocks:
            self.structure[name] = slice(start, start + size)
            start += size
        self.size = start
        self._integral = np.zeros(self._shape)
        names = ("position", "velocity", "reference_position", "reference_velocity")
        self._columns = np.array([observation_structure[name].start for name in names], dtype=np.int64)
        self._limits = np.array([self.error_limit, self.velocity_error_limit, self.integral_limit, self.dt])
        self._parts = 9 if self.integral else 6
        self._kept = np.array(
            [c for k in self.keep for c in range(observation_structure[k].start, observation_structure[k].stop)],
            dtype=np.int64,
        )
        # one scale per column of the errors (and the integral); ones without symlog (not read)
        resolution = (1.0, 1.0, 1.0) if self.resolution is None else self.resolution
        self._scales = np.repeat(np.asarray(resolution, dtype=np.float64), 3)[: self._parts]

    def reset(self, rows: NDArray[np.bool_] | None = None) -> None:
        """Zero the integral (start of an episode): of every robot, or of the batch's ``rows``."""
        if rows is None:
            self._integral = np.zeros(self._shape)
        else:
            self._integral[rows] = 0.0

    def __call__(self, observation: NDArray[Any], rows: NDArray[np.bool_] | None = None) -> NDArray[np.float32]:
        """Features of a raw observation (or of the batch's observation rows, or of the ``rows``
        given, ``observation`` then holding only those); advances the integrals by one agent period."""
        obs = np.asarray(observation)
        if obs.dtype != np.float32 and obs.dtype != np.float64:  # the kernel reads each entry as float64
            obs = obs.astype(np.float64)
        rows_in_order = obs.ndim == 2 and obs.flags.c_contiguous
        raw = obs if rows_in_order else np.ascontiguousarray(obs.reshape(-1, obs.shape[-1]))
        k = raw.shape[0]
        # the integrals are updated in place: all rows in order, or those of ``rows``
        state: FloatArray = self._integral.reshape(-1, 3)
        parts, kept, logs, every_row = self._work(k)
        which = every_row if rows is None else np.flatnonzero(rows)
        symlog = self.resolution is not None
        _feature_rows(
            raw, self._columns, self._limits, self.integral, state, which, self._kept, parts, kept,
            symlog, self._scales, logs,
        )  # fmt: skip
        features = np.empty((k, self.size), dtype=np.float32)
        if not symlog:
            _float32_rows(parts, kept, features)
        else:  # symlog, with numpy's log1p (a compiled one rounds differently) of |x|/r
            np.log1p(logs, out=logs)
            _symlog_rows(parts, logs, kept, features)
        return features if rows_in_order else features.reshape(obs.shape[:-1] + (self.size,))

    def _work(self, k: int) -> tuple[FloatArray, FloatArray, FloatArray, NDArray[np.int64]]:
        """Scratch of :meth:`__call__` for k rows, allocated once per k (nothing returned lives in
        it): the errors (and integral), the kept entries, the symlog's logarithms, and 0..k-1."""
        work = self.__dict__.setdefault("_scratch", {})
        if k not in work:
            work[k] = (np.empty((k, self._parts)), np.empty((k, self.size - self._parts)), np.empty((k, self._parts)),
                       np.arange(k))  # fmt: skip
        return work[k]  # type: ignore[no-any-return]


@njit_noalloc
def _feature_rows(
    obs: NDArray[np.floating[Any]],
    columns: NDArray[np.int64],
    limits: FloatArray,
    integral: bool,
    state: FloatArray,
    which: NDArray[np.int64],
    kept_columns: NDArray[np.int64],
    parts: FloatArray,
    kept: FloatArray,
    symlog: bool,
    scales: FloatArray,
    logs: FloatArray,
) -> None:
    """Per row n of raw observations (float32 or float64, each entry read as float64): the
    clipped tracking and velocity errors and, if ``integral``, the advanced and clipped integral
    (row ``which[n]`` of ``state``, updated) into ``parts[n]``; the kept raw entries
    (``kept_columns``), clipped, into ``kept[n]``; with ``symlog``, ``|parts[n]| / scales`` into
    ``logs[n]`` (numpy's ``abs`` and ``divide``: exact, and correctly rounded, in any order).

    A reading forward kinematics could not resolve (e.g. a slack cable) is not finite: it becomes
    0 (infinities the largest float, as numpy.nan_to_num), and the clipping bounds the rest.
    ``columns``: where position, velocity, reference position and velocity start in a row;
    ``limits``: error, velocity error and integral limits (m, m/s, m·s), the agent period (s).
    """
    cp, cv, crp, crv = columns[0], columns[1], columns[2], columns[3]
    e_max, v_max, i_max, dt = limits[0], limits[1], limits[2], limits[3]
    for n in range(obs.shape[0]):
        for a in range(3):
            error = _finite(np.float64(obs[n, crp + a])) - _finite(np.float64(obs[n, cp + a]))
            parts[n, a] = _clip(error, -e_max, e_max)
            velocity_error = _finite(np.float64(obs[n, crv + a])) - _finite(np.float64(obs[n, cv + a]))
            parts[n, 3 + a] = _clip(velocity_error, -v_max, v_max)
            if integral:
                r = which[n]
                state[r, a] = _clip(state[r, a] + error * dt, -i_max, i_max)
                parts[n, 6 + a] = state[r, a]
        for j in range(kept_columns.shape[0]):
            kept[n, j] = _clip(_finite(np.float64(obs[n, kept_columns[j]])), -_KEEP_LIMIT, _KEEP_LIMIT)
        if symlog:
            for j in range(parts.shape[1]):
                logs[n, j] = abs(parts[n, j]) / scales[j]


@njit_noalloc
def _float32_rows(parts: FloatArray, kept: FloatArray, features: NDArray[np.float32]) -> None:
    """``features[n]``: row n of ``parts`` then of ``kept``, as float32 (numpy's rounding)."""
    width = parts.shape[1]
    for n in range(parts.shape[0]):
        for j in range(width):
            features[n, j] = parts[n, j]
        for j in range(kept.shape[1]):
            features[n, width + j] = kept[n, j]


@njit_noalloc
def _symlog_rows(parts: FloatArray, logs: FloatArray, kept: FloatArray, features: NDArray[np.float32]) -> None:
    """``features[n]``: ``numpy.sign(parts[n])·logs[n]`` (logs = log1p(|parts|/r)), then ``kept[n]``,
    as float32: the arithmetic of numpy's sign, product and cast."""
    width = parts.shape[1]
    for n in range(parts.shape[0]):
        for j in range(width):
            x = parts[n, j]
            sign = 1.0 if x > 0.0 else (-1.0 if x < 0.0 else (0.0 if x == 0.0 else x))
            features[n, j] = sign * logs[n, j]
        for j in range(kept.shape[1]):
            features[n, width + j] = kept[n, j]


#: numpy.nan_to_num's value for an infinite float64.
_BIG = float(np.finfo(np.float64).max)


@njit_noalloc
def _finite(x: float) -> float:
    """numpy.nan_to_num of one float64: NaN → 0, ±inf → ±the largest float."""
    if x != x:
        return 0.0
    if x == math.inf:
        return _BIG
    if x == -math.inf:
        return -_BIG
    return x


@njit_noalloc
def _clip(x: float, low: float, high: float) -> float:
    """numpy.clip of one float (NaN stays NaN)."""
    if x != x:
        return x
    return min(max(x, low), high)


class TrackingErrorObservation(gym.Wrapper[NDArray[np.float32], Any, NDArray[np.float32], Any]):
    """Observe the tracking error, its rate and its integral instead of raw positions.

    Observation: `Box(-inf, inf, (9 + kept,), float32)` with the blocks of
    :class:`TrackingFeatures` (``self.observation_structure`` maps names to slices); ``options``
    are those of :class:`FeatureOptions` (``integral``, ``keep``, ``error_limit``, ...). Units:
    m, m/s, m·s (or their symlog with ``resolution``), then the kept raw blocks in their own units.
    The integral is reset with the env.
    Place it outside :class:`ResidualFeedForward` (which needs the raw observation).
    """

    def __init__(self, env: gym.Env[NDArray[np.float32], Any], **options: Any) -> None:
        super().__init__(env)
        dt = getattr(env.unwrapped, "dt", None)
        if not isinstance(dt, float):
            raise ValueError("the wrapped env must provide dt, the agent period in s (a CSPR-v0 env)")
        self.features = TrackingFeatures(_structure_of(env), dt, **options)
        self.observation_structure = dict(self.features.structure)
        self.observation_space = spaces.Box(-np.inf, np.inf, (self.features.size,), dtype=np.float32)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[NDArray[np.float32], dict[str, Any]]:
        """Reset the env and the integral."""
        obs, info = self.env.reset(seed=seed, options=options)
        self.features.reset()
        return self.features(obs), info

    def step(self, action: Any) -> tuple[NDArray[np.float32], SupportsFloat, bool, bool, dict[str, Any]]:
        """Step the env and turn its observation into features."""
        obs, reward, terminated, truncated, info = self.env.step(action)
        return self.features(obs), reward, terminated, truncated, info


# --- fixed evaluation references ------------------------------------------------------------


class FixedReferences(gym.Wrapper[Any, Any, Any, Any]):
    """Cycle through a fixed list of references (names or objects), one per episode (e.g. held-out ``random-<seed>``).

    Each ``reset`` passes the next name as ``options["reference"]`` and, if ``seeds`` are given,
    the next seed (so randomized robots and disturbances repeat too): an evaluation callback then
    compares checkpoints on the same episodes every time.
    """

    def __init__(
        self, env: gym.Env[Any, Any], references: Sequence[str | Reference], seeds: Sequence[int] | None = None
    ) -> None:
        super().__init__(env)
        if len(references) == 0 or not all(isinstance(r, (str, Reference)) for r in references):
            raise ValueError(f"references must be a non-empty list of reference names or objects, got {references!r}")
        if seeds is not None and len(seeds) != len(references):
            raise ValueError(f"seeds must have one seed per reference ({len(references)}), got {len(seeds)}")
        self.references = list(references)
        self.seeds = None if seeds is None else [int(s) for s in seeds]
        self._next = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        """Reset the env on the next reference (and seed) of the list."""
        k = self._next % len(self.references)
        self._next += 1
        if self.seeds is not None:
            seed = self.seeds[k]
        return self.env.reset(seed=seed, options={**(options or {}), "reference": self.references[k]})


# --- reward shaping -------------------------------------------------------------------------


def check_alive_bonus(bonus: float, termination_penalty: float) -> None:
    """ValueError unless both are finite numbers >= 0 (the arguments of :class:`AliveBonus`)."""
    for name, value in (("bonus", bonus), ("termination_penalty", termination_penalty)):
        v = float(value)
        if not (math.isfinite(v) and v >= 0.0):
            raise ValueError(f"{name} must be a finite number >= 0 (reward), got {value!r}")


class AliveBonus(gym.Wrapper[Any, Any, Any, Any]):
    """Add ``bonus`` to the reward of every step, and ``-termination_penalty`` when the episode terminates.

    The env's reward is never positive, so without these ending the episode early (leaving the
    workspace) would look attractive to an agent whose tracking is poor: the agent would learn
    to crash. With a penalty larger than the discounted sum of any plausible per-step cost
    (e.g. 300 ≥ 6 per step / (1 - 0.98)) staying alive always pays. For training only: it
    changes no observation and no action, so a deployed agent does not need it. (It does not
    end episodes itself: SB3 and rl-zoo put their ``Monitor`` inside the ``env_wrapper`` chain,
    and a Monitor that never sees an episode end breaks the logs and ``evaluate_policy``.)
    """

    def __init__(self, env: gym.Env[Any, Any], bonus: float = 1.0, termination_penalty: float = 0.0) -> None:
        super().__init__(env)
        check_alive_bonus(bonus, termination_penalty)
        self.bonus = float(bonus)
        self.termination_penalty = float(termination_penalty)

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """Step the env; add the bonus, or subtract the penalty if the episode terminated."""
        obs, reward, terminated, truncated, info = self.env.step(action)
        extra = -self.termination_penalty if terminated else self.bonus
        return obs, float(reward) + extra, terminated, truncated, info


# --- rl-zoo's ``env_wrapper`` specification ---------------------------------------------------


def wrapper_specs(spec: object) -> list[tuple[str, dict[str, Any]]]:
    """rl-zoo's ``env_wrapper`` hyperparameter (a name, a ``{name: kwargs}`` or a list of them)
    as ``[(dotted class name, kwargs), ...]``, innermost first."""
    if spec is None:
        return []
    items = spec if isinstance(spec, list) else [spec]
    out: list[tuple[str, dict[str, Any]]] = []
    for item in items:
        if isinstance(item, str):
            out.append((item, {}))
        elif isinstance(item, dict) and len(item) == 1:
            name, kwargs = next(iter(item.items()))
            if not isinstance(name, str) or not isinstance(kwargs or {}, dict):
                raise ValueError(
                    f"env_wrapper entry must be 'module.Class' or {{'module.Class': kwargs}}, got {item!r}"
                )
            out.append((name, dict(kwargs or {})))
        else:
            raise ValueError(f"env_wrapper entry must be 'module.Class' or {{'module.Class': kwargs}}, got {item!r}")
    return out


def apply_wrappers(env: gym.Env[Any, Any], spec: object) -> gym.Env[Any, Any]:
    """Wrap ``env`` with rl-zoo's ``env_wrapper`` specification (see :func:`wrapper_specs`)."""
    import importlib

    for name, kwargs in wrapper_specs(spec):
        module_name, _, class_name = name.rpartition(".")
        try:
            cls = getattr(importlib.import_module(module_name), class_name)
        except (ImportError, AttributeError, ValueError) as exc:
            raise ValueError(f"cannot import env_wrapper {name!r}: {exc}") from exc
        env = cls(env, **kwargs)
    return env
