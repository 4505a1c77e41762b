"""The RL agent's training distribution (cspr_gym.training_paths) and its bounded action (cspr_gym.bounded_residual)."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest

import cspr_gym  # noqa: F401
from cspr_gym import physics
from cspr_gym.bounded_residual import (
    BoundedFeedback,
    BoundedFeedbackOptions,
    BoundedResidualFeedback,
    LogTrackingReward,
    PlantBoundsCost,
)
from cspr_gym.params import RobotParams
from cspr_gym.references import Step, TimedPath, is_feasible
from cspr_gym.training_paths import (
    FAMILIES,
    TEST_SEED,
    VALIDATION_SEED,
    MoveSequence,
    TrainingPathConfig,
    TrainingPaths,
    VectorTrainingPaths,
    evaluation_wrappers,
    sample_training_path,
    training_path_pool,
    validation_paths,
)

PARAMS = RobotParams()


def _env(**kwargs: object) -> Any:
    return gym.make("CSPR-v0", **{"reference": "circle", **kwargs})


# --- paths ------------------------------------------------------------------------------------


def test_move_sequence_is_rest_to_rest_and_differentiable() -> None:
    w = [(0.0, 0.0, -0.5), (0.0, 0.0, -1.2), (0.2, 0.1, -0.8)]
    ref = MoveSequence(w, [0.5, 0.8], [0.3, 0.6], rest_before=0.4)
    assert ref.duration == pytest.approx(0.4 + 0.5 + 0.3 + 0.8 + 0.6)
    t = np.arange(0.0, ref.duration, 1e-4)
    p, v, a = ref.sample(t)
    np.testing.assert_allclose(p[0], w[0])
    np.testing.assert_allclose(ref.sample(ref.duration)[0], w[2], atol=1e-12)
    np.testing.assert_allclose(ref.sample(0.4 + 0.5 + 0.1)[0], w[1], atol=1e-12)  # the dwell
    # velocity and acceleration are the derivatives of the position (central differences)
    np.testing.assert_allclose(np.gradient(p, t, axis=0)[1:-1], v[1:-1], atol=2e-3)
    np.testing.assert_allclose(np.gradient(v, t, axis=0)[1:-1], a[1:-1], atol=0.1)
    assert np.all(np.abs(v[t < 0.4]) == 0.0) and np.all(np.abs(v[-10:]) < 1e-9)
    assert ref.path.distance(p).max() < 1e-9  # the motion stays on the polyline of the waypoints
    with pytest.raises(ValueError, match="move_times must be 2 positive"):
        MoveSequence(w, [0.5], [0.3, 0.6])
    with pytest.raises(ValueError, match="dwells must be"):
        MoveSequence(w, [0.5, 0.8], [-0.1, 0.6])
    with pytest.raises(ValueError, match="leaves the workspace"):
        MoveSequence([(0.0, 0.0, -0.5), (0.0, 0.0, -3.0)], [1.0], [0.0])


def test_every_family_is_drawn_inside_the_workspace_and_fast_paths_bind() -> None:
    rng = np.random.default_rng(0)
    drawn: dict[str, list[Any]] = {f: [] for f in FAMILIES}
    with_top = TrainingPathConfig(top=0.15)
    for _ in range(60):
        family, ref = sample_training_path(rng, PARAMS, with_top)
        drawn[family].append(ref)
        ref.check_inside(PARAMS.workspace)  # raises if not
    assert all(drawn[f] for f in FAMILIES), {f: len(r) for f, r in drawn.items()}
    assert all(isinstance(r, Step) for r in drawn["steps"])
    assert all(isinstance(r, MoveSequence) for r in drawn["moves"] + drawn["top"])
    # the top family rises above the core box (z <= -0.4 m) to where the cables flatten
    assert all(-0.3 <= r.waypoints[:, 2].max() <= -0.07 for r in drawn["top"])
    assert all(isinstance(r, TimedPath) and is_feasible(r, PARAMS, 2.0) for r in drawn["smooth"])
    # some of the fast and curve paths need tensions outside [T_min, T_max] (the bounds bind)
    binding = [r for r in drawn["fast"] + drawn["curves"] if not is_feasible(r, PARAMS)]
    assert binding


def test_family_weights_and_seeds() -> None:
    only_steps = TrainingPathConfig(smooth=0, fast=0, curves=0, steps=1, moves=0)
    rng = np.random.default_rng(1)
    assert {sample_training_path(rng, PARAMS, only_steps)[0] for _ in range(5)} == {"steps"}
    a = sample_training_path(np.random.default_rng(7), PARAMS)[1]
    b = sample_training_path(np.random.default_rng(7), PARAMS)[1]
    np.testing.assert_array_equal(a.path.vertices, b.path.vertices)
    with pytest.raises(ValueError, match="family weights"):
        TrainingPathConfig(smooth=0, fast=0, curves=0, steps=0, moves=0)
    with pytest.raises(ValueError, match="x_range"):
        TrainingPathConfig(x_range=(0.3, -0.3))
    # the top family at its default weight 0 leaves the earlier agents' distribution as it was
    # (docs/rl.md's 200 draws: 52 smooth, 38 fast, 44 curves, 34 steps, 32 moves)
    rng = np.random.default_rng(0)
    counts = [f for f, _ in (sample_training_path(rng, PARAMS) for _ in range(200))]
    assert [counts.count(f) for f in FAMILIES] == [52, 38, 44, 34, 32, 0]
    names = [r.name for r in validation_paths(VALIDATION_SEED, 3)]
    assert [n.rpartition("-")[0] for n in names] == [f"validation-{VALIDATION_SEED + k}" for k in range(3)]
    with pytest.raises(ValueError, match="count must be"):
        validation_paths(0, 0)


@pytest.mark.parametrize(
    "weights",
    [{}, {"top": 0.3}, {"smooth": 0, "fast": 1e-9, "curves": 0, "steps": 3, "moves": 0.7}, {"top": 1, "moves": 0}],
)
def test_family_draw_is_generator_choice(weights: dict[str, float]) -> None:
    # the same family and the same generator state after as rng.choice(6, p=weights / sum), which
    # sample_training_path called before (a cumulative sum or a comparison done otherwise fails)
    cfg = TrainingPathConfig(**weights)
    p = np.asarray(cfg.weights) / sum(cfg.weights)
    for seed in range(3000):
        a, b = np.random.default_rng(seed), np.random.default_rng(seed)
        assert cfg.family(a) == FAMILIES[int(b.choice(len(FAMILIES), p=p))]
        assert a.bit_generator.state == b.bit_generator.state
    unhashable = TrainingPathConfig(x_range=[-0.3, 0.3])  # type: ignore[arg-type]  # e.g. from a YAML list
    assert sample_training_path(np.random.default_rng(2), PARAMS, unhashable)[0] in FAMILIES


def test_selection_and_test_seeds_are_disjoint_from_the_leaderboards() -> None:
    from cspr_gym import references
    from cspr_gym.commands import leaderboard

    ours = set(range(VALIDATION_SEED, VALIDATION_SEED + 1000)) | set(range(TEST_SEED, TEST_SEED + 1000))
    ours |= set(range(13, 13 + 8))  # the shipped agent's training envs (cspr train --seed 13, 8 envs)
    theirs = set(leaderboard.DEFAULT_SEEDS)  # episode seeds
    for module in (leaderboard, references):  # path seeds, wherever the leaderboard keeps its families
        for value in vars(module).values():
            if isinstance(value, tuple) and value and all(isinstance(r, str) for r in value):
                theirs |= {int(r.removeprefix("random-")) for r in value if r.startswith("random-")}
        theirs |= set(getattr(module, "HELD_OUT_SEEDS", ()))
        for seed in getattr(module, "FAST_RANDOM_SEEDS", ()):  # drawn as seed·1000 + k
            theirs |= set(range(seed * 1000, seed * 1000 + 1000)) | {seed}
    assert theirs and not ours & theirs


def test_training_paths_wrapper_repeats_with_the_seed_and_keeps_a_given_reference() -> None:
    def families(seed: int) -> list[Any]:
        env = TrainingPaths(_env(reference="random", frame_skip=5))
        out = [env.reset(seed=seed)[1]["training_family"]]
        out += [env.reset()[1]["training_family"] for _ in range(4)]
        return out

    assert families(3) == families(3)
    assert set(families(3)) <= set(FAMILIES)
    env = TrainingPaths(_env(reference="random"))
    _, info = env.reset(seed=0, options={"reference": "line"})
    assert info["reference_name"] == "line" and info["training_family"] is None
    with pytest.raises(ValueError, match="unknown TrainingPaths arguments"):
        TrainingPaths(_env(), slow=1.0)
    spec = [{"cspr_gym.training_paths.TrainingPaths": {}}, {"cspr_gym.wrappers.AliveBonus": {"bonus": 1.0}}]
    assert evaluation_wrappers(spec) == [{"cspr_gym.wrappers.AliveBonus": {"bonus": 1.0}}]


# --- a pool of paths -------------------------------------------------------------------------


def test_a_pool_is_the_first_paths_of_its_seed_taken_by_the_robots_generator() -> None:
    cfg = TrainingPathConfig(steps=1.0, pool=5, pool_seed=11)
    pool = training_path_pool(cfg, PARAMS)
    rng = np.random.default_rng(11)
    fresh = [sample_training_path(rng, PARAMS, TrainingPathConfig(steps=1.0)) for _ in range(5)]
    assert [f for f, _ in pool] == [f for f, _ in fresh]
    for (_, a), (_, b) in zip(pool, fresh, strict=True):
        assert a.name == b.name
        np.testing.assert_array_equal(a.path.vertices, b.path.vertices)
        np.testing.assert_array_equal(
            a.sample(np.linspace(0.0, a.duration, 50))[0], b.sample(np.linspace(0.0, b.duration, 50))[0]
        )
    assert all(ref.keep_rows for _, ref in pool) and not fresh[0][1].keep_rows
    # one pool per config and robot in a process, whichever objects ask for it
    assert training_path_pool(TrainingPathConfig(steps=1.0, pool=5, pool_seed=11), RobotParams()) is pool
    assert training_path_pool(TrainingPathConfig(steps=1.0, pool=5, pool_seed=12), PARAMS) is not pool
    a, b = np.random.default_rng(3), np.random.default_rng(3)
    picks = [sample_training_path(a, PARAMS, cfg) for _ in range(30)]
    assert [pool.index(p) for p in picks] == [int(b.integers(5)) for _ in range(30)]
    assert a.bit_generator.state == b.bit_generator.state
    assert len({id(p) for p in picks}) == 5
    # selection paths are drawn anew, never from the pool
    names = [r.name for r in validation_paths(VALIDATION_SEED, 2, PARAMS, cfg)]
    assert names == [r.name for r in validation_paths(VALIDATION_SEED, 2, PARAMS, TrainingPathConfig(steps=1.0))]
    for bad in (-1, 1.5, True, "8"):
        with pytest.raises(ValueError, match="pool must be an integer >= 0"):
            TrainingPathConfig(pool=bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="pool_seed must be an integer >= 0"):
        TrainingPathConfig(pool_seed=-3)


def test_the_vector_env_keeps_a_pooled_paths_rows_and_the_episodes_stay_the_same() -> None:
    from cspr_gym.envs import CSPRVectorEnv

    weights = {"smooth": 0.0, "fast": 0.0, "curves": 0.0, "steps": 1.0, "moves": 1.0, "pool": 3, "pool_seed": 2}
    env = VectorTrainingPaths(CSPRVectorEnv(3, reference="random", frame_skip=5), **weights)
    sim = env.unwrapped._sim  # type: ignore[attr-defined]
    built: list[object] = []
    table_of = sim._reference_table
    sim._reference_table = lambda ref: built.append(ref) or table_of(ref)
    env.reset(seed=4)
    first = list(env.unwrapped.references)  # type: ignore[attr-defined]
    pool = [ref for _, ref in training_path_pool(env.config, env.unwrapped.nominal_params)]  # type: ignore[attr-defined]
    seen = []
    for k in range(12):
        mask = np.zeros(3, dtype=bool)
        mask[k % 3] = True
        env.reset(options={"reset_mask": mask})
        seen.append(env.unwrapped.references[k % 3])  # type: ignore[attr-defined]
    assert all(any(r is p for p in pool) for r in seen) and len({id(r) for r in seen}) == 3
    assert len(built) == 3 and {id(r) for r in built} == {id(p) for p in pool}  # each table built once, then kept
    for ref in pool:  # its rows stay where they are, whoever tracks it now
        start = sim._tables.start(ref)
        np.testing.assert_array_equal(sim._tables.data[start : start + 5], sim._reference_table(ref)[:5])
    # robot 1 draws what a TrainingPaths around one env reset with seed 4 + 1 draws, from the same pool
    single = TrainingPaths(_env(reference="random", frame_skip=5), **weights)
    single.reset(seed=5)
    theirs = [single.unwrapped.reference]  # type: ignore[attr-defined]
    for _ in range(4):
        single.reset()
        theirs.append(single.unwrapped.reference)  # type: ignore[attr-defined]
    assert [pool.index(r) for r in theirs] == [pool.index(r) for r in [first[1], *seen[1::3]]]
    # a pooled path's episode is the one of the same path drawn anew
    fresh_path = sample_training_path(np.random.default_rng(2), PARAMS, TrainingPathConfig(**{**weights, "pool": 0}))[1]
    runs = []
    for ref, vec in ((pool[0], env.unwrapped), (fresh_path, CSPRVectorEnv(3, reference="random", frame_skip=5))):
        obs, _ = vec.reset(seed=1, options={"reference": ref})  # type: ignore[attr-defined]
        rows = [obs]
        for _ in range(20):
            obs, reward, *_ = vec.step(np.full((3, 3), 0.1, dtype=np.float32))  # type: ignore[attr-defined]
            rows += [obs, reward]
        runs.append(rows)
    assert fresh_path.name == pool[0].name and fresh_path is not pool[0]
    for x, y in zip(runs[0], runs[1], strict=True):
        np.testing.assert_array_equal(x, y)


# --- bounded action ---------------------------------------------------------------------------


def test_bounded_feedback_zero_action_is_exact_on_the_nominal_robot() -> None:
    env = BoundedResidualFeedback(_env(reference="lemniscate", frame_skip=5), margin_low=0.4)
    env.reset(seed=0)
    worst = 0.0
    while True:
        _, _, terminated, truncated, info = env.step(np.zeros(3, dtype=np.float32))
        worst = max(worst, info["contour_error"])
        assert np.all(info["residual_torque"] == 0.0)
        if terminated or truncated:
            break
    assert truncated and worst < 5e-4  # the feed-forward is exact; the PD law has nothing to correct


@pytest.mark.parametrize("projection", ["clip", "scale"])
@pytest.mark.parametrize("motor_motion", ["reference", "measured"])
def test_bounded_feedback_keeps_the_commanded_tensions_in_the_box(projection: str, motor_motion: str) -> None:
    env = _env(reference="step")
    u = env.unwrapped
    obs, _ = env.reset(seed=0)
    options = BoundedFeedbackOptions(20.0, 10.0, 0.4, 5.0, projection, motor_motion)
    fb = BoundedFeedback(u.nominal_params, u.observation_structure, options)
    rng = np.random.default_rng(0)
    s = u.observation_structure
    rows = np.repeat(obs[None].astype(float), 64, axis=0)
    rows[:, s["position"]] += rng.uniform(-0.3, 0.3, (64, 3))  # far from the reference: large feedback
    rows[:, s["velocity"]] = rng.uniform(-2.0, 2.0, (64, 3))
    actions = rng.uniform(-1.0, 1.0, (64, 3))
    base, correction = fb.torques(rows, actions)
    for k in range(64):  # row by row the same numbers as the batch
        b1, c1 = fb.torques(rows[k], actions[k])
        np.testing.assert_allclose(b1, base[k], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(c1, correction[k], rtol=1e-12, atol=1e-12)
    # the tensions the command stands for (Eq. 15 inverted with the same motor motion) are in the box
    prm = u.nominal_params
    for torque in (base, base + correction):
        if motor_motion == "reference":
            motion = (rows[:, s["reference_position"]], rows[:, s["reference_velocity"]])
            acc = rows[:, s["reference_acceleration"]]
            zero = physics.motion_torques(np.zeros((64, 3)), *motion, acc, prm)
            tensions = (torque - zero) / np.asarray(prm.drum_radius)
            assert np.all(tensions >= prm.tension_min + 0.4 - 1e-9) and np.all(tensions <= prm.tension_max - 5.0 + 1e-9)
    with pytest.raises(ValueError, match="projection must be"):
        BoundedFeedback(u.nominal_params, u.observation_structure, projection="box")
    with pytest.raises(ValueError, match="margins leave no tensions"):
        BoundedFeedback(u.nominal_params, u.observation_structure, margin_low=100.0, margin_high=100.0)
    with pytest.raises(ValueError, match="error_limit"):
        BoundedFeedback(u.nominal_params, u.observation_structure, error_limit=0.0)


def test_bounded_feedback_options_by_object_or_by_name() -> None:
    env = _env(reference="lemniscate", frame_skip=5)
    options = BoundedFeedbackOptions(margin_low=0.4, projection="scale")
    by_name = BoundedResidualFeedback(env, margin_low=0.4, projection="scale")  # as a hyperparameter file gives them
    assert BoundedResidualFeedback(env, options).residual.options == by_name.residual.options == options
    assert BoundedFeedbackOptions.of(options, limit=10.0) == BoundedFeedbackOptions(10.0, 10.0, 0.4, 5.0, "scale")
    with pytest.raises(
        ValueError, match=r"unknown bounded-feedback option\(s\) \['gain'\]; expected some of \['limit'"
    ):
        BoundedResidualFeedback(env, gain=1.0)
    with pytest.raises(ValueError, match="options must be a BoundedFeedbackOptions, got dict"):
        BoundedResidualFeedback(env, {"limit": 1.0})  # type: ignore[arg-type]


def test_error_limit_bounds_the_feedback_of_a_far_target() -> None:
    env = _env(reference="step")
    u = env.unwrapped
    obs, _ = env.reset(seed=0)  # 1 m from the step's target
    s = u.observation_structure
    near = obs.astype(float).copy()
    near[s["position"]] = near[s["reference_position"]] + np.array([0.0, 0.0, 0.1])
    far = obs.astype(float)
    tight = BoundedFeedback(u.nominal_params, s, error_limit=0.1, margin_high=0.0)
    # beyond 0.1 m the law acts as at 0.1 m: same torques for the mass 0.1 m and 1 m above the target
    np.testing.assert_allclose(tight.torques(far, np.zeros(3))[0], tight.torques(near, np.zeros(3))[0], rtol=1e-9)


def test_plant_bounds_cost_charges_the_violation_and_slack() -> None:
    env = PlantBoundsCost(_env(reference="hold", frame_skip=10), weight=2.0, slack_penalty=3.0)
    plain = _env(reference="hold", frame_skip=10)
    env.reset(seed=0)
    plain.reset(seed=0)
    charged = 0
    for _ in range(30):  # zero torques: the cables go slack while the mass falls
        _, r, terminated, _, info = env.step(np.zeros(3, dtype=np.float32))
        r_plain = plain.step(np.zeros(3, dtype=np.float32))[1]
        expected = r_plain - 2.0 * info["cost"] - 3.0 * float(np.any(info["slack"]))
        assert r == pytest.approx(expected)
        charged += r < r_plain
        if terminated:
            break
    assert charged > 0
    with pytest.raises(ValueError, match="weight must be"):
        PlantBoundsCost(_env(), weight=-1.0)


def test_log_tracking_reward_swaps_the_tracking_term() -> None:
    env = LogTrackingReward(_env(reference="circle", scenario="realistic"), weight=0.5, scale=2e-3)
    plain = _env(reference="circle", scenario="realistic")
    env.reset(seed=1)
    plain.reset(seed=1)
    a = np.full(3, 0.5, dtype=np.float32)
    for _ in range(20):
        _, r, *_, info = env.step(a)
        r_plain = plain.step(a)[1]
        expected = r_plain - info["reward_tracking"] - 0.5 * np.log1p(info["tracking_error"] / 2e-3)
        assert r == pytest.approx(expected)
    with pytest.raises(ValueError, match="scale must be"):
        LogTrackingReward(_env(), scale=0.0)


def test_bench_times_a_training_path_on_reset() -> None:
    from cspr_gym.commands import bench

    draw, reset, set_up = bench.training_path_us(3, 1, seed=0)
    assert draw > 0 and reset > 0 and set_up == 0.0
    draw, reset, set_up = bench.training_path_us(3, 1, seed=0, pool=2)
    assert draw > 0 and reset > 0 and set_up > 0.0
    rate, resets = bench.training_paths_vector_steps_per_s(3, 2, 1, 0, pool=2)
    assert rate > 0 and resets >= 0
    record = {
        "machine": {"cpu_count": 2, "load_average_before": [1.0], "load_average_after": [1.0]},
        **{"env_steps_per_s": 1e5, "env_step_us": 10.0, "pendulum_steps_per_s": 1e5, "pendulum_step_us": 10.0},
        **{"env_vs_pendulum": 1.0, "vector_steps_per_s": {}, "vector_threads": {}, "controllers_skipped": {}},
        **{"train_path_draw_us": 300.0, "train_path_reset_us": 450.0, "train_path_vs_env_step": 75.0},
    }
    assert "random training path             300 µs to draw, 450 µs to reset a robot on it (= 75 CSPR-v0 steps)" in (
        bench.format_report(record)
    )
