"""A CleanRL-style loop: Gymnasium's SyncVectorEnv / AsyncVectorEnv and standard wrappers around CSPR-v0."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

import cspr_gym  # noqa: F401  (registers CSPR-v0)

#: The hold path lasts 3 s; at frame_skip 10 (20 ms) an episode is 150 agent steps.
EPISODE_STEPS = 150


def make_env(seed: int) -> Callable[[], gym.Env[Any, Any]]:
    """CleanRL's ``make_env`` thunk for continuous control."""

    def thunk() -> gym.Env[Any, Any]:
        env = gym.make("CSPR-v0", reference="hold", frame_skip=10)
        env = gym.wrappers.RecordEpisodeStatistics(env)
        env = gym.wrappers.ClipAction(env)
        env = gym.wrappers.NormalizeObservation(env)
        env = gym.wrappers.TransformObservation(env, lambda obs: np.clip(obs, -10, 10), env.observation_space)
        env = gym.wrappers.NormalizeReward(env, gamma=0.99)
        env = gym.wrappers.TransformReward(env, lambda reward: np.clip(reward, -10, 10))
        env.action_space.seed(seed)
        return env

    return thunk


@pytest.mark.parametrize("vector", ["sync", "async"])
def test_vector_env_with_standard_wrappers(vector: str) -> None:
    thunks = [make_env(i) for i in range(2)]
    envs = gym.vector.SyncVectorEnv(thunks) if vector == "sync" else gym.vector.AsyncVectorEnv(thunks)
    assert isinstance(envs.single_action_space, gym.spaces.Box)
    obs, _ = envs.reset(seed=0)
    rng = np.random.default_rng(0)
    lengths: list[int] = []
    dones = 0
    for _ in range(EPISODE_STEPS + 5):
        # actions beyond the torque box: ClipAction brings them in
        actions = rng.uniform(-12.0, 12.0, size=envs.action_space.shape).astype(np.float32)
        obs, rewards, terminations, truncations, infos = envs.step(actions)
        assert np.all(np.isfinite(obs)) and np.all(np.abs(obs) <= 10.0)
        assert np.all(np.isfinite(rewards))
        dones += int(np.sum(terminations | truncations))
        if "episode" in infos:
            lengths += [int(n) for n, done in zip(infos["episode"]["l"], infos["_episode"], strict=True) if done]
    envs.close()
    # random torques may throw the mass out of the workspace early; otherwise the path ends at 150
    assert len(lengths) == dones >= 2 and all(1 <= n <= EPISODE_STEPS for n in lengths)
