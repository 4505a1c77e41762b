"""The learned supervisor over the model-based controllers (cspr_gym.baselines.supervisor, rl-supervisor)."""

from __future__ import annotations

import copy
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

import cspr_gym  # noqa: F401
from cspr_gym.baselines.mpc import MPC
from cspr_gym.baselines.registry import ENV_REQUIREMENTS, make_controller
from cspr_gym.baselines.supervisor import MPCSupervisor, MPCSupervisorFeedback, blend_weights
from cspr_gym.scenarios import make_env

HYPERPARAMS = Path(__file__).resolve().parent.parent / "train" / "hyperparams"


def _env(reference: str = "lemniscate-2s", scenario: str = "realistic") -> Any:
    return make_env(reference, scenario=scenario, **ENV_REQUIREMENTS["mpc-ff"])


def test_blend_weights_clip_scale_and_give_the_rest_to_mpc_ff() -> None:
    np.testing.assert_array_equal(blend_weights(np.zeros(2), 3), [1.0, 0.0, 0.0])
    np.testing.assert_array_equal(blend_weights(np.array([-0.7, -1.0]), 3), [1.0, 0.0, 0.0])
    np.testing.assert_allclose(blend_weights(np.array([0.25, 0.5]), 3), [0.25, 0.25, 0.5])
    np.testing.assert_allclose(blend_weights(np.array([1.0, 1.0]), 3), [0.0, 0.5, 0.5])
    np.testing.assert_allclose(blend_weights(np.array([2.0]), 2), [0.0, 1.0])
    np.testing.assert_array_equal(blend_weights(np.array([0.2, 0.1]), 3, dead_zone=0.2), [1.0, 0.0, 0.0])
    np.testing.assert_allclose(blend_weights(np.array([0.6, 1.0]), 3, dead_zone=0.2), [0.0, 1 / 3, 2 / 3])


@pytest.mark.parametrize(
    ("action", "base"),
    [((0.0, 0.0), "mpc-ff"), ((-0.4, -0.1), "mpc-ff"), ((1.0, 0.0), "mpc-guarantee"), ((0.0, 1.0), "pid-bounded")],
)
def test_a_pure_choice_is_that_base_bit_for_bit(action: tuple[float, float], base: str) -> None:
    """A zero (or negative) action is mpc-ff; a weight of 1 is that base's own command, whatever
    the others (running alongside, bumpless) do; realistic, where mpc-ff's tensions reach its bounds.
    (An MPC base plans within the supervisor's fall limit, none here: mpc-guarantee as trained.)"""
    env = _env()
    u = env.unwrapped
    sup = MPCSupervisor(u.nominal_params, u.observation_structure)
    alone = make_controller(base, u.nominal_params, u.observation_structure)
    if isinstance(alone, MPC):
        alone.set_fall_ratio(sup.fall_limit.ratio)
    obs, _ = env.reset(seed=2)
    sup.reset()
    alone.reset()
    for _ in range(300):
        command, zero = sup.torques(obs, np.array(action))
        np.testing.assert_array_equal(command, np.asarray(alone.control_observation(obs.astype(np.float64))))
        assert not np.any(zero)
        obs, *_ = env.step(command.astype(np.float32))


