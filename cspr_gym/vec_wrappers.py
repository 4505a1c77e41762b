"""Stable-Baselines3 ``VecEnv`` forms of :mod:`cspr_gym.wrappers`, for the native vector env.

``cspr train --vec-env native`` trains on one batched simulation
(:class:`cspr_gym.envs.sb3.CSPRVecEnv`) instead of a ``DummyVecEnv`` of single envs. The
training wrappers then act on all robots at once, with the same transforms
(:class:`~cspr_gym.wrappers.Residual`, :class:`~cspr_gym.bounded_residual.BoundedFeedback`,
:class:`~cspr_gym.wrappers.TrackingFeatures`, the reward terms) and the same numbers, row by
row, as the single-env wrappers give each robot: tests step both pipelines side by side and
compare them bit for bit. ``TrainingPaths`` acts beneath the SB3 adapter, on the Gymnasium
vector env (:class:`~cspr_gym.training_paths.VectorTrainingPaths`, :func:`wrap_vector_env`),
because it decides what each robot's reset does; the reward wrappers read the per-step info
entries they need (:func:`info_keys`). (Bit for bit in the rewards too when
the base env gives float64 rewards, ``CSPRVecEnv(..., reward_dtype=numpy.float64)``, as
``cspr train`` makes it: the chain casts them to float32 once at its end, as ``DummyVecEnv``
stores a single env's reward; over float32 rewards the alive bonus is added after a rounding.)
SB3's semantics hold: a robot whose episode ends is reset in the same step, its last
observation in ``infos[i]["terminal_observation"]``.

:func:`apply_vec_wrappers` reads rl-zoo's ``env_wrapper`` specification, as
:func:`cspr_gym.wrappers.apply_wrappers` does for one env. Needs the ``rl`` extra.
"""

from __future__ import annotations

import math
import pickle
from collections.abc import Sequence
from typing import Any, cast

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.running_mean_std import RunningMeanStd
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper, VecMonitor, VecNormalize, is_vecenv_wrapped
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs, VecEnvStepReturn

from cspr_gym._numba import njit_noalloc
from cspr_gym.bounded_residual import BoundedFeedback, BoundedFeedbackOptions
from cspr_gym.params import RobotParams, check_non_negative, check_positive
from cspr_gym.references import FloatArray
from cspr_gym.training_paths import VectorTrainingPaths
from cspr_gym.wrappers import Residual, TrackingFeatures, check_alive_bonus, wrapper_specs


def _attr(venv: VecEnv, name: str, kind: type) -> Any:
    """An attribute shared by every robot of ``venv`` (the CSPR env's ``nominal_params``, ...)."""
    try:
        value = venv.get_attr(name, [0])[0]
    except AttributeError:
        value = None
    if not isinstance(value, kind):
        raise ValueError(f"the wrapped VecEnv must provide {name} (a CSPR-v0 VecEnv such as CSPRVecEnv)")
    return value


class VecResidualFeedForward(VecEnvWrapper):
    """:class:`cspr_gym.wrappers.ResidualFeedForward` for every robot of a ``VecEnv``.

    Action: (N, 3) in [-1, 1], each row a correction of that robot's nominal feed-forward (see
    :class:`~cspr_gym.wrappers.Residual`); ``infos[i]["residual_torque"]`` is the correction
    added (N·m). Wrap it directly around the CSPR VecEnv (it needs the raw observations).
    """

    def __init__(self, venv: VecEnv, mode: str = "force", limit: float = 10.0, bound_tensions: bool = True) -> None:
        structure = _attr(venv, "observation_structure", dict)
        self.residual = Residual(_attr(venv, "nominal_params", RobotParams), structure, mode, limit, bound_tensions)
        super().__init__(venv, action_space=spaces.Box(-1.0, 1.0, (3,), dtype=np.float32))
        self._last_obs: NDArray[Any] | None = None
        self._correction: NDArray[np.float64] | None = None

    def reset(self) -> VecEnvObs:
        """Reset every robot; remember the observations the next actions are based on."""
        obs = self.venv.reset()
        self._last_obs = np.asarray(obs)
        return obs

    def step_async(self, actions: NDArray[Any]) -> None:
        """Feed-forward plus correction of each robot; ValueError for non-finite or misshapen actions."""
        if self._last_obs is None:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(actions, dtype=np.float64)
        result = self.residual.finite_command(self._last_obs, a) if a.shape == (self.num_envs, 3) else None
        if result is None:
            raise ValueError(f"actions must be finite numbers in [-1, 1] of shape ({self.num_envs}, 3), got {a!r}")
        command, self._correction = result
        self.venv.step_async(command)

    def step_wait(self) -> VecEnvStepReturn:
        """Step; the observations (reset ones for robots that ended) base the next actions."""
        obs, rewards, dones, infos = self.venv.step_wait()
        self._last_obs = np.asarray(obs)
        assert self._correction is not None
        for info, correction in zip(infos, self._correction, strict=True):
            info["residual_torque"] = correction
        return obs, rewards, dones, infos


