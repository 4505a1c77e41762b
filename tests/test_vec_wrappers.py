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
from cspr_gym.envs.sb3 import CSPRVecEnv
from cspr_gym.scenarios import scenario_env_kwargs
from cspr_gym.vec_wrappers import VecAliveBonus, VecBoundedResidualFeedback, apply_vec_wrappers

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
    one = np.zeros((2, 3), dtype=np.float32)
    one[1, 2] = np.inf  # one entry of one robot (the bounded law's kernel checks each)
    bounded = VecBoundedResidualFeedback(CSPRVecEnv.make(2, reference="circle"))
    for venv in (native, bounded):
        venv.reset()
        with pytest.raises(ValueError, match=r"actions must be finite numbers in \[-1, 1\] of shape \(2, 3\)"):
            venv.step(one)
        assert np.all(np.isfinite(venv.step(np.zeros((2, 3), dtype=np.float32))[0]))  # nothing moved: it steps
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


BOUNDED = load_hyperparams(HYPERPARAMS_DIR / "ppo.yml")  # the rl-bounded agent's wrappers, TrainingPaths first


def test_native_pipeline_of_the_bounded_agent_gives_the_dummy_pipelines_numbers() -> None:
    # TrainingPaths, BoundedResidualFeedback, LogTrackingReward and PlantBoundsCost in their vector forms
    env_kwargs = {**BOUNDED["env_kwargs"], **scenario_env_kwargs("randomized")}
    wrappers = BOUNDED["env_wrapper"]
    dummy = make_envs(env_kwargs, wrappers, 3, 11, None, None, "dummy")
    native = make_envs(env_kwargs, wrappers, 3, 11, None, None, "native")
    np.testing.assert_array_equal(native.reset(), dummy.reset())
    rng = np.random.default_rng(0)
    ended = 0
    for _ in range(900):
        actions = rng.uniform(-1.0, 1.0, (3, 3)).astype(np.float32)
        obs_n, rew_n, done_n, info_n = native.step(actions)
        obs_d, rew_d, done_d, info_d = dummy.step(actions)
        np.testing.assert_array_equal(obs_n, obs_d)
        np.testing.assert_array_equal(rew_n, rew_d)
        np.testing.assert_array_equal(done_n, done_d)
        for a, b in zip(info_n, info_d, strict=True):
            np.testing.assert_array_equal(a["residual_torque"], b["residual_torque"])
            if "terminal_observation" in b:
                np.testing.assert_array_equal(a["terminal_observation"], b["terminal_observation"])
        ended += int(done_d.sum())
    assert ended >= 2  # new training paths after episode ends were compared too
    assert native.reset_infos[0]["reference_name"].startswith("training-")


def test_vector_training_paths_draw_each_robots_own_paths() -> None:
    from cspr_gym.envs import CSPRVectorEnv
    from cspr_gym.training_paths import VectorTrainingPaths

    only_steps = {"smooth": 0.0, "fast": 0.0, "curves": 0.0, "steps": 1.0, "moves": 0.0}
    env = VectorTrainingPaths(CSPRVectorEnv(3, reference="random"), **only_steps)
    _, infos = env.reset(seed=4)
    assert list(infos["training_family"]) == ["steps"] * 3 and infos["_training_family"].all()
    starts = [ref.initial_position.tolist() for ref in env.unwrapped.references]  # type: ignore[attr-defined]
    assert len({tuple(s) for s in starts}) == 3  # seeds 4, 5, 6: three different steps
    _, infos = env.reset(options={"reset_mask": np.array([False, True, False])})
    assert infos["_training_family"].tolist() == [False, True, False]
    after = [ref.initial_position.tolist() for ref in env.unwrapped.references]  # type: ignore[attr-defined]
    assert after[0] == starts[0] and after[2] == starts[2] and after[1] != starts[1]
    hold = {"reference": "hold"}
    _, infos = env.reset(options=hold)  # a given reference is kept
    assert list(infos["reference_name"]) == ["hold"] * 3


