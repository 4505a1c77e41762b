"""Edges users hit: bad arguments named where they enter, actions that are not real torques, info on a
non-finite state, a failed first reset through gym.make, reset info, the render rate."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest

import cspr_gym  # noqa: F401  (registers CSPR-v0)
from cspr_gym.config import MAX_REWARD_WEIGHT, RewardWeights
from cspr_gym.disturbances import RandomizationConfig
from cspr_gym.envs import CSPREnv, CSPRVectorEnv
from cspr_gym.params import RobotParams

# --- item 8: arguments -----------------------------------------------------------------------


def test_reward_weights_as_a_mapping() -> None:
    env = CSPREnv("hold", reward_weights={"tracking": 2.0})
    assert env.config.reward_weights == RewardWeights(tracking=2.0)
    with pytest.raises(ValueError, match=r"unknown key\(s\) \['track'\]"):
        CSPREnv("hold", reward_weights={"track": 2.0})
    with pytest.raises(ValueError, match="reward_weights must be a RewardWeights or a mapping"):
        CSPREnv("hold", reward_weights=[1.0, 2.0])  # type: ignore[arg-type]


def test_reward_weight_that_would_overflow_is_refused() -> None:
    with pytest.raises(ValueError, match=r"reward weight tracking must be a number in \[0, 1e\+12\].*1e\+308"):
        RewardWeights(tracking=1e308)
    with pytest.raises(ValueError, match=r"reward weight tension must be a number.*'1'"):
        RewardWeights(tension="1")  # type: ignore[arg-type]
    # the largest allowed weight keeps a violent step finite
    env = CSPREnv("circle", reward_weights=RewardWeights(MAX_REWARD_WEIGHT, MAX_REWARD_WEIGHT, MAX_REWARD_WEIGHT))
    env.reset(seed=0)
    for _ in range(50):
        _, reward, terminated, _, _ = env.step(np.array([8.0, -8.0, 8.0], dtype=np.float32))
        assert np.isfinite(reward)
        if terminated:
            break


@pytest.mark.parametrize("name", ["params", "sensors", "disturbances"])
def test_empty_mapping_is_not_the_default(name: str) -> None:
    with pytest.raises(ValueError, match=f"{name} must be a"):
        CSPREnv("hold", **{name: {}})


def test_anchor_offset_that_would_fail_at_some_reset_is_refused_at_construction() -> None:
    with pytest.raises(ValueError, match=r"randomization.anchor_offset=0.3 m .* at most 0.05 m"):
        CSPREnv("hold", randomization=RandomizationConfig(anchor_offset=0.3))
    env = CSPREnv("hold", randomization=RandomizationConfig(anchor_offset=0.05))  # the largest that fits
    for seed in range(5):
        env.reset(seed=seed)


def test_messages_name_the_value() -> None:
    with pytest.raises(ValueError, match="'random--5'"):
        CSPREnv(reference="random--5")
    with pytest.raises(ValueError, match=r"mass must be a number.*'3' \(str\)"):
        RobotParams(mass="3")  # type: ignore[arg-type]
    assert RobotParams(mass=np.float64(3.0)).mass == 3.0


# --- item 9: actions -------------------------------------------------------------------------


@pytest.mark.parametrize(
    "action",
    [
        np.array([0.5 + 1e-3j, 0.0, 0.0]),
        np.ma.masked_array(np.zeros(3, dtype=np.float32), mask=[True, False, False]),
        np.array(["1", "2", "3"]),
    ],
    ids=["complex", "masked", "strings"],
)
def test_actions_that_are_not_real_torques(action: Any) -> None:
    for env in (CSPREnv("hold"), gym.make("CSPR-v0", reference="hold")):
        env.reset(seed=0)
        with pytest.raises(ValueError, match="action must be"):
            env.step(action)
    vec = CSPRVectorEnv(2, reference="hold")
    vec.reset(seed=0)
    with pytest.raises(ValueError, match="action must be"):
        vec.step(np.stack([action, action]) if not isinstance(action, np.ma.MaskedArray) else np.ma.stack([action] * 2))


# --- item 10: info after a non-finite state ------------------------------------------------

#: The keys the env's docstring allows to be non-finite, on the non_finite_state step only.
MAY_BE_NON_FINITE = {"position", "motor_angles", "motor_speeds", "tracking_error", "contour_error", "reward_tracking"}


def _non_finite_keys(info: dict[str, Any]) -> set[str]:
    bad = set()
    for key, value in info.items():
        try:
            arr = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            continue
        if not np.all(np.isfinite(arr)):
            bad.add(key)
    return bad


def test_info_after_a_non_finite_state_has_only_the_documented_non_finite_keys() -> None:
    # drums with next to no inertia: the first step's accelerations overflow
    env = CSPREnv("hold", params=RobotParams(motor_inertia=(1e-300, 1e-300, 1e-300)))
    _, info = env.reset(seed=0)
    assert _non_finite_keys(info) == set()
    obs, reward, terminated, _, info = env.step(np.array([8.0, -8.0, 8.0], dtype=np.float32))
    assert terminated and info["termination_reason"] == "non_finite_state" and reward == -1000.0
    assert np.all(np.isfinite(obs))
    bad = _non_finite_keys(info)
    assert bad and bad <= MAY_BE_NON_FINITE
    doc = CSPREnv.__doc__ or ""
    assert all(f"`{key}`" in doc for key in MAY_BE_NON_FINITE) and "only there" in doc


# --- item 11: a failed first reset through gym.make -------------------------------------------


def test_a_failed_first_reset_leaves_gym_make_usable() -> None:
    env = gym.make("CSPR-v0", reference="hold")
    with pytest.raises(ValueError, match="unknown reference 'bogus'"):
        env.reset(options={"reference": "bogus"})
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    for _ in range(3):
        obs, reward, *_ = env.step(np.zeros(3, dtype=np.float32))
        assert np.isfinite(reward)


# --- item 12: reset info ---------------------------------------------------------------------


def test_reset_info_has_the_starting_state() -> None:
    env = gym.make("CSPR-v0", reference="circle")
    _, info = env.reset(seed=0)
    state = env.unwrapped.state  # type: ignore[attr-defined]
    np.testing.assert_array_equal(info["position"], state[:3])
    np.testing.assert_array_equal(info["motor_angles"], state[6:9])
    np.testing.assert_array_equal(info["motor_speeds"], state[9:12])
    np.testing.assert_allclose(info["position"], env.unwrapped.reference.initial_position)  # type: ignore[attr-defined]
    vec = CSPRVectorEnv(2, reference="circle")
    _, infos = vec.reset(seed=0)
    np.testing.assert_array_equal(infos["position"][0], info["position"])


# --- item 15: the render rate ----------------------------------------------------------------


@pytest.mark.parametrize("frame_skip", [1, 5])
def test_render_fps_is_one_frame_per_agent_step_in_real_time(frame_skip: int) -> None:
    env = gym.make("CSPR-v0", reference="hold", frame_skip=frame_skip, render_mode="rgb_array")
    assert env.metadata["render_fps"] == pytest.approx(1.0 / (frame_skip * RobotParams().control_period))
    assert CSPREnv.metadata["render_fps"] == pytest.approx(1.0 / RobotParams().control_period)  # frame_skip 1
    env.reset(seed=0)
    env.step(np.zeros(3, dtype=np.float32))
    frame = env.render()
    assert frame is not None and frame.shape == (480, 480, 3)
    title = env.unwrapped._renderer._title.get_text()  # type: ignore[attr-defined]
    assert title.startswith(f"t = {frame_skip * RobotParams().control_period:.2f} s")