class VecBoundedResidualFeedback(VecResidualFeedForward):
    """:class:`cspr_gym.bounded_residual.BoundedResidualFeedback` for every robot of a ``VecEnv``:
    each row of the action corrects that robot's bounded PD law (:class:`~cspr_gym.bounded_residual.BoundedFeedback`,
    the same :class:`~cspr_gym.bounded_residual.BoundedFeedbackOptions`, as ``options`` and/or by
    name). Wrap it directly around the CSPR VecEnv (it needs the raw observations)."""

    def __init__(self, venv: VecEnv, options: BoundedFeedbackOptions | None = None, **changes: Any) -> None:
        opts = BoundedFeedbackOptions.of(options, **changes)
        super().__init__(venv, mode="force", limit=opts.limit)
        structure = _attr(venv, "observation_structure", dict)
        self.residual = BoundedFeedback(_attr(venv, "nominal_params", RobotParams), structure, opts)


class VecTrackingErrorObservation(VecEnvWrapper):
    """:class:`cspr_gym.wrappers.TrackingErrorObservation` for every robot of a ``VecEnv``.

    Each robot has its own integral, zeroed when its episode starts; the terminal observation
    of an ended episode is turned into features too (with the integral of that episode).
    ``options``: those of :class:`~cspr_gym.wrappers.FeatureOptions`.
    Place it outside :class:`VecResidualFeedForward`.
    """

    def __init__(self, venv: VecEnv, **options: Any) -> None:
        structure = _attr(venv, "observation_structure", dict)
        dt = _attr(venv, "dt", float)
        self.features = TrackingFeatures(structure, dt, num_envs=venv.num_envs, **options)
        self.observation_structure = dict(self.features.structure)
        space = spaces.Box(-np.inf, np.inf, (self.features.size,), dtype=np.float32)
        super().__init__(venv, observation_space=space)

    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        """``observation_structure`` is this wrapper's (the features'), as the single wrapper's;
        the rest comes from the wrapped env."""
        if attr_name == "observation_structure":
            return [dict(self.observation_structure) for _ in self._get_indices(indices)]
        return self.venv.get_attr(attr_name, indices)

    def reset(self) -> VecEnvObs:
        """Reset every robot and its integral."""
        obs = self.venv.reset()
        self.features.reset()
        return self.features(np.asarray(obs))

    def step_wait(self) -> VecEnvStepReturn:
        """Step; robots that ended get the features of their terminal observation, then a new integral."""
        obs, rewards, dones, infos = self.venv.step_wait()
        ended = np.asarray(dones).nonzero()[0]
        if not len(ended):
            return self.features(np.asarray(obs)), rewards, dones, infos
        raw = np.array(obs)
        for i in ended:  # the step that ended the episode, as the single wrapper sees it
            raw[i] = infos[i]["terminal_observation"]
        features = self.features(raw)
        for i in ended:
            infos[i]["terminal_observation"] = features[i].copy()
        rows = np.asarray(dones, dtype=bool)
        self.features.reset(rows)
        features[rows] = self.features(np.asarray(obs)[rows], rows)  # the reset observations
        return features, rewards, dones, infos


