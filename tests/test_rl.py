"""The RL side: wrappers, the training pipeline (smoke run), the shipped agent as a controller."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import yaml

import cspr_gym  # noqa: F401
from cspr_gym import physics
from cspr_gym.baselines.feedforward import FeedForward
from cspr_gym.baselines.rl import DEFAULT_AGENT, RLController
from cspr_gym.cli import main
from cspr_gym.commands.train import Args, agent_report, export_agent, load_hyperparams, train
from cspr_gym.wrappers import (
    AliveBonus,
    FixedReferences,
    Residual,
    ResidualFeedForward,
    TrackingErrorObservation,
    TrackingFeatures,
    apply_wrappers,
    wrapper_specs,
)

HYPERPARAMS = Path(__file__).resolve().parent.parent / "train" / "hyperparams"


def _env(**kwargs: object) -> Any:
    return gym.make("CSPR-v0", **{"reference": "circle", **kwargs})


# --- wrappers ------------------------------------------------------------------------------


def test_residual_zero_action_is_feedforward() -> None:
    env = ResidualFeedForward(_env(), mode="force", limit=20.0)
    plain = _env()
    u = plain.unwrapped
    ff = FeedForward(u.nominal_params, u.observation_structure)
    obs_w, _ = env.reset(seed=0)
    obs_p, _ = plain.reset(seed=0)
    assert env.action_space.low.tolist() == [-1, -1, -1] and env.action_space.high.tolist() == [1, 1, 1]
    for _ in range(200):
        obs_w, *_ = env.step(np.zeros(3, dtype=np.float32))
        obs_p, *_ = plain.step(ff.predict(obs_p)[0])
    np.testing.assert_array_equal(obs_w, obs_p)


@pytest.mark.parametrize("mode", ["force", "torque"])
def test_residual_correction_is_the_scaled_action(mode: str) -> None:
    env = _env()
    u = env.unwrapped
    obs, _ = env.reset(seed=0)
    res = Residual(u.nominal_params, u.observation_structure, mode=mode, limit=7.0, bound_tensions=False)
    action = np.array([0.5, -0.25, 1.0])
    ff, correction = res.torques(obs, action)
    s = u.observation_structure
    np.testing.assert_allclose(
        ff,
        physics.feedforward_torques(
            obs[s["reference_position"]], obs[s["reference_velocity"]], obs[s["reference_acceleration"]], u.params
        ),
    )
    if mode == "torque":
        np.testing.assert_allclose(correction, 7.0 * action)
    else:  # the extra tensions exert the force 7 N · action on the mass: -V·ΔT (Eq. 1)
        tensions = correction / np.asarray(u.params.drum_radius)
        v = physics.structure_matrix(obs[s["reference_position"]], u.params)
        np.testing.assert_allclose(-v @ tensions, 7.0 * action, atol=1e-12)
    # actions are clipped to [-1, 1]
    np.testing.assert_allclose(res.torques(obs, 3 * action)[1], res.torques(obs, np.clip(3 * action, -1, 1))[1])


@pytest.mark.parametrize("mode", ["force", "torque"])
def test_residual_keeps_commanded_tensions_in_bounds(mode: str) -> None:
    env = _env(reference="lemniscate")
    u = env.unwrapped
    s = u.observation_structure
    res = Residual(u.nominal_params, u.observation_structure, mode=mode, limit=100.0 if mode == "force" else 5.0)
    obs, _ = env.reset(seed=0)
    rng = np.random.default_rng(0)
    hit_bound = False
    for _ in range(300):
        ff, correction = res.torques(obs, rng.choice([-1.0, 1.0], size=3))
        t_ff = physics.inverse_dynamics_tensions(
            obs[s["reference_position"]], obs[s["reference_acceleration"]], u.params
        )
        commanded = t_ff + correction / np.asarray(u.params.drum_radius)
        assert np.all(commanded >= u.params.tension_min - 1e-9) and np.all(commanded <= u.params.tension_max + 1e-9)
        hit_bound |= bool(np.any(np.isclose(commanded, u.params.tension_min)))
        obs, *_ = env.step((ff + 0.0 * correction).astype(np.float32))
    assert hit_bound


def test_residual_errors() -> None:
    env = _env()
    u = env.unwrapped
    with pytest.raises(ValueError, match="residual mode must be one of"):
        Residual(u.nominal_params, u.observation_structure, mode="tension")
    with pytest.raises(ValueError, match="residual limit must be > 0"):
        Residual(u.nominal_params, u.observation_structure, limit=0.0)
    wrapped = ResidualFeedForward(env)
    with pytest.raises(RuntimeError, match="reset"):
        wrapped.step(np.zeros(3))
    wrapped.reset(seed=0)
    with pytest.raises(ValueError, match="3 finite numbers"):
        wrapped.step(np.array([np.nan, 0.0, 0.0]))


def test_tracking_features() -> None:
    env = _env()
    u = env.unwrapped
    s = u.observation_structure
    f = TrackingFeatures(s, dt=0.01, error_limit=0.05, integral_limit=0.002)
    obs = np.zeros(u.observation_space.shape[0])
    obs[s["reference_position"]] = [0.01, -0.2, 0.0]  # 10 mm, then clipped at 50 mm
    obs[s["reference_velocity"]] = [0.1, 0.0, 0.0]
    obs[s["position"]] = [0.0, 0.0, 0.0]
    x = f(obs)
    np.testing.assert_allclose(x[f.structure["error"]], [0.01, -0.05, 0.0], atol=1e-7)
    np.testing.assert_allclose(x[f.structure["velocity_error"]], [0.1, 0.0, 0.0], atol=1e-7)
    np.testing.assert_allclose(x[f.structure["integral_error"]], [1e-4, -2e-3, 0.0], atol=1e-7)
    x = f(obs)  # the integral grows by e·dt and is clamped (anti-windup)
    np.testing.assert_allclose(x[f.structure["integral_error"]], [2e-4, -2e-3, 0.0], atol=1e-7)
    f.reset()
    np.testing.assert_allclose(f(obs)[f.structure["integral_error"]], [1e-4, -2e-3, 0.0], atol=1e-7)
    obs[s["position"]] = np.nan  # an unresolved reading: bounded, finite features
    assert np.all(np.isfinite(f(obs)))
    with pytest.raises(ValueError, match="unknown observation blocks"):
        TrackingFeatures(s, dt=0.01, keep=("tensions",))
    with pytest.raises(ValueError, match="dt must be > 0"):
        TrackingFeatures(s, dt=0.0)


def test_tracking_error_observation_wrapper() -> None:
    env = TrackingErrorObservation(ResidualFeedForward(_env(frame_skip=5)))
    obs, _ = env.reset(seed=0)
    assert obs.shape == env.observation_space.shape == (15,)
    assert set(env.observation_structure) == {
        "error",
        "velocity_error",
        "integral_error",
        "position",
        "reference_acceleration",
    }
    for _ in range(3):
        obs, *_ = env.step(np.zeros(3, dtype=np.float32))
    assert env.observation_space.contains(obs)


def test_alive_bonus_and_fixed_references() -> None:
    env = AliveBonus(_env(), bonus=2.5)
    plain = _env()
    env.reset(seed=0)
    plain.reset(seed=0)
    a = np.zeros(3, dtype=np.float32)
    assert env.step(a)[1] == pytest.approx(plain.step(a)[1] + 2.5)
    with pytest.raises(ValueError, match="bonus must be"):
        AliveBonus(_env(), bonus=-1.0)
    with pytest.raises(ValueError, match="termination_penalty must be"):
        AliveBonus(_env(), termination_penalty=float("nan"))
    # zero torques: the mass falls out of the workspace; the last step carries the penalty
    falling = AliveBonus(_env(reference="hold", frame_skip=10), bonus=1.0, termination_penalty=300.0)
    plain = _env(reference="hold", frame_skip=10)
    falling.reset(seed=0)
    plain.reset(seed=0)
    for _ in range(200):
        _, r, terminated, _, info = falling.step(a)
        r_plain = plain.step(a)[1]
        assert r == pytest.approx(r_plain + (-300.0 if terminated else 1.0))
        if terminated:
            break
    assert terminated and info["termination_reason"] == "left_workspace"
    cyc = FixedReferences(_env(), ["random-5", "hold"], seeds=[1, 2])
    names = [cyc.reset()[1]["reference_name"] for _ in range(3)]
    assert names == ["random-5", "hold", "random-5"]
    with pytest.raises(ValueError, match="non-empty list"):
        FixedReferences(_env(), [])


def test_wrapper_specs_follow_rl_zoo() -> None:
    hp = load_hyperparams(HYPERPARAMS / "ppo-residual.yml")
    specs = wrapper_specs(hp["env_wrapper"])
    assert [name.rpartition(".")[2] for name, _ in specs] == [
        "ResidualFeedForward",
        "TrackingErrorObservation",
        "AliveBonus",
    ]
    bounded = wrapper_specs(load_hyperparams(HYPERPARAMS / "ppo.yml")["env_wrapper"])
    assert [name.rpartition(".")[2] for name, _ in bounded] == [
        "TrainingPaths",
        "BoundedResidualFeedback",
        "TrackingErrorObservation",
        "LogTrackingReward",
        "PlantBoundsCost",
        "AliveBonus",
    ]
    env = apply_wrappers(_env(), hp["env_wrapper"])
    assert isinstance(env, AliveBonus)
    assert wrapper_specs("gymnasium.wrappers.RescaleAction") == [("gymnasium.wrappers.RescaleAction", {})]
    with pytest.raises(ValueError, match="env_wrapper entry"):
        wrapper_specs([{"a.B": {}, "c.D": {}}])
    with pytest.raises(ValueError, match="cannot import env_wrapper"):
        apply_wrappers(_env(), "cspr_gym.wrappers.NoSuchWrapper")


@pytest.mark.parametrize(
    "name", ["ppo.yml", "ppo-residual.yml", "ablations/ppo-no-cost.yml", "ablations/ppo-no-margin.yml"]
)
def test_hyperparameter_files_train_on_random_paths(name: str) -> None:
    hp = load_hyperparams(HYPERPARAMS / name)
    assert hp["env_kwargs"]["reference"] == "random"
    assert hp["policy"] == "MlpPolicy"
    env = apply_wrappers(_env(reference="random", frame_skip=5), hp["env_wrapper"])
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)


def test_ppo_is_the_only_algorithm(tmp_path: Path) -> None:
    # SAC and TD3 never reached a working agent (docs/rl.md): not offered
    assert Args().algo == "ppo"
    with pytest.raises(SystemExit) as exc:
        main(["train", "--algo", "sac", "--out", str(tmp_path / "s")])
    assert exc.value.code == 2
    assert not (HYPERPARAMS / "sac.yml").exists() and not (HYPERPARAMS / "td3.yml").exists()


# --- training smoke run (the same code path as the full run) --------------------------------


@pytest.mark.slow
def test_training_smoke_run_is_complete_and_reproducible(
    tmp_path: Path, small_hyperparams: Callable[..., Path], policy_weights: Callable[[Path], dict[str, Any]]
) -> None:
    hp = small_hyperparams(
        "ppo.yml",
        "ppo_small.yml",
        n_steps=150,
        batch_size=100,
        n_epochs=1,
        n_envs=2,
        policy_kwargs="dict(net_arch=[16, 16])",
    )
    common: dict[str, Any] = dict(
        algo="ppo",
        seed=3,
        total_timesteps=1200,
        hyperparams=str(hp),
        scenario="randomized",
        eval_freq=600,
        eval_episodes=1,
        checkpoint_freq=600,
        progress_bar=False,
    )
    out = train(Args(**common, out=str(tmp_path / "a")), "test")  # type: ignore[arg-type]
    for name in (
        "best_model.zip",
        "vecnormalize.pkl",
        "final_model.zip",
        "config.yml",
        "command.txt",
        "versions.json",
        "learning_curve.png",
        "evaluations.npz",
        "training.json",
        "checkpoints/rl_model_600_steps.zip",
        "checkpoints/rl_model_vecnormalize_600_steps.pkl",
    ):
        assert (out / name).is_file(), name
    assert any((out / "tb").iterdir())
    versions = json.loads((out / "versions.json").read_text())
    assert versions["seed"] == 3 and "stable-baselines3" in versions and "git_commit" in versions
    config = yaml.safe_load((out / "config.yml").read_text())
    assert config["env_kwargs"]["reference"] == "random" and config["scenario"] == "randomized"
    assert [r.rpartition("-")[0] for r in config["eval_references"]] == ["validation-1000000"]
    summary = json.loads((out / "training.json").read_text())
    assert summary["cpu_time_s"] > 0 and summary["wall_time_s"] > 0

    # same seed, same agent
    again = train(Args(**common, out=str(tmp_path / "b")), "test")  # type: ignore[arg-type]
    pa = policy_weights(out / "final_model.zip")
    pb = policy_weights(again / "final_model.zip")
    assert all(np.array_equal(pa[k], pb[k]) for k in pa)

    # resume from a checkpoint
    resumed = train(
        Args(
            **{**common, "total_timesteps": 300},
            out=str(tmp_path / "c"),  # type: ignore[arg-type]
            resume=str(out / "checkpoints" / "rl_model_600_steps.zip"),
        ),
        "test",
    )
    assert json.loads((resumed / "training.json").read_text())["total_timesteps"] >= 900

    # the exported run is a controller behind predict()
    agent = export_agent(out, tmp_path / "agent")
    env = _env()
    u = env.unwrapped
    ctrl = RLController(u.nominal_params, u.observation_structure, agent)
    obs, _ = env.reset(seed=0)
    action, state = ctrl.predict(obs)
    assert action.shape == (3,) and action.dtype == np.float32 and state is None
    _controller_reproduces_the_training_pipeline(agent)


def _controller_reproduces_the_training_pipeline(agent: Path) -> None:
    """RLController on raw observations at 2 ms = the model on the wrapped env at its frame_skip."""
    import pickle

    from stable_baselines3 import PPO

    from cspr_gym.baselines.registry import evaluate
    from cspr_gym.scenarios import scenario_env_kwargs
    from cspr_gym.training_paths import evaluation_wrappers

    config = yaml.safe_load((agent / "config.yml").read_text())
    kwargs = scenario_env_kwargs("realistic")
    env = apply_wrappers(
        gym.make("CSPR-v0", reference="step", frame_skip=5, **kwargs), evaluation_wrappers(config["env_wrapper"])
    )
    with (agent / "vecnormalize.pkl").open("rb") as fh:
        normalizer = pickle.load(fh)
    model = PPO.load(agent / "model.zip")
    obs, _ = env.reset(seed=4)
    positions = []
    while True:
        action, _ = model.predict(normalizer.normalize_obs(obs[None])[0].astype(np.float32), deterministic=True)
        obs, _, terminated, truncated, info = env.step(action)
        positions.append(info["position"])
        if terminated or truncated:
            break
    episode, _ = evaluate(lambda p, s: RLController(p, s, agent), "step", seed=4, **kwargs)
    np.testing.assert_array_equal(episode.position[4::5], np.array(positions))


def test_training_errors(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="does not exist"):
        load_hyperparams(tmp_path / "none.yml")
    (tmp_path / "bad.yml").write_text("Pendulum-v1: {}\n")
    with pytest.raises(ValueError, match="no entry 'CSPR-v0'"):
        load_hyperparams(tmp_path / "bad.yml")
    data = yaml.safe_load((HYPERPARAMS / "ppo.yml").read_text())
    data["CSPR-v0"]["env_kwargs"]["reference"] = "circle"
    (tmp_path / "circle.yml").write_text(yaml.safe_dump(data))
    with pytest.raises(ValueError, match=r"reference=.random"):
        train(Args(hyperparams=str(tmp_path / "circle.yml"), out=str(tmp_path / "x")), "test")
    assert main(["train", "--eval-freq", "0", "--out", str(tmp_path / "y")]) == 2


# --- the shipped agent ------------------------------------------------------------------------


def test_shipped_agent_has_its_provenance() -> None:
    for name in (
        "model.zip",
        "vecnormalize.pkl",
        "config.yml",
        "command.txt",
        "versions.json",
        "learning_curve.png",
        "metrics.json",
    ):
        assert (DEFAULT_AGENT / name).is_file(), name
    size = sum(p.stat().st_size for p in DEFAULT_AGENT.iterdir())
    assert size < 5e6
    config = yaml.safe_load((DEFAULT_AGENT / "config.yml").read_text())
    assert config["env_kwargs"]["reference"] == "random"


@pytest.mark.slow
@pytest.mark.parametrize(("scenario", "target_mm"), [("nominal", 10.0), ("realistic", 15.0)])
def test_shipped_agent_meets_its_target_on_the_circle(tmp_path: Path, scenario: str, target_mm: float) -> None:
    out = tmp_path / "rl.json"
    args = ["evaluate", "--controller", "rl", "--reference", "circle", "--scenario", scenario, "--json", str(out)]
    assert main(args) == 0
    metrics = json.loads(out.read_text())["metrics"]
    assert metrics["contour_error_rms_m"] <= target_mm * 1e-3
    assert metrics["time_slack_s"] == 0.0


def test_evaluate_policy_runs_the_rl_controller() -> None:
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.monitor import Monitor

    env = Monitor(_env(reference="hold"))
    u = env.unwrapped
    ctrl = RLController(u.nominal_params, u.observation_structure)
    mean, _std = evaluate_policy(ctrl, env, n_eval_episodes=1, deterministic=True)  # type: ignore[arg-type,misc]
    assert np.isfinite(mean) and mean > -50.0


def test_rl_controller_errors(tmp_path: Path) -> None:
    env = _env()
    u = env.unwrapped
    with pytest.raises(ValueError, match=r"has no config\.yml"):
        RLController(u.nominal_params, u.observation_structure, tmp_path)
    with pytest.raises(ValueError, match="call_period"):
        RLController(u.nominal_params, u.observation_structure, call_period=0.003)
    ctrl = RLController(u.nominal_params, u.observation_structure)
    with pytest.raises(ValueError, match="observation must have shape"):
        ctrl.predict(np.zeros(5))


def test_agent_report_is_reproduced_by_its_command() -> None:
    """metrics.json of the shipped agent is what ``cspr agent-report`` measures (circle, nominal)."""
    shipped = json.loads((DEFAULT_AGENT / "metrics.json").read_text())
    row = next(
        r
        for r in shipped["results"]
        if r["controller"] == "rl" and r["reference"] == "circle" and r["scenario"] == "nominal"
    )
    from cspr_gym.evaluation import evaluate

    env = _env()
    u = env.unwrapped
    _, metrics = evaluate(RLController(u.nominal_params, u.observation_structure), "circle", seed=row["seed"])
    assert metrics["contour_error_rms_m"] == pytest.approx(row["metrics"]["contour_error_rms_m"], rel=1e-6)


@pytest.mark.slow
def test_agent_report_covers_the_four_paths_in_both_scenarios(tmp_path: Path) -> None:
    import shutil

    agent = tmp_path / "agent"
    shutil.copytree(DEFAULT_AGENT, agent)
    report = agent_report(agent)
    cells = {(r["scenario"], r["reference"], r["controller"]) for r in report["results"]}
    assert cells == {
        (s, p, c)
        for s in ("nominal", "realistic")
        for p in ("step", "circle", "lemniscate", "line")
        for c in ("rl", "feedforward")
    }
    assert json.loads((agent / "metrics.json").read_text()) == report
    shipped = json.loads((DEFAULT_AGENT / "metrics.json").read_text())
    assert [r["metrics"]["contour_error_rms_m"] for r in shipped["results"]] == pytest.approx(
        [r["metrics"]["contour_error_rms_m"] for r in report["results"]], rel=1e-6
    )


@pytest.mark.slow
def test_native_vec_env_trains_the_same_agent(
    tmp_path: Path, small_hyperparams: Callable[..., Path], policy_weights: Callable[[Path], dict[str, Any]]
) -> None:
    # one batched simulation (--vec-env native) gives the agent DummyVecEnv's numbers: same weights
    hp = small_hyperparams(  # ppo-residual.yml: TrainingPaths needs single envs
        "ppo-residual.yml",
        "ppo_small.yml",
        n_envs=3,
        n_steps=64,
        batch_size=64,
        n_epochs=2,
        policy_kwargs="dict(net_arch=[16, 16])",
    )
    common: dict[str, Any] = dict(
        algo="ppo",
        seed=5,
        total_timesteps=384,
        hyperparams=str(hp),
        scenario="randomized",
        eval_freq=192,
        eval_episodes=1,
        checkpoint_freq=10_000,
        progress_bar=False,
    )
    runs = {kind: train(Args(**common, vec_env=kind, out=str(tmp_path / kind)), "test") for kind in ("dummy", "native")}
    weights = {kind: policy_weights(out / "final_model.zip") for kind, out in runs.items()}
    assert all(np.array_equal(weights["dummy"][k], weights["native"][k]) for k in weights["dummy"])
    assert list((runs["native"] / "monitor").glob("*.monitor.csv"))
    assert yaml.safe_load((runs["native"] / "config.yml").read_text())["args"]["vec_env"] == "native"
    with pytest.raises(SystemExit) as exc:  # argparse: unknown choice
        main(["train", "--vec-env", "subproc", "--out", str(tmp_path / "z")])
    assert exc.value.code == 2


# --- the rl-bounded agent (baselines/agents/ppo-bounded) ------------------------------------


@pytest.mark.slow
def test_rl_bounded_meets_the_step_and_nominal_targets() -> None:
    """docs/rl.md's targets on the paper's paths: step overshoot <= 10 % and settling within 1.5x
    the paper's MPC (0.81 s); nominal circle within 2 mm contour RMS; no slack."""
    from cspr_gym.baselines.registry import evaluate

    _, step = evaluate("rl-bounded", "step", seed=0, scenario="realistic")
    assert step["overshoot_pct"] is not None and step["overshoot_pct"] <= 10.0
    assert step["settling_time_s"] is not None and step["settling_time_s"] <= 1.5 * 0.81
    assert step["time_slack_s"] == 0.0
    _, circle = evaluate("rl-bounded", "circle", seed=0)
    assert circle["contour_error_rms_m"] <= 2e-3 and circle["time_slack_s"] == 0.0