def test_bumpless_every_mpc_continues_from_the_applied_tensions() -> None:
    """After a blend, each MPC's previous tensions (its embedded integrator's T(k-1), mpc-ff's δ
    alike) are the applied ones, not its own plan; the PID's integral is unwound towards them."""
    from cspr_gym.baselines.mpc import M_OFFSET, M_TENSIONS

    env = _env("circle")
    u = env.unwrapped
    sup = MPCSupervisor(u.nominal_params, u.observation_structure)
    obs, _ = env.reset(seed=0)
    sup.reset()
    for _ in range(50):
        obs, *_ = env.step(sup.torques(obs, np.zeros(2))[0].astype(np.float32))
    ff, guarantee, pid = sup.controllers
    copies = copy.deepcopy(sup.controllers)  # each base's own step on the same observation
    own = []
    for c in copies:
        c.control_observation(obs.astype(np.float64))
        own.append(c.last_tensions)
    sup.torques(obs, np.array([0.5, 0.25]))
    np.testing.assert_allclose(sup.last_weights, [0.25, 0.5, 0.25])
    applied = 0.25 * own[0] + 0.5 * own[1] + 0.25 * own[2]
    for c in (ff, guarantee):
        np.testing.assert_allclose(c.last_tensions, applied, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(c._memory[M_TENSIONS : M_TENSIONS + 3], c.last_tensions)
    np.testing.assert_array_equal(ff._memory[M_OFFSET : M_OFFSET + 3], ff.last_tensions - ff.last_feedforward)
    np.testing.assert_array_equal(pid.last_tensions, own[2])  # the PID keeps its own; its integral moves
    assert not np.array_equal(pid.integral, copies[2].integral)  # back-calculated against the command
    with pytest.raises(ValueError, match="3 finite numbers"):
        ff.set_applied_tensions([1.0, np.nan, 2.0])
    fresh = make_controller("mpc-ff", u.nominal_params, u.observation_structure)
    with pytest.raises(ValueError, match="needs a step first"):
        fresh.set_applied_tensions([10.0, 10.0, 10.0])


def test_rl_mpc_as_the_first_base_is_rl_mpc_bit_for_bit() -> None:
    """With rl-mpc first, a zero action (and a full one where the gate is shut) is the registered
    rl-mpc's command bit for bit, its network deciding every 5 periods; so is the twin's transform."""
    env = _env("circle")
    u = env.unwrapped
    p, s = u.nominal_params, u.observation_structure
    bases = ("rl-mpc", "mpc-guarantee", "pid-bounded")
    sup = MPCSupervisor(p, s, bases=bases, gate_height=-0.35, gate_error=0.02)
    twin = MPCSupervisorFeedback.base_transform(p, s, bases=list(bases), hold=25)
    alone = make_controller("rl-mpc", p, s)
    obs, _ = env.reset(seed=1)
    for c in (sup, twin, alone):
        c.reset()
    for k in range(120):
        command, _ = sup.torques(obs, np.array([1.0, 0.0]) if k % 2 else np.zeros(2))
        expected = np.asarray(alone.control_observation(obs.astype(np.float64)))
        np.testing.assert_array_equal(command, expected)
        np.testing.assert_array_equal(twin.torques(obs, np.zeros(0))[0], expected)
        obs, *_ = env.step(command.astype(np.float32))
    assert twin.hold == 25 and twin.action_size == 0


def test_above_the_gate_height_high_base_takes_the_first_base_share() -> None:
    """high_base: where the reference or its preview is above gate_height the first base gets no
    weight, its share goes to mpc-guarantee (a zero action is then mpc-guarantee); below it the
    weights are the plain blend."""
    env = _env("circle")
    u = env.unwrapped
    p, s = u.nominal_params, u.observation_structure
    sup = MPCSupervisor(p, s, dead_zone=0.2, gate_height=-0.35, gate_error=0.04, high_base="mpc-guarantee")
    obs, _ = env.reset(seed=0)
    sup.reset()
    low = obs.astype(np.float64)
    high = low.copy()
    high[s["reference_position"].start + 2] = -0.3
    for x, action, weights in (
        (high, (0.0, 0.0), [0.0, 1.0, 0.0]),
        (high, (0.0, 1.0), [0.0, 0.0, 1.0]),
        (high, (0.2, 0.6), [0.0, 0.5, 0.5]),
        (low, (0.2, 0.6), [0.5, 0.0, 0.5]),  # within the gate's hold, the blend as without high_base
    ):
        sup.torques(x, np.array(action))
        np.testing.assert_allclose(sup.last_weights, weights, atol=1e-12)
    planned = low.copy()  # the reference low, the last point of its preview high: the plan is high
    planned[s["preview"].stop - 1] = -0.3
    assert sup.planned_height(planned) == -0.3 and sup.planned_height(low) < -0.35
    sup.reset()
    sup.torques(planned, np.zeros(2))
    np.testing.assert_array_equal(sup.last_weights, [0.0, 1.0, 0.0])
    with pytest.raises(ValueError, match="high_base must be one of the bases after the first"):
        MPCSupervisor(p, s, gate_height=-0.35, high_base="mpc-ff")
    with pytest.raises(ValueError, match="high_base must be one of the bases after the first"):
        MPCSupervisor(p, s, high_base="mpc-guarantee")


def test_the_gate_applies_mpc_ff_alone_where_it_does_not_lose() -> None:
    """With the gate, a full action on a feasible path close to the reference is mpc-ff bit for bit;
    the gate opens above its height or behind its error, and stays open for its hold."""
    env = _env("circle")
    u = env.unwrapped
    sup = MPCSupervisor(u.nominal_params, u.observation_structure, gate_height=-0.35, gate_error=0.005, gate_hold=0.1)
    alone = make_controller("mpc-ff", u.nominal_params, u.observation_structure)
    obs, _ = env.reset(seed=0)
    sup.reset()
    alone.reset()
    for _ in range(200):
        command, _ = sup.torques(obs, np.array([1.0, 1.0]))
        np.testing.assert_array_equal(command, np.asarray(alone.control_observation(obs.astype(np.float64))))
        obs, *_ = env.step(command.astype(np.float32))
    s = u.observation_structure
    high = obs.astype(np.float64).copy()
    high[s["reference_position"].start + 2] = -0.3
    assert sup.gate(high)
    assert all(sup.gate(obs.astype(np.float64)) for _ in range(49))  # open 0.1 s = 50 periods from the trigger
    assert not sup.gate(obs.astype(np.float64))
    far = obs.astype(np.float64).copy()
    far[s["reference_position"].start] += 0.01
    assert sup.gate(far)
    with pytest.raises(ValueError, match="gate_error must be > 0"):
        MPCSupervisor(u.nominal_params, s, gate_error=0.0)
    with pytest.raises(ValueError, match="gate_hold must be"):
        MPCSupervisor(u.nominal_params, s, gate_hold=-1.0)


def test_supervisor_errors() -> None:
    u = _env().unwrapped
    p, s = u.nominal_params, u.observation_structure
    with pytest.raises(ValueError, match="bases must be 2 or more distinct"):
        MPCSupervisor(p, s, bases=("mpc-ff", "mpc"))
    with pytest.raises(ValueError, match="bases must be 2 or more distinct"):
        MPCSupervisor(p, s, bases=("mpc-ff",))
    with pytest.raises(ValueError, match="first base"):
        MPCSupervisor(p, s, bases=("mpc-guarantee", "mpc-ff"))
    with pytest.raises(ValueError, match="only the first base may be one of"):
        MPCSupervisor(p, s, bases=("mpc-ff", "rl-mpc"))
    with pytest.raises(ValueError, match="hold must be"):
        MPCSupervisor(p, s, hold=0)
    with pytest.raises(ValueError, match="dead_zone must be"):
        MPCSupervisor(p, s, dead_zone=1.0)
    with pytest.raises(ValueError, match="bumpless must be"):
        MPCSupervisor(p, s, bumpless=1)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="action must be 2 finite"):
        MPCSupervisor(p, s).torques(np.zeros(u.observation_space.shape), np.zeros(3))