class VecAliveBonus(VecEnvWrapper):
    """:class:`cspr_gym.wrappers.AliveBonus` for every robot of a ``VecEnv``: ``bonus`` per step,
    ``-termination_penalty`` instead when the robot's episode terminated (not when truncated)."""

    def __init__(self, venv: VecEnv, bonus: float = 1.0, termination_penalty: float = 0.0) -> None:
        check_alive_bonus(bonus, termination_penalty)
        super().__init__(venv)
        self.bonus = float(bonus)
        self.termination_penalty = float(termination_penalty)

    def reset(self) -> VecEnvObs:
        """Reset every robot."""
        return self.venv.reset()

    def step_wait(self) -> VecEnvStepReturn:
        """Step and add the bonus or the penalty."""
        obs, rewards, dones, infos = self.venv.step_wait()
        rewards = np.asarray(rewards)
        if not dones.any():  # the bonus for every robot: the float64 sums of numpy's broadcast
            return obs, rewards + np.float64(self.bonus), dones, infos
        extra = np.full(len(infos), self.bonus)
        for i in np.flatnonzero(dones):
            if not infos[i].get("TimeLimit.truncated", False):  # terminated, not truncated
                extra[i] = -self.termination_penalty
        return obs, rewards + extra, dones, infos


def _info_pairs(infos: list[dict[str, Any]], first: str, second: str) -> list[tuple[Any, Any]]:
    """Each robot's ``(info[first], info[second])``; ValueError if the base env left one out."""
    try:
        return [(info[first], info[second]) for info in infos]
    except KeyError as exc:
        raise ValueError(
            f"the wrapped VecEnv gives no info[{exc.args[0]!r}]: build CSPRVecEnv with info_keys including it "
            "(cspr train's make_envs does)"
        ) from None


def _any(value: Any) -> bool:
    """``numpy.any(value)`` (a robot's ``info["slack"]``, a (3,) bool array from the SB3 adapter)."""
    if type(value) is np.ndarray and value.dtype == np.bool_ and value.ndim == 1:
        return True in value.tolist()  # Python's list search: the same answer without numpy's reduction
    return bool(np.any(value))


class VecLogTrackingReward(VecEnvWrapper):
    """:class:`cspr_gym.bounded_residual.LogTrackingReward` for every robot of a ``VecEnv``
    (needs ``info["tracking_error"]`` and ``info["reward_tracking"]``, :data:`INFO_KEYS`)."""

    INFO_KEYS = ("tracking_error", "reward_tracking")

    def __init__(self, venv: VecEnv, weight: float = 0.2, scale: float = 1e-3) -> None:
        super().__init__(venv)
        self.weight = check_non_negative("weight", weight, "reward")
        self.scale = check_positive("scale", scale, "m")

    def reset(self) -> VecEnvObs:
        """Reset every robot."""
        return self.venv.reset()

    def step_wait(self) -> VecEnvStepReturn:
        """Step; swap each robot's tracking term (math.log1p, as the single wrapper: the same bits)."""
        obs, rewards, dones, infos = self.venv.step_wait()
        terms = _info_pairs(infos, "tracking_error", "reward_tracking")
        weight, scale, log1p, isfinite = self.weight, self.scale, math.log1p, math.isfinite
        shaped = [
            r - float(t) - weight * log1p(float(e) / scale) if isfinite(e) else r
            for r, (e, t) in zip(np.asarray(rewards, dtype=np.float64).tolist(), terms, strict=True)
        ]
        return obs, np.array(shaped), dones, infos