def test_vector_training_paths_one_robots_reset_infos_are_the_merged_ones() -> None:
    # a reset of one robot returns the vector env's reset infos as they are: the same keys, order,
    # dtypes, values and masks as merging that robot's row into new arrays (as for several robots)
    from cspr_gym.envs import CSPRVectorEnv
    from cspr_gym.training_paths import VectorTrainingPaths, _merge_row, sample_training_path

    kwargs = {"reference": "random", **scenario_env_kwargs("randomized")}
    env, twin = (VectorTrainingPaths(CSPRVectorEnv(3, **kwargs)) for _ in range(2))
    env.reset(seed=5)
    twin.reset(seed=5)
    one = np.array([False, True, False])
    _, infos = env.reset(options={"reset_mask": one})
    rng = twin._rngs[1]
    assert rng is not None
    family, reference = sample_training_path(rng, twin.unwrapped.nominal_params, twin.config)  # type: ignore[attr-defined]
    options = {"reference": reference, "reset_mask": one}
    _, robot_infos = twin.env.reset(seed=[None, None, None], options=options)  # type: ignore[arg-type]
    merged: dict[str, Any] = {}
    _merge_row(merged, robot_infos, 1)
    assert infos.pop("training_family")[1] == family and infos.pop("_training_family").tolist() == one.tolist()
    assert list(infos) == list(merged) and "true_params" in merged and "reference_name" in merged
    for key, value in merged.items():
        assert infos[key].dtype == value.dtype and infos[key].shape == value.shape, key
        assert infos[key].tolist() == value.tolist(), key


def test_training_paths_must_come_first_in_the_native_chain() -> None:
    late = [{"cspr_gym.wrappers.AliveBonus": {}}, {"cspr_gym.training_paths.TrainingPaths": {}}]
    with pytest.raises(ValueError, match="must come first"):
        make_envs({"reference": "random"}, late, 2, 0, None, None, "native")
    with pytest.raises(ValueError, match="unknown TrainingPaths arguments"):
        make_envs(
            {"reference": "random"},
            [{"cspr_gym.training_paths.TrainingPaths": {"spline": 1.0}}],
            2,
            0,
            None,
            None,
            "native",
        )
    bare = make_envs({"reference": "random"}, ["cspr_gym.bounded_residual.PlantBoundsCost"], 2, 0, None, None, "native")
    assert bare.reset().shape == (2, bare.observation_space.shape[0])
    from cspr_gym.envs.sb3 import CSPRVecEnv
    from cspr_gym.vec_wrappers import VecPlantBoundsCost

    no_info = VecPlantBoundsCost(CSPRVecEnv.make(2, info_keys=()))
    no_info.reset()
    with pytest.raises(ValueError, match=r"gives no info\['cost'\]"):
        no_info.step(np.zeros((2, 3), dtype=np.float32))


def _bounded_feedback_in_numpy(law: Any, obs: Any, action: Any) -> tuple[Any, Any]:
    """BoundedFeedback.torques as numpy expressions of the module docstring (the first version's code)."""
    with np.errstate(over="ignore", invalid="ignore"):  # an infinite reading overflows, as it did there
        return _bounded_feedback_expressions(law, obs, action)


def _bounded_feedback_expressions(law: Any, obs: Any, action: Any) -> tuple[Any, Any]:
    from cspr_gym import physics

    s, prm = law.structure, law.params
    obs = np.asarray(obs, dtype=np.float64)
    a = np.clip(np.asarray(action, dtype=np.float64).reshape(obs.shape[:-1] + (3,)), -1.0, 1.0)

    def project(feedforward: Any, extra: Any) -> Any:
        lo, hi = law.tension_low, law.tension_high
        if law.projection == "clip":
            return np.clip(feedforward + extra, lo, hi)
        start = np.clip(feedforward, lo, hi)
        with np.errstate(divide="ignore", invalid="ignore"):
            room = np.where(extra > 0.0, (hi - start) / extra, np.where(extra < 0.0, (lo - start) / extra, np.inf))
        return np.clip(start + np.clip(np.min(room, axis=-1, keepdims=True), 0.0, 1.0) * extra, lo, hi)

    def torques(force: Any) -> Any:
        p_ref, v_ref, a_ref = (
            obs[..., s[k]] for k in ("reference_position", "reference_velocity", "reference_acceleration")
        )
        p, v = obs[..., s["position"]], obs[..., s["velocity"]]
        bad = ~np.all(np.isfinite(np.concatenate([p, v], axis=-1)), axis=-1, keepdims=True)
        p, v = np.where(bad, p_ref, p), np.where(bad, v_ref, v)
        matrix = physics.structure_matrix(p, prm)
        feedforward = physics.inverse_dynamics_tensions(p, a_ref, prm)
        tensions = project(feedforward, np.linalg.solve(matrix, -force[..., None])[..., 0])
        if law.motor_motion == "reference":
            return physics.motion_torques(tensions, p_ref, v_ref, a_ref, prm)
        achieved = a_ref - (matrix @ (tensions - feedforward)[..., None])[..., 0] / prm.mass
        return physics.motion_torques(tensions, p, v, achieved, prm)

    p, v = obs[..., s["position"]], obs[..., s["velocity"]]
    error = np.nan_to_num(obs[..., s["reference_position"]] - p)
    length = np.linalg.norm(error, axis=-1, keepdims=True)
    error = error * np.minimum(1.0, law.error_limit / np.maximum(length, 1e-12))
    feedback = law.kp * error + law.kd * np.nan_to_num(obs[..., s["reference_velocity"]] - v)
    base = torques(feedback)
    return base, torques(feedback + law.limit * a) - base