def test_rl_bounded_agent_has_its_provenance_and_its_metrics_are_reproduced() -> None:
    from cspr_gym.baselines.rl import BOUNDED_AGENT
    from cspr_gym.evaluation import evaluate

    for name in ("model.zip", "vecnormalize.pkl", "config.yml", "command.txt", "versions.json", "metrics.json"):
        assert (BOUNDED_AGENT / name).is_file(), name
    config = yaml.safe_load((BOUNDED_AGENT / "config.yml").read_text())
    assert config["args"]["seed"] == 13 and config["scenario"] == "randomized"
    assert wrapper_specs(config["env_wrapper"])[0][0] == "cspr_gym.training_paths.TrainingPaths"
    shipped = json.loads((BOUNDED_AGENT / "metrics.json").read_text())
    row = next(r for r in shipped["results"] if r["controller"] == "rl" and r["reference"] == "line")
    env = _env()
    u = env.unwrapped
    ctrl = RLController(u.nominal_params, u.observation_structure, BOUNDED_AGENT)
    _, metrics = evaluate(ctrl, "line", seed=row["seed"])
    assert metrics["contour_error_rms_m"] == pytest.approx(row["metrics"]["contour_error_rms_m"], rel=1e-6)


# --- the rl-mpc agent: a residual on mpc-ff (baselines/residual.py, baselines/agents/ppo-mpc) -------


