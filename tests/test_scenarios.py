"""Named scenarios, model mismatch, disturbances and domain randomization (issue 5)."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from cspr_gym import physics
from cspr_gym.baselines.feedforward import FeedForward
from cspr_gym.config import SimulationConfig
from cspr_gym.disturbances import (
    DisturbanceConfig,
    GustDisturbance,
    ImpulseDisturbance,
    RandomizationConfig,
    force_profile,
    randomize_params,
)
from cspr_gym.envs import CSPREnv
from cspr_gym.envs.simulation import Simulation
from cspr_gym.params import RobotParams
from cspr_gym.references import make_reference
from cspr_gym.scenarios import RANDOMIZED_RANGES, SCENARIOS, Scenario, get_scenario, make_env, scenario_env_kwargs

DT = 2e-3


def _feedforward_rollout(env: gym.Env, steps: int, seed: int = 0) -> tuple[list[np.ndarray], list[float], list[dict]]:
    u = env.unwrapped
    controller = FeedForward(u.nominal_params, u.observation_structure)  # type: ignore[attr-defined]
    obs, info = env.reset(seed=seed)
    observations, rewards, infos = [obs], [], [info]
    for _ in range(steps):
        action, _ = controller.predict(obs)
        obs, reward, terminated, truncated, info = env.step(action)
        observations.append(obs)
        rewards.append(float(reward))
        infos.append(info)
        if terminated or truncated:
            break
    return observations, rewards, infos


def test_nominal_scenario_is_bit_identical_to_the_plain_env() -> None:
    obs_s, rew_s, info_s = _feedforward_rollout(make_env("circle", "nominal"), 300)
    obs_p, rew_p, info_p = _feedforward_rollout(gym.make("CSPR-v0", reference="circle"), 300)
    np.testing.assert_array_equal(np.array(obs_s), np.array(obs_p))
    assert rew_s == rew_p
    for a, b in zip(info_s[1:], info_p[1:], strict=True):
        assert a.keys() == b.keys()
        for key in a:
            np.testing.assert_array_equal(a[key], b[key])


def test_scenarios_are_defined_in_one_place_and_unknown_names_fail() -> None:
    assert set(SCENARIOS) >= {"nominal", "realistic", "randomized", "randomized-dynamics"}
    for name, scenario in SCENARIOS.items():
        assert scenario.name == name and scenario.description
        assert scenario_env_kwargs(name) == scenario.env_kwargs()
        assert isinstance(scenario.simulation_config(frame_skip=2), SimulationConfig)
    with pytest.raises(
        ValueError,
        match=r"unknown scenario 'ideal'; expected one of \['nominal', 'randomized', 'randomized-dynamics', 'real",
    ):
        get_scenario("ideal")
    with pytest.raises(ValueError, match="unknown scenario"):
        make_env("circle", "Realistic")


def test_realistic_scenario_values_and_which_robot_is_which() -> None:
    s = get_scenario("realistic")
    paper = RobotParams()
    assert s.nominal_params == paper
    assert s.params.mass == pytest.approx(1.2 * paper.mass)
    assert s.params.cable_model == "elastic"
    assert min(s.params.coulomb_friction) > 0 and min(s.params.viscous_friction) > max(paper.viscous_friction)
    assert s.sensors.encoder_counts is not None and 2**14 <= s.sensors.encoder_counts <= 2**18
    assert s.sensors.speed_filter_cutoff is not None and s.sensors.delay == 1
    assert s.disturbances.active
    env = make_env("circle", "realistic")
    _, info = env.reset(seed=3)
    assert info["true_params"] == s.params
    assert env.unwrapped.nominal_params == paper  # type: ignore[attr-defined]
    # The realistic robot really departs from what feed-forward on the nominal model expects.
    _, _, infos = _feedforward_rollout(env, 400, seed=3)
    assert max(i["tracking_error"] for i in infos[1:]) > 1e-3


def test_randomized_ranges_contain_the_realistic_robot() -> None:
    real, rnd = get_scenario("realistic"), get_scenario("randomized")
    r = RANDOMIZED_RANGES
    assert rnd.randomization == r
    assert r.mass_scale is not None and r.mass_scale[0] <= real.params.mass / rnd.params.mass <= r.mass_scale[1]
    assert (
        r.viscous_friction is not None
        and r.viscous_friction[0] <= real.params.viscous_friction[0] <= r.viscous_friction[1]
    )
    assert (
        r.coulomb_friction is not None
        and r.coulomb_friction[0] <= real.params.coulomb_friction[0] <= r.coulomb_friction[1]
    )
    assert rnd.sensors == real.sensors and rnd.disturbances == real.disturbances
    assert rnd.params.cable_model == real.params.cable_model


def test_payload_raises_the_static_tensions_by_20_percent_and_nothing_else() -> None:
    paper = RobotParams()
    heavy = CSPREnv("circle", params=paper.replace(mass=1.2 * paper.mass), nominal_params=paper)
    plain = CSPREnv("circle")
    obs_h, info_h = heavy.reset(seed=0)
    obs_p, info_p = plain.reset(seed=0)
    np.testing.assert_allclose(info_h["tensions"], 1.2 * info_p["tensions"], rtol=1e-12)
    np.testing.assert_array_equal(obs_h, obs_p)  # same pose and encoders: the mass is not observed
    assert heavy.nominal_params == paper and info_h["true_params"].mass == pytest.approx(3.528)
    # Controllers built from the nominal robot give the same torques: they cannot know.
    a_h = FeedForward(heavy.nominal_params, heavy.observation_structure).predict(obs_h)[0]
    a_p = FeedForward(plain.nominal_params, plain.observation_structure).predict(obs_p)[0]
    np.testing.assert_array_equal(a_h, a_p)


def test_pose_estimate_uses_the_nominal_kinematics() -> None:
    paper = RobotParams()
    bigger_drums = paper.replace(drum_radius=(0.0365, 0.036, 0.036))
    env = CSPREnv("circle", params=bigger_drums, nominal_params=paper)
    env.reset(seed=0)
    hold = physics.holding_torques(env.default_reference.initial_position, bigger_drums)  # type: ignore[union-attr]
    for _ in range(20):
        obs, *_ = env.step(hold.astype(np.float32))
    angles = env.state[physics.S_ANGLE]
    s = env.observation_structure
    np.testing.assert_allclose(obs[s["position"]], physics.forward_kinematics(angles, paper), atol=1e-6)
    assert np.linalg.norm(physics.forward_kinematics(angles, paper) - env.state[:3]) > 1e-4


def _two_sims(disturbances: DisturbanceConfig, seed: int = 0) -> tuple[Simulation, Simulation]:
    ref = make_reference("hold")
    sims = []
    for cfg in (SimulationConfig(disturbances=disturbances), SimulationConfig()):
        sim = Simulation(cfg, 1)
        sim.reset_robot(0, ref, np.random.default_rng(seed))
        sims.append(sim)
    return sims[0], sims[1]


def test_impulse_accelerates_the_mass_by_force_over_mass() -> None:
    force = np.array([2.0, -1.0, 1.5])
    magnitude = float(np.linalg.norm(force))
    imp = ImpulseDisturbance(magnitude=magnitude, duration=0.02, start_window=(0.0, 0.0), direction=tuple(force))
    pushed, calm = _two_sims(DisturbanceConfig(impulse=imp))
    p = RobotParams()
    hold = physics.holding_torques(pushed.state[0, :3], p)[None]
    out = pushed.step(hold)
    calm.step(hold)
    np.testing.assert_allclose(out["disturbance_force"][0], force, rtol=1e-12)
    dv = (pushed.state[0, physics.S_VEL] - calm.state[0, physics.S_VEL]) / DT
    # Rigid taut cables couple the mass to the drums: (m·I + V·diag(J/r²)·Vᵀ)·Δa = F.
    v = physics.structure_matrix(pushed.state[0, :3], p)
    m_eff = p.mass * np.eye(3) + v @ np.diag(np.asarray(p.motor_inertia) / np.asarray(p.drum_radius) ** 2) @ v.T
    np.testing.assert_allclose(dv, np.linalg.solve(m_eff, force), rtol=1e-4)
    np.testing.assert_allclose(dv, force / p.mass, rtol=0.02)  # the drums add 0.6-1 %
    # After the 10 periods of the impulse the force is gone.
    for _ in range(10):
        out = pushed.step(hold)
    assert np.all(out["disturbance_force"] == 0.0)


def test_disturbance_profiles_are_seeded_and_have_the_stated_statistics() -> None:
    cfg = DisturbanceConfig(
        impulse=ImpulseDisturbance(magnitude=3.0, duration=0.1, start_window=(1.0, 4.0)),
        gust=GustDisturbance(std=0.3, correlation_time=0.5),
    )
    a = force_profile(cfg, 3500, DT, np.random.default_rng(1))
    b = force_profile(cfg, 3500, DT, np.random.default_rng(1))
    c = force_profile(cfg, 3500, DT, np.random.default_rng(2))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    gust = force_profile(
        DisturbanceConfig(gust=GustDisturbance(std=0.3, correlation_time=0.05)), 200_000, DT, np.random.default_rng(0)
    )
    assert abs(gust.std() / 0.3 - 1) < 0.05
    lag = 25  # one correlation time
    corr = np.mean(gust[lag:] * gust[:-lag]) / gust.var()
    assert abs(corr - np.exp(-1)) < 0.05
    imp = force_profile(DisturbanceConfig(impulse=cfg.impulse), 3500, DT, np.random.default_rng(4))
    active = np.flatnonzero(np.linalg.norm(imp, axis=1) > 0)
    assert len(active) == 50 and 1.0 <= active[0] * DT <= 4.0
    np.testing.assert_allclose(np.linalg.norm(imp[active], axis=1), 3.0)
    # In the env the draw comes from reset's seed: the force felt over the first 1.5 s.
    felt = []
    for seed in (7, 7, 8):
        env = CSPREnv("hold", disturbances=DisturbanceConfig(gust=cfg.gust))
        env.reset(seed=seed)
        felt.append([env.step(np.array([0.7, 0.7, 1.0], dtype=np.float32))[4]["disturbance_force"] for _ in range(750)])
    np.testing.assert_array_equal(felt[0], felt[1])
    assert not np.array_equal(felt[0], felt[2])


def test_same_seed_same_randomized_robot_different_seeds_differ() -> None:
    env_a = make_env("hold", "randomized")
    env_b = make_env("hold", "randomized")
    _, info_a = env_a.reset(seed=11)
    _, info_b = env_b.reset(seed=11)
    _, info_c = env_b.reset(seed=12)
    assert info_a["true_params"] == info_b["true_params"]
    assert info_a["true_params"] != info_c["true_params"]
    _, info_d = env_a.reset()  # the next episode of the same env draws a new robot
    assert info_d["true_params"] != info_a["true_params"]
    base = get_scenario("randomized").params
    r = RANDOMIZED_RANGES
    for info in (info_a, info_c, info_d):
        t = info["true_params"]
        assert r.mass_scale[0] * base.mass <= t.mass <= r.mass_scale[1] * base.mass  # type: ignore[index]
        assert all(r.coulomb_friction[0] <= c <= r.coulomb_friction[1] for c in t.coulomb_friction)  # type: ignore[index]
        assert np.all(np.abs(t.anchor_array - base.anchor_array) <= r.anchor_offset)
        # The drawn robot is the one simulated: it starts at its own static tensions.
        np.testing.assert_allclose(info["tensions"], physics.static_tensions((0.0, 0.0, -0.5), t), rtol=1e-9)
    assert env_a.unwrapped.nominal_params == RobotParams()  # type: ignore[attr-defined]


def test_randomized_dynamics_draws_the_dynamics_of_randomized_with_the_kinematics_exact() -> None:
    rnd, dyn = get_scenario("randomized"), get_scenario("randomized-dynamics")
    assert dyn.params == rnd.params and dyn.sensors == rnd.sensors and dyn.disturbances == rnd.disturbances
    assert dyn.randomization.drum_radius_scale is None and dyn.randomization.anchor_offset == 0.0
    kept = ("mass_scale", "motor_inertia_scale", "viscous_friction", "coulomb_friction", "cable_stiffness_scale")
    assert all(getattr(dyn.randomization, k) == getattr(rnd.randomization, k) for k in kept)
    env = make_env("hold", "randomized-dynamics")
    robots = [env.reset(seed=seed)[1]["true_params"] for seed in range(4)]
    base = dyn.params
    for t in robots:
        assert t.drum_radius == base.drum_radius and np.array_equal(t.anchor_array, base.anchor_array)
    assert len({t.mass for t in robots}) == 4 and len({t.cable_stiffness for t in robots}) == 4


def test_randomize_params_draws_only_what_is_asked() -> None:
    base = RobotParams()
    assert randomize_params(base, RandomizationConfig(), np.random.default_rng(0)) == base
    only_mass = randomize_params(base, RandomizationConfig(mass_scale=(1.1, 1.3)), np.random.default_rng(0))
    assert only_mass.replace(mass=base.mass) == base and 1.1 * base.mass <= only_mass.mass <= 1.3 * base.mass
    sim = Simulation(SimulationConfig(randomization=RandomizationConfig(mass_scale=(1.0, 2.0))), 1)
    with pytest.raises(ValueError, match="domain randomization needs a random generator"):
        sim.reset_robot(0, make_reference("hold"))


def test_realistic_env_is_reproducible_and_picklable() -> None:
    env_a, env_b = make_env("circle", "realistic"), make_env("circle", "realistic")
    obs_a, rew_a, _ = _feedforward_rollout(env_a, 100, seed=5)
    obs_b, rew_b, _ = _feedforward_rollout(env_b, 100, seed=5)
    np.testing.assert_array_equal(np.array(obs_a), np.array(obs_b))
    assert rew_a == rew_b
    twin = pickle.loads(pickle.dumps(env_a.unwrapped))
    action = np.zeros(3, dtype=np.float32) + 0.8
    np.testing.assert_array_equal(env_a.unwrapped.step(action)[0], twin.step(action)[0])


def test_overrides_replace_the_scenario_values() -> None:
    env = make_env("line", "realistic", torque_delay=1, frame_skip=2)
    assert env.unwrapped.config.torque_delay == 1 and env.unwrapped.config.frame_skip == 2  # type: ignore[attr-defined]
    assert env.unwrapped.config.sensors == get_scenario("realistic").sensors  # type: ignore[attr-defined]
    custom = get_scenario("realistic").replace(name="no-wind", disturbances=DisturbanceConfig())
    assert not make_env("line", custom).unwrapped.config.disturbances.active  # type: ignore[attr-defined]


@pytest.mark.parametrize(
    ("build", "message"),
    [
        (lambda: ImpulseDisturbance(magnitude=1.0, duration=0.0), "impulse.duration must be > 0"),
        (lambda: ImpulseDisturbance(magnitude=-1.0, duration=0.1), "impulse.magnitude must be >= 0"),
        (lambda: ImpulseDisturbance(1.0, 0.1, start_window=(3.0, 1.0)), "impulse.start_window must have low <= high"),
        (lambda: ImpulseDisturbance(1.0, 0.1, start_window=(-1.0, 1.0)), "impulse.start_window must lie >= 0"),
        (lambda: ImpulseDisturbance(1.0, 0.1, direction=(0.0, 0.0, 0.0)), "impulse.direction must be a non-zero"),
        (lambda: GustDisturbance(std=0.3, correlation_time=0.0), "gust.correlation_time must be > 0"),
        (lambda: GustDisturbance(std=0.3, correlation_time=1.0, mean=(1.0, 2.0)), "gust.mean must be three finite"),  # type: ignore[arg-type]
        (lambda: DisturbanceConfig(gust=0.3), "disturbances.gust must be a GustDisturbance"),  # type: ignore[arg-type]
        (lambda: RandomizationConfig(mass_scale=(0.0, 1.2)), r"randomization.mass_scale must lie > 0"),
        (lambda: RandomizationConfig(mass_scale=(1.3, 1.2)), "randomization.mass_scale must have low <= high"),
        (lambda: RandomizationConfig(mass_scale=1.2), r"randomization.mass_scale must be a \(low, high\) pair"),  # type: ignore[arg-type]
        (lambda: RandomizationConfig(coulomb_friction=(-0.1, 0.1)), "randomization.coulomb_friction must lie >= 0"),
        (lambda: RandomizationConfig(anchor_offset=-0.01), "randomization.anchor_offset must be >= 0"),
        (lambda: SimulationConfig(randomization={"mass_scale": (1, 2)}), "randomization must be a RandomizationConfig"),  # type: ignore[arg-type]
        (lambda: Scenario(name="bad", description="x", torque_delay=-2), "torque_delay must be an integer >= 0"),
    ],
)
def test_invalid_values_raise_clear_errors(build: object, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        build()  # type: ignore[operator]


def test_cli_evaluate_takes_a_scenario(tmp_path: Path) -> None:
    from cspr_gym.cli import main

    out = {}
    for name in ("nominal", "realistic"):
        path = tmp_path / f"{name}.json"
        argv = [
            "evaluate",
            "--controller",
            "feedforward",
            "--reference",
            "hold",
            "--scenario",
            name,
            "--json",
            str(path),
        ]
        assert main(argv) == 0
        out[name] = json.loads(path.read_text())
        assert out[name]["scenario"] == name
    # The unknown +20 % payload makes open-loop feed-forward sag: the scenario really applies.
    assert out["realistic"]["metrics"]["tracking_error_max_m"] > 100 * out["nominal"]["metrics"]["tracking_error_max_m"]
    with pytest.raises(SystemExit):
        main(["evaluate", "--controller", "feedforward", "--reference", "hold", "--scenario", "ideal"])


def test_scenario_argument_of_the_env() -> None:
    import gymnasium as gym

    import cspr_gym  # noqa: F401
    from cspr_gym.params import RobotParams
    from cspr_gym.scenarios import make_env

    named = gym.make("CSPR-v0", reference="circle", scenario="realistic")
    assert named.unwrapped.params == make_env("circle", scenario="realistic").unwrapped.params
    assert named.unwrapped.nominal_params == RobotParams()
    assert named.unwrapped.params.mass == pytest.approx(1.2 * 2.94)
    a = named.reset(seed=3)[0]
    b = make_env("circle", scenario="realistic").reset(seed=3)[0]
    np.testing.assert_array_equal(a, b)
    vec = gym.make_vec("CSPR-v0", num_envs=2, vectorization_mode="vector_entry_point", scenario="realistic")
    assert vec.unwrapped.config.params.mass == pytest.approx(1.2 * 2.94)
    with pytest.raises(ValueError, match="unknown scenario 'moon'"):
        gym.make("CSPR-v0", scenario="moon")
    with pytest.raises(ValueError, match=r"scenario='realistic' sets \['params'\]"):
        gym.make("CSPR-v0", scenario="realistic", params=RobotParams())


def test_which_scenarios_the_seed_changes() -> None:
    from cspr_gym.scenarios import SCENARIOS

    assert not SCENARIOS["nominal"].stochastic
    assert SCENARIOS["realistic"].stochastic and SCENARIOS["randomized"].stochastic