class VecPlantBoundsCost(VecEnvWrapper):
    """:class:`cspr_gym.bounded_residual.PlantBoundsCost` for every robot of a ``VecEnv``
    (needs ``info["cost"]`` and ``info["slack"]``, :data:`INFO_KEYS`)."""

    INFO_KEYS = ("cost", "slack")

    def __init__(self, venv: VecEnv, weight: float = 0.5, slack_penalty: float = 1.0) -> None:
        super().__init__(venv)
        self.weight = check_non_negative("weight", weight, "reward per N")
        self.slack_penalty = check_non_negative("slack_penalty", slack_penalty, "reward")

    def reset(self) -> VecEnvObs:
        """Reset every robot."""
        return self.venv.reset()

    def step_wait(self) -> VecEnvStepReturn:
        """Step and charge each robot's plant bound violation and slack."""
        obs, rewards, dones, infos = self.venv.step_wait()
        terms = _info_pairs(infos, "cost", "slack")
        slack = [_any(s) for _, s in terms]
        weight, penalty = self.weight, self.slack_penalty
        # numpy's float64 arithmetic on Python floats, robot by robot: r - (w·cost + p·slack)
        shaped = [
            r - (weight * float(c) + penalty * (1.0 if slacked else 0.0))
            for r, (c, _), slacked in zip(np.asarray(rewards, dtype=np.float64).tolist(), terms, slack, strict=True)
        ]
        return obs, np.array(shaped), dones, infos


class VecFloat32Rewards(VecEnvWrapper):
    """Rewards as float32, cast once at the end of the chain, as ``DummyVecEnv`` stores a single
    env's (float64) reward: so that a chain over float64 rewards gives ``DummyVecEnv``'s numbers."""

    def reset(self) -> VecEnvObs:
        """Reset every robot."""
        return self.venv.reset()

    def step_wait(self) -> VecEnvStepReturn:
        """Step and cast the rewards."""
        obs, rewards, dones, infos = self.venv.step_wait()
        return obs, np.asarray(rewards, dtype=np.float32), dones, infos


class Sealed(VecEnv):
    """A chain of ``VecEnv`` wrappers presented as one base ``VecEnv``.

    SB3's ``EvalCallback`` copies ``VecNormalize`` statistics by walking the training and the
    evaluation env's wrappers side by side and requires the same depth; the evaluation env of
    ``cspr train`` is a ``DummyVecEnv`` of wrapped single envs (their wrappers are ``gym``
    wrappers, not ``VecEnv`` ones). Sealing the native chain gives both the same structure.
    Every call goes to the chain's outermost wrapper.
    """

    def __init__(self, venv: VecEnv) -> None:
        self.inner = venv
        super().__init__(venv.num_envs, venv.observation_space, venv.action_space)

    def reset(self) -> VecEnvObs:
        """Reset the chain."""
        obs = self.inner.reset()
        self.reset_infos = self._innermost().reset_infos
        return obs

    def _innermost(self) -> VecEnv:
        env = self.inner
        while isinstance(env, VecEnvWrapper):
            env = env.venv
        return env

    def seed(self, seed: int | None = None) -> Sequence[int | None]:
        """Seed the chain (its base env takes the seeds at the next reset)."""
        return self.inner.seed(seed)

    def set_options(self, options: list[dict[str, Any]] | dict[str, Any] | None = None) -> None:
        """Set the chain's reset options."""
        self.inner.set_options(options)

    def step_async(self, actions: NDArray[Any]) -> None:
        """Pass the actions down the chain."""
        self.inner.step_async(actions)

    def step_wait(self) -> VecEnvStepReturn:
        """Step the chain."""
        return self.inner.step_wait()

    def close(self) -> None:
        """Close the chain."""
        self.inner.close()

    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        """The chain's ``get_attr``."""
        return self.inner.get_attr(attr_name, indices)

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        """The chain's ``set_attr``."""
        self.inner.set_attr(attr_name, value, indices)

    def env_method(self, method_name: str, *method_args: Any, indices: Any = None, **method_kwargs: Any) -> list[Any]:
        """The chain's ``env_method``."""
        return self.inner.env_method(method_name, *method_args, indices=indices, **method_kwargs)

    def env_is_wrapped(self, wrapper_class: type, indices: Any = None) -> list[bool]:
        """The chain's ``env_is_wrapped``; for SB3's ``Monitor``: whether the chain holds a
        ``VecMonitor`` (its episode statistics are what ``evaluate_policy`` then reads, the
        env's own returns rather than the shaped training reward)."""
        if wrapper_class is Monitor and is_vecenv_wrapped(self.inner, VecMonitor):
            return [True for _ in self._get_indices(indices)]
        return self.inner.env_is_wrapped(wrapper_class, indices)

    def get_images(self) -> Sequence[NDArray[Any] | None]:
        """The chain's images."""
        return self.inner.get_images()