def _mpc_env(reference: str = "lemniscate-2s", scenario: str = "realistic") -> Any:
    from cspr_gym.baselines.registry import ENV_REQUIREMENTS
    from cspr_gym.scenarios import make_env

    return make_env(reference, scenario=scenario, **ENV_REQUIREMENTS["mpc-ff"])


def test_mpc_residual_with_a_zero_action_is_mpc_ff() -> None:
    """A path where mpc-ff's tensions reach its bounds (realistic: payload, friction, elastic cables)."""
    from cspr_gym.baselines.registry import make_controller
    from cspr_gym.baselines.residual import MPCResidualFeedback

    env, plain = MPCResidualFeedback(_mpc_env()), _mpc_env()
    u = plain.unwrapped
    mpc = make_controller("mpc-ff", u.nominal_params, u.observation_structure)
    obs_w, _ = env.reset(seed=2)
    obs_p, _ = plain.reset(seed=2)
    mpc.reset()
    for _ in range(400):
        obs_w, *_, info_w = env.step(np.zeros(3, dtype=np.float32))
        obs_p, *_, info_p = plain.step(mpc.predict(obs_p)[0])
        np.testing.assert_array_equal(info_w["commanded_torque"], info_p["commanded_torque"])
        assert not np.any(info_w["residual_torque"])
    np.testing.assert_array_equal(obs_w, obs_p)
    obs_w, _ = env.reset(seed=2)  # the reset restarts the MPC: the same episode again
    obs_p, _ = plain.reset(seed=2)
    mpc.reset()
    for _ in range(50):
        obs_w, *_ = env.step(np.zeros(3, dtype=np.float32))
        obs_p, *_ = plain.step(mpc.predict(obs_p)[0])
    np.testing.assert_array_equal(obs_w, obs_p)