@pytest.mark.parametrize("projection", ["clip", "scale"])
@pytest.mark.parametrize("motor_motion", ["reference", "measured"])
def test_compiled_bounded_feedback_is_numpys_arithmetic(projection: str, motor_motion: str) -> None:
    import gymnasium as gym

    from cspr_gym.bounded_residual import BoundedFeedback, BoundedFeedbackOptions

    env = gym.make("CSPR-v0", reference="circle")
    u: Any = env.unwrapped
    obs, _ = env.reset(seed=0)
    s = u.observation_structure
    options = BoundedFeedbackOptions(20.0, 10.0, 0.4, 5.0, projection, motor_motion, 0.2)
    law = BoundedFeedback(u.nominal_params, s, options)
    rng = np.random.default_rng(3)
    rows = np.tile(obs, (300, 1)).astype(np.float64)
    rows[:, s["position"]] = rng.uniform([-0.4, -0.3, -1.3], [0.4, 0.5, -0.3], (300, 3))
    rows[:, s["velocity"]] = rng.normal(0.0, 1.0, (300, 3))
    far = rng.choice([0.01, 1.0, 8.0], (300, 1))  # errors within and beyond the error limit
    rows[:, s["reference_position"]] = rows[:, s["position"]] + far * rng.normal(0.0, 0.1, (300, 3))
    rows[:, s["reference_velocity"]] = rng.normal(0.0, 1.0, (300, 3))
    rows[:, s["reference_acceleration"]] = rng.normal(0.0, 5.0, (300, 3))
    rows[::17, s["position"].start] = np.nan  # an unresolved reading: the law acts at the reference
    observations = rows.astype(np.float32)
    actions = rng.uniform(-1.5, 1.5, (300, 3)).astype(np.float32)
    for got, want in zip(
        law.torques(observations, actions), _bounded_feedback_in_numpy(law, observations, actions), strict=True
    ):
        np.testing.assert_array_equal(got, want)
    base, correction = law.torques(observations, actions)
    command, also = law.command(observations, actions)  # what the wrappers send, computed together
    np.testing.assert_array_equal(command, (base + correction).astype(np.float32))
    np.testing.assert_array_equal(also, correction)
    for k in range(0, 300, 7):  # one observation at a time, as the single-env wrapper and RLController call it
        for got, want in zip(
            law.torques(observations[k], actions[k]),
            _bounded_feedback_in_numpy(law, observations[k], actions[k]),
            strict=True,
        ):
            assert got.shape == (3,)
            np.testing.assert_array_equal(got, want)
    observations[5, s["velocity"].start + 1] = np.inf  # a reading no force can answer: both refuse it
    for torques in (law.torques, lambda o, a: _bounded_feedback_in_numpy(law, o, a)):
        with pytest.raises(ValueError, match="tensions must be finite"):
            torques(observations[5], actions[5])