#: Largest number of envs whose sums :class:`CompiledVecNormalize` forms as numpy does (one
#: block of numpy's pairwise summation; larger counts take SB3's code).
_PAIRWISE_BLOCK = 128


class CompiledVecNormalize(VecNormalize):
    """SB3's ``VecNormalize`` whose training step (statistics update, normalized observations
    and rewards) runs in two compiled kernels with numpy's arithmetic operation for operation:
    the same statistics, observations and rewards to the bit, and :meth:`save` writes the bytes
    SB3's ``VecNormalize`` writes (a plain ``VecNormalize`` with the same state, loaded by
    ``VecNormalize.load``). SB3's step costs some 25 numpy calls on (N, D) arrays (what that costs
    a PPO learn: docs/speed-history.md, training).

    The kernels reproduce ``RunningMeanStd.update`` (``numpy.mean`` and ``numpy.var`` along
    the envs: float32 sums of the observations row after row, the returns' float64 sum in
    numpy's pairwise order, each divided in float64 as numpy divides by its integer count),
    ``update_from_moments``, the clipping and the float32 casts. Anything else (dict or float64
    observations, a single observation column, more than 128 envs, ``training=False``,
    ``norm_obs`` or ``norm_reward`` off) takes SB3's code. Arguments: those of ``VecNormalize``.
    """

    def step_wait(self) -> VecEnvStepReturn:
        """Step and normalize (SB3's ``VecNormalize.step_wait``, the same numbers)."""
        obs, rewards, dones, infos = self.venv.step_wait()
        if not self._compiled_form(obs, rewards):
            return self._numpy_step(obs, rewards, dones, infos)
        assert isinstance(obs, np.ndarray)
        self.old_obs = obs
        self.old_reward = rewards
        obs_rms, ret_rms = self.obs_rms, self.ret_rms
        assert isinstance(obs_rms, RunningMeanStd)
        n, width = obs.shape
        mean, var = np.empty(width), np.empty(width)
        normalized = np.empty(obs.shape, dtype=np.float32)
        returns, scaled = np.empty(n), np.empty(n, dtype=np.float32)
        scratch, moments, sums = self._work(n, width)
        moments[0], moments[1] = ret_rms.mean, ret_rms.var  # the returns' (float64), then the new ones
        _normalize_step(
            obs, obs_rms.mean, obs_rms.var, float(obs_rms.count), self.epsilon, self.clip_obs, mean, var, normalized,
            scratch, self.returns, self.gamma, np.ascontiguousarray(rewards), moments, float(ret_rms.count),
            self.clip_reward, returns, scaled, sums,
        )  # fmt: skip
        obs_rms.mean, obs_rms.var, obs_rms.count = mean, var, n + obs_rms.count
        self.returns = returns
        ret_rms.mean, ret_rms.var, ret_rms.count = moments[2], moments[3], n + ret_rms.count
        ended = np.asarray(dones).nonzero()[0]
        if len(ended):
            for idx in ended:
                if "terminal_observation" in infos[idx]:
                    infos[idx]["terminal_observation"] = self.normalize_obs(infos[idx]["terminal_observation"])
            self.returns[dones] = 0
        return normalized, scaled, dones, infos

    def _work(self, n: int, width: int) -> tuple[NDArray[np.float32], FloatArray, FloatArray]:
        """Scratch of a step of ``n`` observations of ``width`` (allocated once per shape; nothing
        kept lives in it): the observations' float32 sums, the returns' moments (old, new), and
        the squared deviations of the returns."""
        work = self.__dict__.setdefault("_scratch", {})
        if (n, width) not in work:
            work[(n, width)] = (np.empty((2, width), dtype=np.float32), np.empty(4), np.empty(n))
        return work[(n, width)]  # type: ignore[no-any-return]

    def __getstate__(self) -> dict[str, Any]:
        """SB3's state (without the wrapped env), without the scratch."""
        state: dict[str, Any] = super().__getstate__()
        state.pop("_scratch", None)
        return state

    def _compiled_form(self, obs: object, rewards: object) -> bool:
        """Whether this step's arrays are of the form the kernels reproduce numpy's arithmetic for."""
        return (
            self.training
            and self.norm_obs
            and self.norm_reward
            and isinstance(self.obs_rms, RunningMeanStd)
            and isinstance(obs, np.ndarray)
            and obs.dtype == np.float32
            and obs.ndim == 2
            and obs.flags.c_contiguous
            and 2 <= obs.shape[1]
            and 1 <= obs.shape[0] <= _PAIRWISE_BLOCK
            and isinstance(rewards, np.ndarray)
            and rewards.dtype in (np.float32, np.float64)
            and rewards.shape == (obs.shape[0],)
            and isinstance(self.obs_rms.mean, np.ndarray)
            and self.obs_rms.mean.shape == (obs.shape[1],)
            and self.obs_rms.mean.dtype == self.obs_rms.var.dtype == np.float64
            and _scalar(self.ret_rms.mean)
            and _scalar(self.ret_rms.var)
        )

    def _numpy_step(self, obs: Any, rewards: Any, dones: Any, infos: Any) -> VecEnvStepReturn:
        """SB3's step on arrays the wrapped env already returned."""
        inner, self.venv = self.venv, cast(VecEnv, _Returns((obs, rewards, dones, infos)))
        try:
            return super().step_wait()
        finally:
            self.venv = inner

    def save(self, save_path: str) -> None:
        """Pickle the statistics as SB3's ``VecNormalize`` (the same bytes as its ``save``)."""
        plain = VecNormalize.__new__(VecNormalize)
        plain.__dict__.update({k: v for k, v in self.__dict__.items() if k != "_scratch"})
        with open(save_path, "wb") as file_handler:
            pickle.dump(plain, file_handler)