def test_the_wrapper_holds_decisions_and_its_twin_makes_a_zero_action_free() -> None:
    from cspr_gym.bounded_residual import LogTrackingReward, PlantBoundsCost

    env: Any = MPCSupervisorFeedback(_env("circle"), hold=4, baseline=True)
    env = PlantBoundsCost(
        LogTrackingReward(env, weight=0.05, scale=1e-4, contour_weight=0.2, relative=True), relative=True
    )
    assert env.action_space.shape == (2,)
    env.reset(seed=1)
    for _ in range(20):
        _, reward, *_, info = env.step(np.zeros(2, dtype=np.float32))
        assert reward == 0.0 and info["baseline"]["contour_error"] == info["contour_error"]
    assert info["time"] == pytest.approx(20 * 4 * 0.002)
    rewards = []
    for _ in range(20):
        _, reward, *_, info = env.step(np.array([0.0, 1.0], np.float32))
        rewards.append(reward)
    np.testing.assert_array_equal(info["weights"], [0.0, 0.0, 1.0])
    assert any(r != 0.0 for r in rewards)


@pytest.mark.slow
def test_supervisor_training_is_reproducible(
    tmp_path: Path, small_hyperparams: Callable[..., Path], policy_weights: Callable[[Path], dict[str, Any]]
) -> None:
    """Same seed, same bytes: a tiny run of ppo-supervisor-gated.yml (gSDE, the gate) twice gives the same weights."""
    from cspr_gym.commands.train import Args, train

    hp = small_hyperparams("ppo-supervisor-gated.yml", "small.yml", n_steps=64, batch_size=64, n_epochs=1, n_envs=2)
    common: dict[str, Any] = dict(
        algo="ppo",
        seed=5,
        total_timesteps=128,
        hyperparams=str(hp),
        scenario="randomized",
        eval_freq=10**9,
        checkpoint_freq=10**9,
        progress_bar=False,
        eval_reward="shaped",
    )
    runs = [train(Args(**common, out=str(tmp_path / name)), "test") for name in ("a", "b")]  # type: ignore[arg-type]
    pa, pb = (policy_weights(r / "final_model.zip") for r in runs)
    assert all(np.array_equal(pa[k], pb[k]) for k in pa)
    assert (runs[0] / "final_vecnormalize.pkl").read_bytes() == (runs[1] / "final_vecnormalize.pkl").read_bytes()