def test_mpc_residual_correction_is_the_force_projected_onto_the_box() -> None:
    from cspr_gym.baselines.residual import MPCResidual

    env = _mpc_env("circle")
    u = env.unwrapped
    prm = u.nominal_params
    res = MPCResidual(prm, u.observation_structure, limit=10.0, margin_low=0.3, margin_high=0.3, friction_margin=0.5)
    obs, _ = env.reset(seed=0)
    rng = np.random.default_rng(0)
    for k in range(60):
        a = rng.uniform(-1.0, 1.0, 3) if k % 2 else np.zeros(3)
        base, correction = res.torques(obs, a)
        t_mpc, total = res.tensions(np.asarray(obs, dtype=np.float64), a)
        low, high = res.bounds(np.asarray(obs, dtype=np.float64))
        assert np.all((total >= np.minimum(low, t_mpc)) & (total <= np.maximum(high, t_mpc)))
        if k % 2 == 0:
            assert not np.any(correction)
        obs, *_ = env.step((base + correction).astype(np.float32))
    # inside the box the extra tensions exert the action's force on the mass: -V(p_ref)·ΔT = limit·a (Eq. 1)
    a = np.array([0.1, -0.2, 0.05])
    res.torques(obs, a)
    t_mpc, total = res.tensions(np.asarray(obs, dtype=np.float64), a)
    v_ref = physics.structure_matrix(np.asarray(obs[u.observation_structure["reference_position"]], float), prm)
    np.testing.assert_allclose(-v_ref @ (total - t_mpc), 10.0 * a, atol=1e-9)
    with pytest.raises(ValueError, match="base must be one of"):
        MPCResidual(prm, u.observation_structure, base="pid")
    with pytest.raises(ValueError, match="frame_skip=1"):
        from cspr_gym.baselines.residual import MPCResidualFeedback

        MPCResidualFeedback(_env(frame_skip=5, preview_steps=90))