def _scalar(value: object) -> bool:
    """Whether ``numpy.shape(value) == ()`` (a float, as the statistics of the returns mostly are, at once)."""
    return type(value) in (float, np.float64) or np.shape(value) == ()  # type: ignore[call-overload]


class _Returns:
    """A stand-in VecEnv whose ``step_wait`` returns a step already taken."""

    def __init__(self, step: VecEnvStepReturn) -> None:
        self.step = step

    def step_wait(self) -> VecEnvStepReturn:
        return self.step


@njit_noalloc
def _normalize_step(
    obs: NDArray[np.float32], mean: FloatArray, var: FloatArray, count: float, epsilon: float, clip_obs: float,
    new_mean: FloatArray, new_var: FloatArray, normalized: NDArray[np.float32], scratch: NDArray[np.float32],
    returns: FloatArray, gamma: float, rewards: NDArray[Any], moments: FloatArray, reward_count: float,
    clip_reward: float, new_returns: FloatArray, scaled: NDArray[np.float32], sums: FloatArray,
) -> None:  # fmt: skip
    """One training step of ``VecNormalize`` in one call: :func:`_normalize_observations`, then
    :func:`_normalize_rewards` (``moments``: the returns' old mean and var, then the new ones)."""
    _normalize_observations(obs, mean, var, count, epsilon, clip_obs, new_mean, new_var, normalized, scratch)
    _normalize_rewards(
        returns, gamma, rewards, moments[:2], reward_count, epsilon, clip_reward, new_returns, moments[2:], scaled, sums
    )


