"""``cspr_gym.baselines.rl.load_agent``: the shipped agent as an SB3 model with its training wrappers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from stable_baselines3.common.evaluation import evaluate_policy

from cspr_gym.baselines.rl import DEFAULT_AGENT, load_agent


def test_evaluate_policy_on_the_shipped_agent() -> None:
    model, env = load_agent(reference="circle", scenario="realistic")
    assert env.observation_space == model.observation_space
    rewards, lengths = evaluate_policy(model, env, n_eval_episodes=1, return_episode_rewards=True)
    # 7 s of circle at the agent's 10 ms period: the env runs frame_skip=5 as in training.
    assert lengths == [700]
    # The agent tracks (about -13); the feed-forward it corrects (a zero action) drifts to about -1300.
    assert float(rewards[0]) > -50.0  # type: ignore[arg-type]


def test_load_agent_errors(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"has no config\.yml"):
        load_agent(tmp_path)
    (tmp_path / "config.yml").write_text((DEFAULT_AGENT / "config.yml").read_text())
    with pytest.raises(ValueError, match=r"has no vecnormalize\.pkl"):
        load_agent(tmp_path, reference="hold")


def test_load_agent_vector_of_envs() -> None:
    _, env = load_agent(n_envs=2, seed=3, reference="random")
    obs = env.reset()
    assert obs.shape == (2, *env.observation_space.shape)
    assert np.all(np.isfinite(obs))
