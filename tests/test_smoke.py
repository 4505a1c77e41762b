import gymnasium as gym
import numpy as np

import cspr_gym  # noqa: F401


def test_make_registers_and_steps() -> None:
    env = gym.make("CSPR-v0")
    obs, info = env.reset(seed=0)
    assert obs.shape == env.observation_space.shape
    obs, reward, terminated, truncated, info = env.step(np.zeros(3, dtype=np.float32))
    assert np.isfinite(reward)
    assert set(info) >= {"tensions", "tension_violation", "slack", "cost", "tracking_error", "contour_error"}