@njit_noalloc
def _normalize_observations(
    obs: NDArray[np.float32], mean: FloatArray, var: FloatArray, count: float, epsilon: float, clip: float,
    new_mean: FloatArray, new_var: FloatArray, out: NDArray[np.float32], scratch: NDArray[np.float32],
) -> None:  # fmt: skip
    """``RunningMeanStd.update(obs)`` (the new ``mean`` and ``var`` into ``new_mean``,
    ``new_var``) then ``VecNormalize``'s normalized float32 observations into ``out``.

    numpy's order: ``numpy.mean(obs, axis=0)`` and ``numpy.var`` of float32 rows sum in float32
    from 0, row after row, and divide in float64 by the integer count (rounded to float32);
    ``batch_var * batch_count`` stays float32 (a Python int does not widen numpy's float32)."""
    n, width = obs.shape
    sums, squares = scratch[0], scratch[1]
    for j in range(width):
        sums[j] = np.float32(0.0)
    for i in range(n):
        for j in range(width):
            sums[j] = sums[j] + obs[i, j]
    for j in range(width):
        sums[j] = np.float32(np.float64(sums[j]) / n)  # the batch mean
        squares[j] = np.float32(0.0)
    for i in range(n):
        for j in range(width):
            x = obs[i, j] - sums[j]
            squares[j] = squares[j] + x * x
    for j in range(width):
        batch_var = np.float32(np.float64(squares[j]) / n)
        m_b = np.float64(np.float32(batch_var * np.float32(n)))
        new_mean[j], new_var[j] = _merged_moments(mean[j], var[j], count, np.float64(sums[j]), m_b, n)
    for j in range(width):
        scale = math.sqrt(new_var[j] + epsilon)
        for i in range(n):
            out[i, j] = np.float32(_clip((np.float64(obs[i, j]) - new_mean[j]) / scale, clip))


@njit_noalloc
def _normalize_rewards(
    returns: FloatArray, gamma: float, rewards: NDArray[Any], moments: FloatArray, count: float, epsilon: float,
    clip: float, new_returns: FloatArray, new_moments: FloatArray, out: NDArray[np.float32], scratch: FloatArray,
) -> None:  # fmt: skip
    """``VecNormalize``'s discounted returns (``new_returns``), ``ret_rms.update`` of them (the
    new mean and var into ``new_moments``) and the normalized float32 rewards into ``out``
    (``moments``: the old mean and var). The returns' sums in numpy's pairwise order."""
    n = returns.shape[0]
    for i in range(n):
        new_returns[i] = returns[i] * gamma + np.float64(rewards[i])
    batch_mean = _pairwise_sum(new_returns) / n
    for i in range(n):
        x = new_returns[i] - batch_mean
        scratch[i] = x * x
    batch_var = _pairwise_sum(scratch[:n]) / n
    new_moments[0], new_moments[1] = _merged_moments(moments[0], moments[1], count, batch_mean, batch_var * n, n)
    scale = math.sqrt(new_moments[1] + epsilon)
    for i in range(n):
        out[i] = np.float32(_clip(np.float64(rewards[i]) / scale, clip))


@njit_noalloc
def _merged_moments(
    mean: float, var: float, count: float, batch_mean: float, m_b: float, n: int
) -> tuple[float, float]:
    """``RunningMeanStd.update_from_moments``: the mean and var of ``count`` samples (``mean``,
    ``var``) and ``n`` more (``batch_mean``; ``m_b``: their batch var times ``n``, formed as the
    caller's numpy forms it), in numpy's order of operations."""
    delta = batch_mean - mean
    new_mean = mean + delta * n / (count + n)
    new_var = (var * count + m_b + delta * delta * count * n / (count + n)) / (count + n)
    return new_mean, new_var


