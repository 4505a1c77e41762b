"""Stable-Baselines3 ``VecEnv`` over the native vector env (needs the ``rl`` extra).

``CSPRVecEnv(CSPRVectorEnv(num_envs=8, ...))`` or ``CSPRVecEnv.make(8, reference="random")``
gives SB3 what ``DummyVecEnv`` over 8 ``CSPR-v0`` envs would give, from one batched simulation:
robots whose episode ends are reset in the same step, their last observation in
``infos[i]["terminal_observation"]`` and ``infos[i]["TimeLimit.truncated"]`` set as SB3 expects.
Gymnasium vector wrappers (e.g. ``gymnasium.wrappers.vector.RescaleAction``) may sit in between.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import VectorEnv
from numpy.typing import NDArray
from stable_baselines3.common.vec_env import VecEnv
from stable_baselines3.common.vec_env.base_vec_env import VecEnvIndices, VecEnvObs, VecEnvStepReturn

from cspr_gym.envs.layout import INFO_NAMES
from cspr_gym.envs.vector_env import CSPRVectorEnv


class CSPRVecEnv(VecEnv):
    """SB3 ``VecEnv`` (same-step autoreset, a list of info dicts) over a Gymnasium ``VectorEnv``
    whose ``reset`` accepts ``options={"reset_mask": ...}``, normally :class:`CSPRVectorEnv`.

    ``info_keys``: the per-step info entries copied into each robot's info dict (default: all of
    them, as ``DummyVecEnv`` would; ``()`` for speed when nothing reads them); a
    :class:`CSPRVectorEnv` beneath is asked to build only those (its ``info_keys``: a Gymnasium
    vector wrapper in between sees no others). The attributes
    that ``get_attr``/``env_method`` reach are those of the (unwrapped) vector env, the same for
    every robot (``nominal_params``, ``observation_structure``, ``dt``, ...). ``reward_dtype``:
    float32 as ``DummyVecEnv`` gives, or the env's float64 for wrappers that add to the reward
    (then cast it at the end, as :func:`cspr_gym.vec_wrappers.apply_vec_wrappers` does, to get
    ``DummyVecEnv``'s numbers).
    """

    def __init__(
        self,
        env: VectorEnv[Any, Any, Any],
        info_keys: Sequence[str] | None = None,
        reward_dtype: type[np.floating[Any]] = np.float32,
    ) -> None:
        if not isinstance(env, VectorEnv):
            raise ValueError(f"env must be a gymnasium VectorEnv (e.g. CSPRVectorEnv), got {type(env).__name__}")
        if reward_dtype not in (np.float32, np.float64):
            raise ValueError(f"reward_dtype must be numpy.float32 or numpy.float64, got {reward_dtype!r}")
        self.venv = env
        self.info_keys = None if info_keys is None else tuple(info_keys)
        base = env.unwrapped
        if self.info_keys is not None and isinstance(base, CSPRVectorEnv):
            base.info_keys = [k for k in self.info_keys if k in INFO_NAMES]  # the others are not step entries
        self.reward_dtype = reward_dtype
        self._actions: NDArray[Any] | None = None
        super().__init__(env.num_envs, env.single_observation_space, env.single_action_space)

    @classmethod
    def make(
        cls,
        num_envs: int,
        info_keys: Sequence[str] | None = None,
        reward_dtype: type[np.floating[Any]] = np.float32,
        **env_kwargs: Any,
    ) -> CSPRVecEnv:
        """The adapter over a new ``CSPRVectorEnv(num_envs, **env_kwargs)`` (its arguments: see it)."""
        return cls(CSPRVectorEnv(num_envs, **env_kwargs), info_keys, reward_dtype)

    # --- SB3 VecEnv API -------------------------------------------------------------------
    def reset(self) -> VecEnvObs:
        """Reset every robot with the seeds and options set by ``seed()``/``set_options()`` (used once)."""
        seeds = None if all(s is None for s in self._seeds) else list(self._seeds)
        options = self._options[0] if self._options and self._options[0] else None
        if any(o != self._options[0] for o in self._options):
            raise ValueError("per-robot reset options differ; the vector env takes one options dict for all robots")
        obs, infos = self.venv.reset(seed=seeds, options=options)  # type: ignore[arg-type]  # a seed per robot
        self.reset_infos = _info_list(infos, self.num_envs, None)
        self._reset_seeds()
        self._reset_options()
        return np.asarray(obs)

    def step_async(self, actions: NDArray[Any]) -> None:
        """Store the actions of the next ``step_wait``."""
        self._actions = np.asarray(actions)

    def step_wait(self) -> VecEnvStepReturn:
        """Step every robot; those whose episode ends are reset at once (SB3 semantics)."""
        if self._actions is None:
            raise RuntimeError("call step_async(actions) before step_wait()")
        obs, rewards, terminated, truncated, infos = self.venv.step(self._actions)
        self._actions = None
        obs = np.array(obs)
        dones = np.logical_or(terminated, truncated)
        # SB3's TimeLimit.truncated (False where the episode goes on), then the terminal observation
        limits = np.logical_and(truncated, np.logical_not(terminated)).tolist()
        info_list = _info_list(infos, self.num_envs, self.info_keys, last=("TimeLimit.truncated", limits))
        if dones.any():
            ended = np.flatnonzero(dones)
            for i in ended:
                info_list[i]["terminal_observation"] = obs[i].copy()
            reset_obs, reset_infos = self.venv.reset(options={"reset_mask": dones})
            obs[dones] = np.asarray(reset_obs)[dones]
            for i, info in zip(ended, _info_list(reset_infos, self.num_envs, None, dones), strict=True):
                self.reset_infos[i] = info
        return obs, np.asarray(rewards, dtype=self.reward_dtype), dones, info_list

    def close(self) -> None:
        """Close the vector env."""
        self.venv.close()

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """The vector env's attribute, once per robot of ``indices``."""
        value = getattr(self.venv.unwrapped, attr_name)
        return [value for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Set an attribute of the vector env: shared by all robots, so only for all of them at once."""
        if list(self._get_indices(indices)) != list(range(self.num_envs)):
            raise ValueError("the robots share one simulation: set_attr applies to all of them (indices=None)")
        setattr(self.venv.unwrapped, attr_name, value)

    def env_method(
        self, method_name: str, *method_args: Any, indices: VecEnvIndices = None, **method_kwargs: Any
    ) -> list[Any]:
        """Call a method of the vector env once; its result is given to every robot of ``indices``."""
        result = getattr(self.venv.unwrapped, method_name)(*method_args, **method_kwargs)
        return [result for _ in self._get_indices(indices)]

    def env_is_wrapped(
        self, wrapper_class: type[gym.Wrapper[Any, Any, Any, Any]], indices: VecEnvIndices = None
    ) -> list[bool]:
        """No robot is a wrapped single env."""
        return [False for _ in self._get_indices(indices)]

    def get_images(self) -> Sequence[NDArray[Any] | None]:
        """The native vector env does not render."""
        return [None for _ in range(self.num_envs)]


def _info_list(
    infos: dict[str, Any],
    num_envs: int,
    keys: Iterable[str] | None,
    rows: NDArray[np.bool_] | None = None,
    last: tuple[str, list[Any]] | None = None,
) -> list[dict[str, Any]]:
    """Gymnasium's vector info (arrays with ``_key`` masks) as SB3's list of per-robot dicts.

    ``keys``: the entries to keep (None: all); ``rows``: only these robots (default: all);
    ``last``: an entry added after them to every robot's dict, (name, one value per robot).
    """
    if keys is None:
        names = [k for k in infos if not k.startswith("_")]
    else:
        names = [k for k in keys if k in infos]
    columns = [infos[k].tolist() if infos[k].ndim == 1 else list(infos[k]) for k in names]
    masks = [infos[f"_{k}"] for k in names]
    first = masks[0] if masks else None
    # the vector env's step entries share one mask: checked once
    distinct = [first] if all(mask is first for mask in masks) else {id(m): m for m in masks}.values()
    if all(mask is None or all(mask.tolist()) for mask in distinct):  # every robot, every entry
        if last is not None:
            names, columns = [*names, last[0]], [*columns, last[1]]
        rows_of_values = list(zip(*columns, strict=True)) if names else [()] * num_envs
        if rows is not None:
            rows_of_values = [rows_of_values[i] for i in rows.nonzero()[0].tolist()]
        return [dict(zip(names, values, strict=False)) for values in rows_of_values]  # of one length
    selected = range(num_envs) if rows is None else rows.nonzero()[0].tolist()
    info_list = [
        {k: values[i] for k, values, mask in zip(names, columns, masks, strict=True) if mask[i]} for i in selected
    ]
    if last is not None:
        for info, value in zip(info_list, last[1], strict=True):
            info[last[0]] = value
    return info_list