def test_bounded_feedbacks_solve_is_numpys(monkeypatch: pytest.MonkeyPatch) -> None:
    """The solve of Eq. 1 under numpy's error state set once (and under numpy.errstate, where
    numpy's private parts moved): numpy.linalg.solve's bytes, its LinAlgError for a singular V,
    no warning for an overflow, and the caller's error state unchanged after."""
    import warnings

    from cspr_gym import bounded_residual

    rng = np.random.default_rng(11)
    units = rng.normal(size=(8, 3, 3))
    units /= np.linalg.norm(units, axis=-1, keepdims=True)
    matrix, rhs = units.swapaxes(-1, -2), rng.normal(0.0, 30.0, (2, 8, 3, 1))
    singular = matrix.copy()
    singular[3, :, 2] = singular[3, :, 0]
    huge = np.full((1, 3, 1), 1e308)
    before = np.geterr()
    for variable in (bounded_residual._ERRORS_VARIABLE, None):
        monkeypatch.setattr(bounded_residual, "_ERRORS_VARIABLE", variable)
        got = bounded_residual._solve(matrix, rhs)
        assert got.tobytes() == np.linalg.solve(matrix, rhs)[..., 0].tobytes()
        with pytest.raises(np.linalg.LinAlgError, match="Singular matrix"):
            bounded_residual._solve(singular, rhs)
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            bounded_residual._solve(np.eye(3)[None] * 1e-10, huge)  # overflows to inf, silently
        assert np.geterr() == before


def _features_in_numpy(features: Any, integral: Any, observation: Any, rows: Any = None) -> tuple[Any, Any]:
    """TrackingFeatures' features and new integral as numpy expressions (the first version's code)."""
    obs = np.nan_to_num(np.asarray(observation, dtype=np.float64), nan=0.0)
    s = features.source
    error = obs[..., s["reference_position"]] - obs[..., s["position"]]
    parts = [np.clip(error, -features.error_limit, features.error_limit)]
    velocity_error = obs[..., s["reference_velocity"]] - obs[..., s["velocity"]]
    parts.append(np.clip(velocity_error, -features.velocity_error_limit, features.velocity_error_limit))
    integral = integral.copy()
    if features.integral:
        before = integral if rows is None else integral[rows]
        after = np.clip(before + error * features.dt, -features.integral_limit, features.integral_limit)
        if rows is None:
            integral = after
        else:
            integral[rows] = after
        parts.append(after)
    if features.resolution is not None:
        parts = [np.sign(x) * np.log1p(np.abs(x) / r) for x, r in zip(parts, features.resolution, strict=False)]
    parts += [np.clip(obs[..., s[k]], -1e4, 1e4) for k in features.keep]
    return np.concatenate(parts, axis=-1).astype(np.float32), integral


@pytest.mark.parametrize(
    "options",
    [
        {},
        {
            "keep": [],
            "error_limit": 0.5,
            "velocity_error_limit": 2.0,
            "integral_limit": 0.02,
            "resolution": [1e-3, 1e-2, 1e-4],
        },
        {"integral": False, "resolution": [1e-3, 1e-2, 1e-4]},
    ],
)
def test_compiled_tracking_features_are_numpys_arithmetic(options: dict[str, Any]) -> None:
    import gymnasium as gym

    from cspr_gym.wrappers import TrackingFeatures

    env = gym.make("CSPR-v0", reference="circle")
    u: Any = env.unwrapped
    obs, _ = env.reset(seed=0)
    rng = np.random.default_rng(5)
    rows = np.tile(obs, (40, 8, 1)).astype(np.float64)
    rows += rng.normal(0.0, 1.0, rows.shape) * rng.choice([1e-4, 1e-2, 1.0, 1e5], (40, 8, 1))
    for value, share in ((np.nan, 0.02), (np.inf, 0.01), (-np.inf, 0.01)):  # unresolved readings
        rows[rng.random(rows.shape) < share] = value
    observations = rows.astype(np.float32)
    single = TrackingFeatures(u.observation_structure, u.dt, **options)
    batch = TrackingFeatures(u.observation_structure, u.dt, num_envs=8, **options)
    with np.errstate(over="ignore", invalid="ignore"):  # the infinite readings overflow in numpy
        for step in observations:
            want, integral = _features_in_numpy(single, single._integral, step[0])
            got = single(step[0])
            np.testing.assert_array_equal(np.signbit(got), np.signbit(want))
            np.testing.assert_array_equal(got, want)
            np.testing.assert_array_equal(single._integral, integral)
            mask = rng.random(8) < 0.5
            which, before = (None, batch._integral) if not mask.any() else (mask, batch._integral)
            want, integral = _features_in_numpy(batch, before, step if which is None else step[mask], which)
            got = batch(step if which is None else step[mask], which)
            np.testing.assert_array_equal(got, want)
            np.testing.assert_array_equal(batch._integral, integral)