@njit_noalloc
def _pairwise_sum(a: FloatArray) -> float:
    """``numpy.add.reduce`` of at most 128 float64 (0 plus numpy's pairwise sum: sequential
    below 8 terms, else 8 running sums combined in a tree, then the rest)."""
    n = a.shape[0]
    if n < 8:
        res = 0.0
        for i in range(n):
            res += a[i]
        return 0.0 + res
    r0, r1, r2, r3, r4, r5, r6, r7 = a[0], a[1], a[2], a[3], a[4], a[5], a[6], a[7]
    i = 8
    while i < n - n % 8:
        r0, r1, r2, r3 = r0 + a[i], r1 + a[i + 1], r2 + a[i + 2], r3 + a[i + 3]
        r4, r5, r6, r7 = r4 + a[i + 4], r5 + a[i + 5], r6 + a[i + 6], r7 + a[i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[i]
        i += 1
    return 0.0 + res


@njit_noalloc
def _clip(x: float, bound: float) -> float:
    """``numpy.clip(x, -bound, bound)`` (NaN stays NaN)."""
    if x != x:
        return x
    y = x if x > -bound else -bound
    return y if y < bound else bound


#: The ``VecEnv`` form of each single-env wrapper of :mod:`cspr_gym.wrappers`, by its dotted name.
VEC_FORMS: dict[str, type[VecEnvWrapper]] = {
    "cspr_gym.wrappers.ResidualFeedForward": VecResidualFeedForward,
    "cspr_gym.wrappers.TrackingErrorObservation": VecTrackingErrorObservation,
    "cspr_gym.wrappers.AliveBonus": VecAliveBonus,
    "cspr_gym.bounded_residual.BoundedResidualFeedback": VecBoundedResidualFeedback,
    "cspr_gym.bounded_residual.LogTrackingReward": VecLogTrackingReward,
    "cspr_gym.bounded_residual.PlantBoundsCost": VecPlantBoundsCost,
}
#: Single-env wrappers whose vector form acts on the Gymnasium vector env itself, beneath the SB3
#: adapter (they choose what a reset does); they must come first in the specification.
VECTOR_ENV_FORMS: dict[str, type[gym.vector.VectorWrapper]] = {
    "cspr_gym.training_paths.TrainingPaths": VectorTrainingPaths,
}


def split_specs(spec: object) -> tuple[list[tuple[str, dict[str, Any]]], list[tuple[str, dict[str, Any]]]]:
    """rl-zoo's ``env_wrapper`` specification as (the leading wrappers of :data:`VECTOR_ENV_FORMS`,
    the rest); ValueError for one of :data:`VECTOR_ENV_FORMS` after another wrapper."""
    specs = wrapper_specs(spec)
    k = 0
    while k < len(specs) and specs[k][0] in VECTOR_ENV_FORMS:
        k += 1
    late = [name for name, _ in specs[k:] if name in VECTOR_ENV_FORMS]
    if late:
        raise ValueError(f"env_wrapper {late[0]!r} must come first (directly around the env) for the native vector env")
    return specs[:k], specs[k:]


def info_keys(spec: object) -> tuple[str, ...]:
    """The per-step info entries the ``VecEnv`` forms of ``spec`` read (``CSPRVecEnv``'s ``info_keys``)."""
    keys: dict[str, None] = {}
    for name, _ in split_specs(spec)[1]:
        keys.update(dict.fromkeys(getattr(VEC_FORMS.get(name), "INFO_KEYS", ())))
    return tuple(keys)


def wrap_vector_env(env: gym.vector.VectorEnv[Any, Any, Any], spec: object) -> gym.vector.VectorEnv[Any, Any, Any]:
    """``env`` with the vector forms of the leading wrappers of ``spec`` that act beneath the SB3
    adapter (:data:`VECTOR_ENV_FORMS`); :func:`apply_vec_wrappers` applies the rest."""
    for name, kwargs in split_specs(spec)[0]:
        env = VECTOR_ENV_FORMS[name](env, **kwargs)
    return env


def apply_vec_wrappers(venv: VecEnv, spec: object) -> VecEnv:
    """Wrap ``venv`` with the ``VecEnv`` forms of rl-zoo's ``env_wrapper`` specification
    (innermost first), then :class:`VecFloat32Rewards`, and seal the chain (:class:`Sealed`);
    ValueError for a wrapper that has none. The leading wrappers of :data:`VECTOR_ENV_FORMS` are
    left out: :func:`wrap_vector_env` applies them to the Gymnasium vector env beneath ``venv``."""
    for name, kwargs in split_specs(spec)[1]:
        if name not in VEC_FORMS:
            raise ValueError(
                f"env_wrapper {name!r} has no VecEnv form for the native vector env (those with one: "
                f"{sorted(VEC_FORMS)}); train with --vec-env dummy"
            )
        venv = VEC_FORMS[name](venv, **kwargs)
    return Sealed(VecFloat32Rewards(venv))
