"""run_episode / evaluate / ``cspr evaluate`` on the real env, and SB3's evaluate_policy."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from cspr_gym import physics
from cspr_gym.baselines.registry import evaluate, make_controller
from cspr_gym.cli import main
from cspr_gym.evaluation import run_episode
from cspr_gym.metrics import METRIC_KEYS
from cspr_gym.params import RobotParams
from cspr_gym.scenarios import make_env


class HoldStart:
    """A user's controller without the project's base class: the holding torques of one point.

    It reports the tensions it commands (the static ones) as ``last_tensions``, as the MPC does.
    """

    def __init__(self, params: RobotParams, observation_structure: dict[str, slice]) -> None:
        point = np.array([0.0, 0.0, -0.5])
        self.torque = physics.holding_torques(point, params).astype(np.float32)
        self.last_tensions = physics.static_tensions(point, params)

    def predict(self, observation, state=None, episode_start=None, deterministic=True):  # type: ignore[no-untyped-def]
        return self.torque.copy(), None


def test_run_episode_records_aligned_samples() -> None:
    env = make_env("hold")
    u = env.unwrapped
    ctrl = make_controller("feedforward", u.nominal_params, u.observation_structure)  # type: ignore[attr-defined]
    ep = run_episode(env, ctrl, seed=0)
    dt = float(u.dt)  # type: ignore[attr-defined]
    n = round(3.0 / dt)
    assert ep.time.shape == (n,) and ep.position.shape == (n, 3)
    np.testing.assert_allclose(ep.time, np.arange(1, n + 1) * dt)
    np.testing.assert_allclose(ep.reference_position, ep.reference.sample(ep.time)[0])
    assert np.all(ep.compute_times > 0.0) and ep.termination_reason is None
    np.testing.assert_allclose(ep.position, ep.reference_position, atol=1e-5)  # feed-forward holds the point
    again = run_episode(env, ctrl, seed=0)
    np.testing.assert_array_equal(again.position, ep.position)
    assert ep.commanded_tensions is None  # feed-forward does not report tensions


def test_evaluate_by_name_and_by_object() -> None:
    _, m = evaluate("feedforward", "line", seed=0)
    assert tuple(m) == METRIC_KEYS
    assert m["contour_error_max_m"] is not None and m["contour_error_max_m"] < 1e-5
    assert m["contour_error_line_max_m"] is not None and m["contour_error_line_max_m"] <= m["contour_error_max_m"]
    assert m["tension_min_n"] is not None and m["tension_min_n"] > 5.0
    user = HoldStart(RobotParams(), {})
    ep2, m2 = evaluate(user, "hold", seed=1)
    assert ep2.compute_times.size == ep2.time.size  # timed here, not by the controller
    assert m2["compute_time_mean_us"] is not None and m2["compute_time_mean_us"] > 0.0
    assert m2["contour_error_max_m"] is not None and m2["contour_error_max_m"] < 1e-5
    assert ep2.commanded_tensions is not None
    np.testing.assert_allclose(ep2.commanded_tensions, ep2.tensions, atol=1e-6)  # holding: plant = command
    assert m2["commanded_time_at_lower_bound_s"] == 0.0


def test_evaluate_unknown_names() -> None:
    with pytest.raises(ValueError, match=r"unknown controller 'nope'.*feedforward"):
        evaluate("nope", "hold")
    with pytest.raises(ValueError, match=r"unknown reference 'nope'.*circle"):
        evaluate("feedforward", "nope")
    with pytest.raises(ValueError, match="controller must"):
        evaluate(42, "hold")


def test_cli_json_and_plot(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out_json, out_png = tmp_path / "m.json", tmp_path / "fig.png"
    rc = main(["evaluate", "--controller", "feedforward", "--reference", "hold", "--seed", "3",
               "--json", str(out_json), "--plot", str(out_png)])  # fmt: skip
    assert rc == 0
    printed = capsys.readouterr().out
    assert "contour error, max" in printed and "mm" in printed
    record = json.loads(out_json.read_text())
    assert set(record) >= {"controller", "reference", "seed", "metrics"}
    assert (record["controller"], record["reference"], record["seed"]) == ("feedforward", "hold", 3)
    assert list(record["metrics"]) == list(METRIC_KEYS)
    assert record["metrics"]["overshoot_pct"] is None
    assert out_png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    import matplotlib.image

    assert matplotlib.image.imread(out_png).shape[:2] == (1500, 1300)


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--controller", "nope", "--reference", "hold"], "feedforward"),
        (["--controller", "feedforward", "--reference", "nope"], "lemniscate"),
        (["--controller", "feedforward", "--reference", "hold", "--plot", "x.jpg"], ".png"),
    ],
)
def test_cli_bad_input_exits_2(argv: list[str], message: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["evaluate", *argv]) == 2
    assert message in capsys.readouterr().err


def test_sb3_evaluate_policy_runs_our_controller() -> None:
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.monitor import Monitor

    env = Monitor(gym.make("CSPR-v0", reference="hold"))
    u = env.unwrapped
    ctrl = make_controller("feedforward", u.nominal_params, u.observation_structure)  # type: ignore[attr-defined]
    rewards, lengths = evaluate_policy(ctrl, env, n_eval_episodes=2, deterministic=True, return_episode_rewards=True)
    ours = run_episode(make_env("hold"), ctrl, seed=0)
    assert lengths == [ours.time.size] * 2
    np.testing.assert_allclose(rewards, [ours.rewards.sum()] * 2, atol=1e-6)  # Monitor rounds to 1e-6
