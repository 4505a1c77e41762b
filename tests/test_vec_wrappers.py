"""The native training pipeline (CSPRVecEnv + cspr_gym.vec_wrappers) against DummyVecEnv of wrapped single envs."""

from typing import Any

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from cspr_gym.commands.train import (
    HYPERPARAMS_DIR,
    load_hyperparams,
    make_envs,
)
from cspr_gym.scenarios import scenario_env_kwargs
from cspr_gym.vec_wrappers import VecAliveBonus, apply_vec_wrappers

PPO = load_hyperparams(HYPERPARAMS_DIR / "ppo-residual.yml")  # the native pipeline's wrappers


@pytest.mark.parametrize("scenario", ["nominal", "randomized"])
def test_native_pipeline_gives_the_dummy_pipelines_numbers(scenario: str) -> None:
    env_kwargs = {**PPO["env_kwargs"], **scenario_env_kwargs(scenario)}
    wrappers = PPO["env_wrapper"]
    dummy = make_envs(env_kwargs, wrappers, 3, 11, None, None, "dummy")
    native = make_envs(env_kwargs, wrappers, 3, 11, None, None, "native")
    assert native.observation_space == dummy.observation_space and native.action_space == dummy.action_space
    np.testing.assert_array_equal(native.reset(), dummy.reset())
    rng = np.random.default_rng(0)
    ended = 0
    for _ in range(900):
        actions = rng.uniform(-1.0, 1.0, (3, 3)).astype(np.float32)
        obs_n, rew_n, done_n, info_n = native.step(actions)
        obs_d, rew_d, done_d, info_d = dummy.step(actions)
        np.testing.assert_array_equal(obs_n, obs_d)
        np.testing.assert_array_equal(done_n, done_d)
        np.testing.assert_array_equal(rew_n, rew_d)
        assert rew_n.dtype == rew_d.dtype == np.float32
        for a, b in zip(info_n, info_d, strict=True):
            np.testing.assert_array_equal(a["residual_torque"], b["residual_torque"])
            assert a["TimeLimit.truncated"] == b["TimeLimit.truncated"]
            if "terminal_observation" in b:
                np.testing.assert_array_equal(a["terminal_observation"], b["terminal_observation"])
        ended += int(done_d.sum())
    assert ended >= 3  # the comparison covered episode ends


def test_vec_wrappers_reject_bad_input() -> None:
    native = make_envs({"reference": "random"}, PPO["env_wrapper"], 2, 0, None, None, "native")
    native.reset()
    with pytest.raises(ValueError, match=r"actions must be finite numbers in \[-1, 1\] of shape \(2, 3\)"):
        native.step(np.full((2, 3), np.nan, dtype=np.float32))
    with pytest.raises(ValueError, match=r"actions must be finite numbers in \[-1, 1\] of shape \(2, 3\)"):
        native.step(np.zeros((3, 3), dtype=np.float32))
    with pytest.raises(ValueError, match="has no VecEnv form"):
        make_envs({"reference": "random"}, ["gymnasium.wrappers.ClipAction"], 2, 0, None, None, "native")
    with pytest.raises(ValueError, match="termination_penalty must be a finite number >= 0"):
        apply_vec_wrappers(native, [{"cspr_gym.wrappers.AliveBonus": {"termination_penalty": -1.0}}])
    with pytest.raises(ValueError, match="vec_env must be one of"):
        make_envs({"reference": "random"}, None, 2, 0, None, None, "subproc")


def test_alive_bonus_penalizes_termination_only() -> None:
    class Fixed:  # a minimal VecEnv stand-in: two robots, one terminated, one truncated
        num_envs = 3
        observation_space = action_space = render_mode = None

        def step_wait(self) -> Any:
            infos = [{"TimeLimit.truncated": False}, {"TimeLimit.truncated": True}, {"TimeLimit.truncated": False}]
            return (
                np.zeros((3, 1)),
                np.array([-1.0, -1.0, -1.0], dtype=np.float32),
                np.array([True, True, False]),
                infos,
            )

    wrapped = VecAliveBonus.__new__(VecAliveBonus)
    wrapped.venv, wrapped.bonus, wrapped.termination_penalty = Fixed(), 1.0, 300.0  # type: ignore[assignment]
    _, rewards, _, _ = wrapped.step_wait()
    np.testing.assert_array_equal(rewards, [-301.0, 0.0, 0.0])
    assert rewards.dtype == np.float64  # cast to float32 once, at the end of the chain


def test_sealed_chain_passes_seeds_and_shows_its_monitor() -> None:
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import VecNormalize

    def build() -> Any:
        return VecNormalize(make_envs({"reference": "random"}, PPO["env_wrapper"], 2, 0, None, None, "native"))

    def paths(env: Any, seed: int) -> list[str]:
        env.seed(seed)
        env.reset()
        return [info["reference_name"] for info in env.venv.reset_infos]

    a, b = build(), build()
    assert paths(a, 7) == paths(b, 7)  # the seed reached the robots: the same random paths
    assert paths(a, 8) != paths(b, 7)
    sealed = a.venv
    assert sealed.env_is_wrapped(Monitor) == [True, True]  # evaluate_policy reads VecMonitor's episodes
    structure = sealed.get_attr("observation_structure")[0]
    assert set(structure) == {"error", "velocity_error", "integral_error"}  # the features', not the raw env's
    assert len(sealed.reset_infos) == 2 and "reference_name" in sealed.reset_infos[0]