def test_rl_supervisor_controller_applies_the_training_transform() -> None:
    """The shipped agent: its files, and RLController on raw observations commands what the model
    does in its wrapped training env (top-dwell: above -0.35 m the gate opens and the agent blends)."""
    import json

    from cspr_gym.baselines.rl import SUPERVISOR_AGENT, RLController, load_agent
    from cspr_gym.wrappers import wrapper_specs

    for name in ("model.zip", "vecnormalize.pkl", "config.yml", "command.txt", "versions.json", "learning_curve.png"):
        assert (SUPERVISOR_AGENT / name).is_file(), name
    config = yaml.safe_load((SUPERVISOR_AGENT / "config.yml").read_text())
    assert config["args"]["seed"] == 13 and config["scenario"] == "randomized"
    names = [name for name, _ in wrapper_specs(config["env_wrapper"])]
    assert names[:2] == ["cspr_gym.training_paths.TrainingPaths", "cspr_gym.baselines.supervisor.MPCSupervisorFeedback"]
    assert json.loads((SUPERVISOR_AGENT / "training.json").read_text())["cpu_time_s"] <= 45 * 60
    assert ENV_REQUIREMENTS["rl-supervisor"] == ENV_REQUIREMENTS["mpc-ff"]

    model, venv = load_agent(SUPERVISOR_AGENT, reference="top-dwell", scenario="realistic")
    plain = _env("top-dwell")
    u = plain.unwrapped
    ctrl = RLController(u.nominal_params, u.observation_structure, SUPERVISOR_AGENT)
    venv.seed(0)
    obs_v = venv.reset()
    obs_p, _ = plain.reset(seed=0)
    ctrl.reset()
    hold = ctrl.residual.hold
    blended = 0.0
    for _ in range(1500 // hold):
        action, _ = model.predict(obs_v, deterministic=True)
        obs_v, _, _, infos = venv.step(action)
        for _ in range(hold):
            obs_p, *_, info_p = plain.step(ctrl.predict(obs_p)[0])
        np.testing.assert_array_equal(infos[0]["commanded_torque"], info_p["commanded_torque"])
        blended = max(blended, 1.0 - float(ctrl.residual.last_weights[0]))
    assert blended > 0.0  # the trained agent does move off mpc-ff here