def test_zero_mean_policy_starts_at_a_zero_action() -> None:
    from stable_baselines3 import PPO

    from cspr_gym.baselines.residual import MPCResidualFeedback, ZeroMeanPolicy

    env = MPCResidualFeedback(_mpc_env("circle"))
    model = PPO(ZeroMeanPolicy, env, seed=0, n_steps=64, batch_size=32, n_epochs=1, device="cpu")
    obs = np.random.default_rng(0).normal(size=(5, *model.observation_space.shape)).astype(np.float32)
    action, _ = model.predict(obs, deterministic=True)
    assert not np.any(action)
    model.learn(64)  # and it learns: the first update moves the mean
    assert np.any(model.predict(obs, deterministic=True)[0])


def test_rl_mpc_controller_applies_the_training_transform() -> None:
    """RLController on raw observations commands what the agent does in its wrapped training env."""
    from cspr_gym.baselines.registry import ENV_REQUIREMENTS
    from cspr_gym.baselines.rl import MPC_AGENT, load_agent

    model, venv = load_agent(MPC_AGENT, reference="lemniscate-2s", scenario="realistic")
    plain = _mpc_env()
    u = plain.unwrapped
    ctrl = RLController(u.nominal_params, u.observation_structure, MPC_AGENT)
    assert ENV_REQUIREMENTS["rl-mpc"] == ENV_REQUIREMENTS["mpc-ff"]
    venv.seed(0)  # the episode both run: seed 0 (the envs' first reset, wherever it happened, drew theirs)
    obs_v = venv.reset()
    obs_p, _ = plain.reset(seed=0)
    ctrl.reset()
    hold = ctrl.residual.hold  # control periods per decision: the action is held, the MPC acts at each
    moved = 0.0
    for _ in range(300 // hold):
        action, _ = model.predict(obs_v, deterministic=True)
        obs_v, _, _, infos = venv.step(action)
        for _ in range(hold):
            obs_p, *_, info_p = plain.step(ctrl.predict(obs_p)[0])
        np.testing.assert_array_equal(infos[0]["commanded_torque"], info_p["commanded_torque"])
        moved = max(moved, float(np.abs(action).max()))
    assert moved > 0.0  # the trained agent does act on mpc-ff's command
    twin = ctrl.clone()  # a twin has its own MPC: stepping it leaves the original's state alone
    twin.predict(obs_p)
    assert twin.residual.mpc is not ctrl.residual.mpc


def test_rl_mpc_agent_files_are_present_and_loadable() -> None:
    from cspr_gym.baselines.rl import MPC_AGENT

    for name in ("model.zip", "vecnormalize.pkl", "config.yml", "command.txt", "versions.json", "training.json"):
        assert (MPC_AGENT / name).is_file(), name
    assert (MPC_AGENT / "learning_curve.png").is_file()
    config = yaml.safe_load((MPC_AGENT / "config.yml").read_text())
    assert config["args"]["seed"] == 13 and config["scenario"] == "randomized-dynamics"
    assert config["hyperparams"]["policy"] == "cspr_gym.baselines.residual:ZeroMeanPolicy"
    names = [name for name, _ in wrapper_specs(config["env_wrapper"])]
    assert names[:2] == ["cspr_gym.training_paths.TrainingPaths", "cspr_gym.baselines.residual.MPCResidualFeedback"]
    assert json.loads((MPC_AGENT / "training.json").read_text())["cpu_time_s"] <= 45 * 60


def test_mpc_residual_offset_hold_and_the_twin_of_the_base() -> None:
    """The offset moves the MPC's reference; a decision is held for ``hold`` periods; with ``baseline``
    the twin under mpc-ff alone makes the relative reward of a zero action exactly zero."""
    from cspr_gym.baselines.residual import MPCResidual, MPCResidualFeedback
    from cspr_gym.bounded_residual import LogTrackingReward, PlantBoundsCost

    def chain(**options: Any) -> Any:
        env = MPCResidualFeedback(_mpc_env("circle"), **options)
        env = LogTrackingReward(env, weight=0.05, scale=1e-4, contour_weight=0.2, relative=True)
        return PlantBoundsCost(env, relative=True)

    env = chain(limit=0.0, offset_limit=1e-3, hold=4, baseline=True)
    assert env.action_space.shape == (3,)
    env.reset(seed=1)
    for _ in range(30):
        _, reward, *_, info = env.step(np.zeros(3, dtype=np.float32))
        assert reward == 0.0 and info["baseline"]["contour_error"] == info["contour_error"]
    assert info["time"] == pytest.approx(30 * 4 * 0.002)
    env.reset()  # a reset without a seed seeds the twin alike
    rewards = [env.step(np.array([0.0, 0.0, 0.3], np.float32))[1] for _ in range(30)]
    assert any(r != 0.0 for r in rewards)
    # the offset is what the MPC sees: the same as an MPC given the moved reference
    u = _mpc_env("circle").unwrapped
    res = MPCResidual(u.nominal_params, u.observation_structure, limit=0.0, offset_limit=2e-3)
    twin = MPCResidual(u.nominal_params, u.observation_structure, limit=0.0, offset_limit=2e-3)
    obs = np.asarray(_mpc_env("circle").reset(seed=0)[0], dtype=np.float64)
    moved = obs.copy()
    s = u.observation_structure
    moved[s["reference_position"]] += [0.0, 0.0, 1e-3]
    moved[s["preview"]] += np.tile([0.0, 0.0, 1e-3], 90)
    np.testing.assert_array_equal(res.torques(obs, [0.0, 0.0, 0.5])[0], twin.torques(moved, [0.0, 0.0, 0.0])[0])
    with pytest.raises(ValueError, match="both 0"):
        MPCResidual(u.nominal_params, s, limit=0.0, offset_limit=0.0)
    with pytest.raises(ValueError, match="hold must be"):
        MPCResidual(u.nominal_params, s, hold=0)