class _Stream:
    """A VecEnv stand-in that returns recorded steps (observations, rewards, dones, terminal observations)."""

    def __init__(self, n: int, width: int, seed: int, obs_dtype: Any = np.float32) -> None:
        from gymnasium import spaces

        self.rng = np.random.default_rng(seed)
        self.num_envs, self.width, self.obs_dtype = n, width, obs_dtype
        self.observation_space = spaces.Box(-np.inf, np.inf, (width,), dtype=obs_dtype)
        self.action_space = spaces.Box(-1.0, 1.0, (3,), dtype=np.float32)
        self.render_mode = None

    def _obs(self) -> np.ndarray:
        rng, shape = self.rng, (self.num_envs, self.width)
        obs = rng.normal(size=shape) * 10.0 ** rng.integers(-4, 4, size=shape) + rng.integers(
            -2, 3, size=(1, self.width)
        )
        obs[rng.random(shape) < 0.05] = -0.0
        obs[:, 0] = 0.0 if rng.random() < 0.1 else obs[:, 0]  # a constant column now and then
        return obs.astype(self.obs_dtype)

    def reset(self) -> np.ndarray:
        return self._obs()

    def step_async(self, actions: Any) -> None:
        pass

    def step_wait(self) -> Any:
        rng = self.rng
        dones = rng.random(self.num_envs) < 0.1
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        for i in np.flatnonzero(dones):
            infos[i]["terminal_observation"] = self._obs()[0]
        rewards = (rng.normal(size=self.num_envs) * 10.0 ** rng.integers(-3, 3)).astype(np.float32)
        return self._obs(), rewards, dones, infos


@pytest.mark.parametrize(
    ("n", "width", "obs_dtype"), [(8, 9, np.float32), (3, 2, np.float32), (61, 17, np.float32), (128, 5, np.float32),
                                  (200, 4, np.float32), (4, 1, np.float32), (5, 3, np.float64)]
)  # fmt: skip
def test_compiled_vec_normalize_gives_sb3s_bytes(n: int, width: int, obs_dtype: Any, tmp_path: Any) -> None:
    from stable_baselines3.common.vec_env import VecNormalize

    from cspr_gym.vec_wrappers import CompiledVecNormalize

    kwargs = {"norm_obs": True, "norm_reward": True, "gamma": 0.98, "clip_obs": 5.0}
    sb3 = VecNormalize(_Stream(n, width, 5, obs_dtype), **kwargs)  # type: ignore[arg-type]
    ours = CompiledVecNormalize(_Stream(n, width, 5, obs_dtype), **kwargs)  # type: ignore[arg-type]
    np.testing.assert_array_equal(sb3.reset(), ours.reset())
    for t in range(60):
        a, b = sb3.step_wait(), ours.step_wait()
        for x, y in zip(a[:3], b[:3], strict=True):
            assert x.dtype == y.dtype and x.tobytes() == y.tobytes(), t
        for p, q in zip(a[3], b[3], strict=True):
            assert p.keys() == q.keys() and all(p[k].tobytes() == q[k].tobytes() for k in p), t
        if t == 30:  # evaluation mode: SB3's code on both
            sb3.training = ours.training = False
        if t == 40:
            sb3.training = ours.training = True
    sb3.save(str(tmp_path / "sb3.pkl"))
    ours.save(str(tmp_path / "ours.pkl"))
    assert (tmp_path / "sb3.pkl").read_bytes() == (tmp_path / "ours.pkl").read_bytes()
    loaded = VecNormalize.load(str(tmp_path / "ours.pkl"), _Stream(n, width, 5, obs_dtype))  # type: ignore[arg-type]
    assert type(loaded) is VecNormalize and loaded.obs_rms.var.tobytes() == sb3.obs_rms.var.tobytes()
