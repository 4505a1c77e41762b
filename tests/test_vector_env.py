import multiprocessing
import os
import pickle
import re
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode, SyncVectorEnv

import cspr_gym  # noqa: F401
from cspr_gym import physics
from cspr_gym.envs import CSPREnv, CSPRVectorEnv
from cspr_gym.envs.simulation import MAX_THREADS, PARALLEL_MIN_ROBOTS, Simulation
from cspr_gym.envs.threads import usable_cpus
from cspr_gym.envs.vector_env import RESET_INFO_NAMES
from cspr_gym.params import RobotParams
from cspr_gym.references import Hold, make_reference
from cspr_gym.scenarios import scenario_env_kwargs

SHORT = Hold((0.05, 0.1, -0.7), duration=0.06)  # 30 steps: truncations come quickly


def _actions(n_steps: int, num_envs: int, seed: int = 0, scale: float = 8.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform(-scale, scale, (n_steps, num_envs, 3)).astype(np.float32)


def _assert_infos_equal(a: dict[str, Any], b: dict[str, Any], where: str) -> None:
    assert set(a) == set(b), (where, sorted(set(a) ^ set(b)))
    for key in a:
        x, y = np.asarray(a[key]), np.asarray(b[key])
        assert x.shape == y.shape and x.dtype == y.dtype, (where, key, x.shape, y.shape, x.dtype, y.dtype)
        if x.dtype == object:
            assert all(p == q for p, q in zip(x, y, strict=True)), (where, key, x, y)
        elif x.dtype.kind == "f":
            np.testing.assert_allclose(x, y, rtol=0, atol=1e-12, err_msg=f"{where} {key}")
            assert np.array_equal(np.isnan(x), np.isnan(y)), (where, key)
        else:
            assert np.array_equal(x, y), (where, key, x, y)


def _run_both(kwargs: dict[str, Any], num_envs: int, n_steps: int, seed: int, actions: np.ndarray) -> tuple[int, int]:
    """Step the native vector env and SyncVectorEnv of single envs side by side; compare everything."""
    native = CSPRVectorEnv(num_envs, **kwargs)
    sync = SyncVectorEnv([lambda: CSPREnv(**kwargs) for _ in range(num_envs)])
    obs_n, info_n = native.reset(seed=seed)
    obs_s, info_s = sync.reset(seed=seed)
    np.testing.assert_allclose(obs_n, obs_s, rtol=0, atol=1e-12)
    _assert_infos_equal(info_n, info_s, "reset")
    ended = resets = 0
    for t in range(n_steps):
        out_n = native.step(actions[t])
        out_s = sync.step(actions[t])
        assert out_n[0].dtype == out_s[0].dtype == np.float32
        np.testing.assert_allclose(out_n[0], out_s[0], rtol=0, atol=1e-12, err_msg=f"obs at step {t}")
        np.testing.assert_allclose(out_n[1], out_s[1], rtol=0, atol=1e-12, err_msg=f"reward at step {t}")
        np.testing.assert_array_equal(out_n[2], out_s[2])
        np.testing.assert_array_equal(out_n[3], out_s[3])
        _assert_infos_equal(out_n[4], out_s[4], f"step {t}")
        ended += int(np.sum(out_n[2] | out_n[3]))
        resets += int(np.sum(out_n[4].get("_reference_name", 0)))
    return ended, resets


@pytest.mark.parametrize(
    ("kwargs", "n_steps"),
    [
        ({"reference": SHORT}, 200),
        ({"reference": "random", "preview_steps": 3, "preview_stride": 2}, 420),
        ({"reference": SHORT, "frame_skip": 3, **scenario_env_kwargs("randomized")}, 120),
    ],
    ids=["short-hold", "random-preview", "randomized-frameskip"],
)
def test_vector_env_matches_single_envs_across_autoresets(kwargs: dict[str, Any], n_steps: int) -> None:
    num_envs = 3
    ended, resets = _run_both(kwargs, num_envs, n_steps, seed=7, actions=_actions(n_steps, num_envs))
    assert ended >= num_envs  # episodes did end ...
    assert resets >= num_envs - 1  # ... and the robots were reset on the next step


def test_make_vec_uses_the_native_vector_env() -> None:
    env = gym.make_vec("CSPR-v0", num_envs=5, vectorization_mode="vector_entry_point", reference="line")
    native = env.unwrapped
    assert isinstance(native, CSPRVectorEnv)
    assert env.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    assert env.action_space.shape == (5, 3) and env.observation_space.shape[0] == 5
    single = CSPREnv(reference="line")
    assert env.single_observation_space == single.observation_space
    assert env.single_action_space == single.action_space
    assert native.observation_structure == single.observation_structure
    assert native.nominal_params == single.nominal_params and native.dt == single.dt
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    env.action_space.seed(0)
    obs, rewards, terminated, truncated, infos = env.step(env.action_space.sample())
    assert env.observation_space.contains(obs)
    assert rewards.shape == (5,) and rewards.dtype == np.float64
    assert terminated.dtype == truncated.dtype == np.bool_
    assert infos["tensions"].shape == (5, 3) and infos["_tensions"].all()
    env.close()


def test_seeding_matches_single_env_resets_with_seed_plus_index() -> None:
    native = CSPRVectorEnv(4, reference="random")
    obs, info = native.reset(seed=11)
    for i in range(4):
        single_obs, single_info = CSPREnv(reference="random").reset(seed=11 + i)
        np.testing.assert_array_equal(obs[i], single_obs)
        assert info["reference_name"][i] == single_info["reference_name"]
    again, _ = CSPRVectorEnv(4, reference="random").reset(seed=[11, 12, 13, 14])
    np.testing.assert_array_equal(obs, again)
    other, _ = CSPRVectorEnv(4, reference="random").reset(seed=12)
    assert not np.array_equal(obs[0], other[0])
    np.testing.assert_array_equal(obs[1:], other[:3])


def test_next_step_autoreset_returns_the_reset_and_ignores_the_action() -> None:
    env = CSPRVectorEnv(2, reference=SHORT)
    obs0, _ = env.reset(seed=3)
    actions = np.zeros((2, 3), dtype=np.float32)
    k = 0
    while True:
        _, _, terminated, truncated, infos = env.step(actions)
        k += 1
        if truncated.any() or terminated.any():
            break
    assert k == 30 and truncated.all() and not terminated.any()
    assert "_reference_name" not in infos
    wild = np.array([[8.0, -8.0, 8.0], [-8.0, 8.0, -8.0]], dtype=np.float32)  # ignored: the robots reset
    obs, rewards, terminated, truncated, infos = env.step(wild)
    np.testing.assert_array_equal(obs, obs0)
    np.testing.assert_array_equal(rewards, 0.0)
    assert not terminated.any() and not truncated.any()
    assert infos["_reference_name"].all() and list(infos["reference_name"]) == ["hold", "hold"]
    np.testing.assert_array_equal(infos["time"], 0.0)
    assert "contour_error" not in infos and "termination_reason" not in infos  # nobody stepped
    obs, _, _, _, infos = env.step(actions)  # an ordinary step again
    assert infos["_contour_error"].all() and "_reference_name" not in infos
    np.testing.assert_allclose(infos["time"], env.dt)


def test_termination_reasons_are_the_single_envs() -> None:
    # white box: robot 0's state is made non-finite, robot 1 is put below the workspace, robot 2
    # goes on; the vector env reads the reasons from the terminated flags, the single env from
    # the non-finite and left-workspace flags
    env = CSPRVectorEnv(3, reference=SHORT)
    singles = [CSPREnv(reference=SHORT) for _ in range(3)]
    env.reset(seed=0)
    for i, single in enumerate(singles):
        single.reset(seed=i)
    env._sim.state[0, 0] = singles[0]._sim.state[0, 0] = np.nan
    env._sim.state[1, 2] = singles[1]._sim.state[0, 2] = -3.0  # m, below the workspace
    actions = _actions(1, 3, seed=0, scale=0.1)[0]
    _, _, terminated, _, infos = env.step(actions)
    reasons = [single.step(a)[4]["termination_reason"] for single, a in zip(singles, actions, strict=True)]
    assert list(infos["termination_reason"]) == reasons == ["non_finite_state", "left_workspace", None]
    assert list(terminated) == [True, True, False] and infos["_termination_reason"].all()


def test_mixed_step_gives_each_robot_its_entries() -> None:
    env = CSPRVectorEnv(2, reference=SHORT)
    sync = SyncVectorEnv([lambda: CSPREnv(reference=SHORT) for _ in range(2)])
    actions = _actions(60, 2, seed=1, scale=0.5)
    for e in (env, sync):  # robot 0 restarts 10 steps later than robot 1
        e.reset(seed=0)
        for a in actions[:10]:
            e.step(a)
        e.reset(options={"reset_mask": np.array([True, False])})
    mixed = 0
    for t, a in enumerate(actions[10:]):
        out, ref = env.step(a), sync.step(a)
        np.testing.assert_allclose(out[0], ref[0], rtol=0, atol=1e-12)
        _assert_infos_equal(out[4], ref[4], f"step {t}")
        if "_reference_name" in out[4]:
            mixed += 1
            infos = out[4]
            assert infos["_reference_name"].sum() == 1 and infos["_contour_error"].sum() == 1
            assert (infos["_contour_error"] != infos["_reference_name"]).all()
            assert infos["_tensions"].all()  # a step entry for one robot, a reset entry for the other
    assert mixed == 2


def test_info_keys_builds_those_step_entries_with_the_same_values() -> None:
    keys = ("cost", "slack", "tension_max", "termination_reason", "observation_clipped")
    hold = Hold((0.05, 0.1, -0.7), duration=0.7)  # robot 0 falls out of the workspace after ~300 steps
    full, lean = CSPRVectorEnv(3, reference=hold), CSPRVectorEnv(3, reference=hold, info_keys=keys)
    actions = _actions(360, 3, seed=2, scale=1.0)
    actions[:, 0] = -8.0  # full unwinding torque
    steps = ended = 0
    for e in (full, lean):
        e.reset(seed=4)
    for t, a in enumerate(actions):
        out_f, out_l = full.step(a), lean.step(a)
        for x, y in zip(out_f[:4], out_l[:4], strict=True):
            np.testing.assert_array_equal(x, y)
        info_f, info_l = out_f[4], out_l[4]
        _assert_infos_equal({k: info_l[k] for k in keys if k in info_l}, {k: info_f[k] for k in keys if k in info_f}, t)
        assert set(info_l) <= set(info_f)
        for key in set(info_l) - set(keys) - {f"_{k}" for k in keys}:  # entries of the robots that reset
            assert "_reference_name" in info_l, (t, key)
            if not key.startswith("_"):
                rows = info_l[f"_{key}"]
                assert (info_f[f"_{key}"] >= rows).all(), (t, key)
                _assert_infos_equal({key: np.asarray(info_l[key])[rows]}, {key: np.asarray(info_f[key])[rows]}, t)
        steps += "_cost" in info_l
        ended += int(out_f[2].sum())
    assert steps == 360 and ended >= 1  # terminations (and its reason) and autoresets were compared
    lean.info_keys = None
    assert lean.info_keys is None and "tensions" in lean.step(np.zeros((3, 3), dtype=np.float32))[4]
    with pytest.raises(ValueError, match=r"^info_keys \['bogus'\] are not step info entries; expected some of "):
        lean.info_keys = ["cost", "bogus"]
    with pytest.raises(ValueError, match=r"^info_keys must be None or a sequence of step info names, got 'cost'$"):
        CSPRVectorEnv(1, info_keys="cost")


def test_disabled_autoreset_and_reset_mask() -> None:
    env = CSPRVectorEnv(3, reference=SHORT, autoreset_mode="Disabled")
    assert env.metadata["autoreset_mode"] == AutoresetMode.DISABLED
    obs0, _ = env.reset(seed=5)
    for _ in range(30):
        obs, _, _, truncated, _ = env.step(np.zeros((3, 3), dtype=np.float32))
    assert truncated.all()
    before = obs.copy()
    mask = np.array([True, False, True])
    obs, infos = env.reset(options={"reset_mask": mask})
    np.testing.assert_array_equal(obs[mask], obs0[mask])
    np.testing.assert_array_equal(obs[1], before[1])
    np.testing.assert_array_equal(infos["_reference_name"], mask)
    obs, _, _, _, infos = env.step(np.zeros((3, 3), dtype=np.float32))  # no autoreset: all step
    assert infos["_contour_error"].all()


@pytest.mark.parametrize(
    "kwargs",
    [
        {"reference": "random", "preview_steps": 2},
        # per-period hooks (delays, sensors, disturbances) split the agent step: several parallel calls
        {"reference": "random", "frame_skip": 2, **scenario_env_kwargs("realistic")},
    ],
    ids=["nominal", "realistic"],
)
def test_threads_do_not_change_results(kwargs: dict[str, Any]) -> None:
    one = CSPRVectorEnv(7, num_threads=1, **kwargs)
    three = CSPRVectorEnv(7, num_threads=3, **kwargs)
    assert one.num_threads == 1 and three.num_threads == 3
    np.testing.assert_array_equal(one.reset(seed=1)[0], three.reset(seed=1)[0])
    for a in _actions(150, 7, seed=2):
        x, y = one.step(a), three.step(a)
        for u, v in zip(x[:4], y[:4], strict=True):
            np.testing.assert_array_equal(u, v)
        _assert_infos_equal(x[4], y[4], "threads")


@pytest.mark.slow
@pytest.mark.parametrize(
    "kwargs",
    [
        {"reference": "random", "preview_steps": 2, "frame_skip": 2, "substeps": 2},
        {"reference": "random", "params": RobotParams(cable_model="elastic"), "frame_skip": 2},
    ],
    ids=["rigid-frameskip-substeps", "elastic"],
)
def test_blocks_of_robots_match_single_envs_and_threads(kwargs: dict[str, Any]) -> None:
    # the physics steps robots physics.BLOCK at a time in SIMD lanes: more robots than a block,
    # not a multiple of it, split into thread ranges that are not either, give the single envs' bits
    num_envs = physics.BLOCK + 5
    actions = _actions(40, num_envs, seed=3)
    _run_both(kwargs, num_envs, 40, seed=5, actions=actions)
    one = CSPRVectorEnv(num_envs, num_threads=1, **kwargs)
    three = CSPRVectorEnv(num_envs, num_threads=3, **kwargs)
    np.testing.assert_array_equal(one.reset(seed=5)[0], three.reset(seed=5)[0])
    for a in actions:
        x, y = one.step(a), three.step(a)
        for u, v in zip(x[:4], y[:4], strict=True):
            np.testing.assert_array_equal(u, v)
        _assert_infos_equal(x[4], y[4], "threads")


def _step_in_child(queue: Any) -> None:
    env = CSPRVectorEnv(PARALLEL_MIN_ROBOTS)
    env.reset(seed=0)
    obs = env.step(np.zeros((PARALLEL_MIN_ROBOTS, 3)))[0]
    queue.put((obs.sum(), env.thread_choice.parallel_steps))


@pytest.mark.skipif(usable_cpus() < 2, reason="one CPU: the vector env never starts threads, nothing to check")
def test_threads_in_a_forked_child() -> None:
    # numba kills a child forked after GNU OpenMP started; such a child steps in one thread instead
    env = CSPRVectorEnv(PARALLEL_MIN_ROBOTS)
    env.reset(seed=0)
    expected = env.step(np.zeros((PARALLEL_MIN_ROBOTS, 3)))[0].sum()
    assert env.num_threads > 1
    ctx = multiprocessing.get_context("fork")
    queue = ctx.Queue()
    child = ctx.Process(target=_step_in_child, args=(queue,))
    child.start()
    child.join(60)
    assert child.exitcode == 0
    assert queue.get(timeout=5) == (expected, 0)  # same numbers, no parallel step


def test_default_thread_count() -> None:
    config = CSPRVectorEnv(1).config
    assert Simulation(config, PARALLEL_MIN_ROBOTS - 1).num_threads == 1
    assert Simulation(config, PARALLEL_MIN_ROBOTS).num_threads == min(len(os.sched_getaffinity(0)), MAX_THREADS)
    assert Simulation(config, 1, num_threads=4).num_threads == 1  # never more ranges than robots


@pytest.mark.parametrize(
    ("action", "message"),
    [
        (np.zeros((3, 3)), r"^action must be motor torques of shape \(2, 3\) \(N·m\), got shape \(3, 3\)$"),
        (np.zeros(3), r"^action must be motor torques of shape \(2, 3\) \(N·m\), got shape \(3,\)$"),
        (np.array([[0.0, np.nan, 0.0], [0.0, 0.0, 0.0]]), r"^action must be finite motor torques \(N·m\)"),
        (np.array([[0.0, 0.0, 0.0], [np.inf, 0.0, 0.0]]), r"^action must be finite motor torques \(N·m\)"),
    ],
)
def test_bad_actions_raise_before_anything_moves(action: np.ndarray, message: str) -> None:
    env = CSPRVectorEnv(2)
    env.reset(seed=0)
    state = env.state
    with pytest.raises(ValueError, match=message):
        env.step(action)
    np.testing.assert_array_equal(env.state, state)
    env.step(np.zeros((2, 3)))  # still usable


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"num_envs": 0}, r"^num_envs must be an integer >= 1, got 0$"),
        ({"num_envs": 2.5}, r"^num_envs must be an integer >= 1, got 2.5$"),
        ({"render_mode": "human"}, r"^the vector env does not render"),
        ({"autoreset_mode": "SameStep"}, r"^autoreset_mode must be one of \['NextStep', 'Disabled'\], got 'SameStep'$"),
        ({"autoreset_mode": "sometimes"}, r"^autoreset_mode must be one of"),
        ({"reference": 3}, r"^reference must be a name or a Reference, got int$"),
        ({"bogus": 1}, r"^unknown argument of CSPR-v0 \(.*'bogus'\); see CSPREnv for the arguments$"),
        ({"num_threads": 0}, r"^num_threads must be an integer >= 1, got 0$"),
        ({"frame_skip": 0}, r"^frame_skip must be an integer >= 1, got 0$"),
    ],
)
def test_bad_constructor_arguments(kwargs: dict[str, Any], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        CSPRVectorEnv(**kwargs)


def test_bad_reset_arguments_and_step_before_reset() -> None:
    env = CSPRVectorEnv(2)
    with pytest.raises(RuntimeError, match=re.escape("call reset() before step()")):
        env.step(np.zeros((2, 3)))
    with pytest.raises(ValueError, match=r"^seed must be None, an int or a list of 2 seeds, got \[1\]$"):
        env.reset(seed=[1])
    with pytest.raises(ValueError, match=r"^unknown reset option\(s\) \['bogus'\]"):
        env.reset(options={"bogus": 1})
    with pytest.raises(ValueError, match=r"^options\['reset_mask'\] must be a \(2,\) bool array"):
        env.reset(options={"reset_mask": np.array([1, 0])})


def test_pickle_round_trip_continues_identically() -> None:
    env = CSPRVectorEnv(3, reference="random")
    env.reset(seed=4)
    actions = _actions(60, 3, seed=5, scale=1.0)
    for a in actions[:20]:
        env.step(a)
    clone = pickle.loads(pickle.dumps(env))
    for a in actions[20:]:
        x, y = env.step(a), clone.step(a)
        np.testing.assert_array_equal(x[0], y[0])
        np.testing.assert_array_equal(x[1], y[1])


# --- the Stable-Baselines3 adapter ---------------------------------------------------------


def _assert_info_dicts_equal(a: dict[str, Any], b: dict[str, Any], where: str) -> None:
    assert set(a) == set(b), (where, sorted(set(a) ^ set(b)))
    for key in a:
        x, y = a[key], b[key]
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            np.testing.assert_allclose(np.asarray(x, float), np.asarray(y, float), rtol=0, atol=1e-12, err_msg=key)
        else:
            assert x == y or (x != x and y != y), (where, key, x, y)


def test_sb3_adapter_matches_dummy_vec_env() -> None:
    pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.vec_env import DummyVecEnv

    from cspr_gym.envs.sb3 import CSPRVecEnv

    kwargs = {"reference": SHORT}
    native = CSPRVecEnv.make(3, **kwargs)
    dummy = DummyVecEnv([lambda: CSPREnv(**kwargs) for _ in range(3)])
    for venv in (native, dummy):
        venv.seed(9)
    np.testing.assert_array_equal(native.reset(), dummy.reset())
    for i in range(3):
        _assert_info_dicts_equal(native.reset_infos[i], dummy.reset_infos[i], "reset")
    dones_seen = 0
    for t, a in enumerate(_actions(70, 3, seed=3)):
        obs_n, rew_n, done_n, info_n = native.step(a)
        obs_d, rew_d, done_d, info_d = dummy.step(a)
        np.testing.assert_allclose(obs_n, obs_d, rtol=0, atol=1e-12, err_msg=f"step {t}")
        assert rew_n.dtype == rew_d.dtype == np.float32
        np.testing.assert_array_equal(rew_n, rew_d)
        np.testing.assert_array_equal(done_n, done_d)
        for i in range(3):
            _assert_info_dicts_equal(info_n[i], info_d[i], f"step {t} robot {i}")
            _assert_info_dicts_equal(native.reset_infos[i], dummy.reset_infos[i], f"step {t} reset {i}")
        dones_seen += int(done_n.sum())
    assert dones_seen >= 6  # autoresets (truncations every 30 steps) were compared
    lean = CSPRVecEnv.make(2, info_keys=("cost",), **kwargs)
    lean.reset()
    _, _, _, infos = lean.step(np.zeros((2, 3), dtype=np.float32))
    assert set(infos[0]) == {"cost", "TimeLimit.truncated"}
    assert lean.venv.unwrapped.info_keys == ("cost",)  # the vector env builds only that one


def test_sb3_adapter_vec_env_api_and_ppo() -> None:
    pytest.importorskip("stable_baselines3")
    from gymnasium.wrappers.vector import RescaleAction
    from stable_baselines3 import PPO

    from cspr_gym.envs.sb3 import CSPRVecEnv

    unit = np.ones(3, dtype=np.float32)
    venv = CSPRVecEnv(RescaleAction(CSPRVectorEnv(4, reference=SHORT), -unit, unit))
    assert venv.num_envs == 4 and venv.action_space.high.tolist() == [1.0, 1.0, 1.0]
    assert venv.get_attr("dt") == [0.002] * 4
    assert venv.get_attr("observation_structure", indices=[1, 2])[0]["position"] == slice(0, 3)
    assert venv.env_method("__repr__", indices=0) == ["CSPRVectorEnv(num_envs=4)"]
    assert venv.env_is_wrapped(gym.Wrapper) == [False] * 4
    venv.set_attr("default_reference", SHORT)
    with pytest.raises(ValueError, match="set_attr applies to all of them"):
        venv.set_attr("default_reference", SHORT, indices=[0])
    with pytest.raises(ValueError, match="must be a gymnasium VectorEnv"):
        CSPRVecEnv(CSPREnv())  # type: ignore[arg-type]
    model = PPO("MlpPolicy", venv, n_steps=16, batch_size=32, n_epochs=1, seed=0, device="cpu")
    model.learn(total_timesteps=128)
    action, _ = model.predict(venv.reset(), deterministic=True)
    assert action.shape == (4, 3) and np.all(np.abs(action) <= 1.0)
    venv.close()


# --- cspr bench ----------------------------------------------------------------------------


def test_bench_cli_smoke(tmp_path: Any) -> None:
    import json

    from cspr_gym.cli import main

    out = tmp_path / "bench.json"
    argv = ["bench", "--steps", "40", "--vector-sizes", "1,3", "--vector-robot-steps", "30", "--repeats", "1"]
    argv += ["--train-timesteps", "0"]
    argv += ["--controllers", "pid,no-such-controller", "--controller-steps", "5", "--json", str(out)]
    assert main(argv) == 0
    record = json.loads(out.read_text())
    for key in ("env_steps_per_s", "pendulum_steps_per_s", "env_vs_pendulum", "pid_step_median_us", "pid_step_p99_us"):
        assert record[key] > 0, key
    assert set(record["vector_steps_per_s"]) == {"1", "3"}
    assert record["pid_steps"] == 5
    assert record["no_such_controller_step_median_us"] is None
    assert "no-such-controller" in record["controllers_skipped"]
    assert main(["bench", "--steps", "0"]) == 2  # bad input: a clear error, exit code 2


def test_bench_threads_and_busy_cores(tmp_path: Any) -> None:
    import json

    from cspr_gym.cli import main

    out = tmp_path / "bench.json"
    argv = ["bench", "--steps", "20", "--vector-sizes", "3", "--vector-robot-steps", "30", "--repeats", "1"]
    argv += ["--train-timesteps", "0"]
    assert main([*argv, "--controllers", "", "--num-threads", "2", "--busy-cores", "1", "--json", str(out)]) == 0
    record = json.loads(out.read_text())
    assert record["busy_cores"] == 1 and record["vector_num_threads_argument"] == 2
    assert record["vector_threads"] == {"3": 2}
    assert record["vector_parallel_share"] == {"3": 1.0}  # a given thread count is kept on every step
    assert set(record["vector_steps_per_s_one_thread"]) == {"3"}
    assert main([*argv, "--num-threads", "0"]) == 2
    assert main([*argv, "--busy-cores", "-1"]) == 2


def test_bench_times_the_compiled_steps_parts(tmp_path: Any) -> None:
    import json

    from cspr_gym.cli import main

    out = tmp_path / "bench.json"
    argv = ["bench", "--steps", "20", "--vector-sizes", "1", "--vector-robot-steps", "30", "--repeats", "1"]
    argv += ["--train-timesteps", "0", "--controllers", ""]
    assert main([*argv, "--kernel-parts", "40", "--json", str(out)]) == 0
    record = json.loads(out.read_text())
    parts = record["kernel_parts_ns"]
    assert set(parts) == {"step", "advance", "evaluate", "observe"} and min(parts.values()) > 0
    assert record["kernel_parts_num_envs"] == 40
    from cspr_gym.envs.threads import usable_cpus

    if usable_cpus() >= 2:  # the one-call step's two robot ranges, alone and in two threads
        halves = record["kernel_halves_us"]
        assert set(halves) == {"first_half", "second_half", "both_in_threads"} and min(halves.values()) > 0
    else:
        assert "kernel_halves_us" not in record
    assert main([*argv, "--kernel-parts", "-1"]) == 2


def test_bench_profile_writes_reports(tmp_path: Any) -> None:
    pytest.importorskip("pyinstrument")
    from cspr_gym.cli import main

    argv = ["bench", "--steps", "20", "--vector-sizes", "1,3", "--vector-robot-steps", "30", "--repeats", "1"]
    argv += ["--train-timesteps", "0"]
    assert main([*argv, "--controllers", "", "--profile", str(tmp_path)]) == 0
    assert "env_steps_per_s" in (tmp_path / "profile_single.txt").read_text()
    assert "vector_steps_per_s" in (tmp_path / "profile_vector_3.txt").read_text()


@pytest.mark.slow
def test_bench_measures_training_side_by_side_with_pendulum() -> None:
    pytest.importorskip("stable_baselines3")
    from cspr_gym.commands import bench

    rate, share = bench.train_steps_per_s("CSPR-v0", 1, 1, seed=0)  # one rollout of the shipped settings
    pendulum, pendulum_share = bench.train_steps_per_s("Pendulum-v1", 1, 1, seed=0)
    assert rate > 0 and pendulum > 0 and 0 < share < 1 and 0 < pendulum_share < 1
    record = {
        "machine": {"cpu_count": 2, "load_average_before": [1.0], "load_average_after": [1.0]},
        "env_steps_per_s": 2.0,
        "env_step_us": 5e5,
        "pendulum_steps_per_s": 1.0,
        "pendulum_step_us": 1e6,
        "env_vs_pendulum": 2.0,
        "vector_steps_per_s": {"1024": 1e6},
        "vector_threads": {"1024": 1},
        "train_steps_per_s": rate,
        "pendulum_train_steps_per_s": pendulum,
        "train_vs_pendulum": rate / pendulum,
        "train_env_share": share,
        "pendulum_train_env_share": pendulum_share,
        "controllers_skipped": {},
    }
    report = bench.format_report(record)
    assert "CSPR-v0 / Pendulum-v1           2.00  (target >= 1.5: met)" in report
    assert "robot-steps/s  (1 thread)  (target >= 3,000,000: not met)" in report
    assert "(target >= 0.9: " in report and "(target <= 0.2: " in report


def test_one_call_step_gives_the_numbers_of_the_separate_kernels() -> None:
    # without per-period hooks a step is one compiled call (step_robots); the separate kernels
    # (command, advance, evaluate, observe), which the hooks need, must give the same bits
    config = CSPRVectorEnv(1, reference="random", frame_skip=3, preview_steps=2).config
    fused, split = Simulation(config, 5), Simulation(config, 5)
    split._hooks = True  # white box: take the path of the hooks with none of them
    for sim in (fused, split):
        rng = np.random.default_rng(0)
        for i in range(5):
            sim.reset_robot(i, make_reference(f"random-{i}"), rng)
    np.testing.assert_array_equal(fused.observe(), split.observe())
    for a in _actions(120, 5, seed=4):
        x, y = fused.step(a), split.step(a)
        np.testing.assert_array_equal(x.out, y.out)
        np.testing.assert_array_equal(x.flags, y.flags)
        np.testing.assert_array_equal(fused.observe(), split.observe())
        np.testing.assert_array_equal(fused.observation_clipped, split.observation_clipped)


def test_one_call_step_writes_every_result_entry() -> None:
    # the one-call step's result arrays are allocated uninitialized: whatever they held before,
    # it writes the same numbers (padding 0), here from arrays full of NaN and True
    from cspr_gym.envs import kernels
    from cspr_gym.envs.layout import N_FLAG_ROWS, N_FLOAT_ROWS

    sim = Simulation(CSPRVectorEnv(1, preview_steps=1).config, 3)
    for i in range(3):
        sim.reset_robot(i, make_reference("circle"))
    before = sim._floats.copy(), sim._ints.copy()
    runs = []
    for fill in (0, 1):
        sim._floats[:], sim._ints[:] = before
        results = np.full((3, N_FLOAT_ROWS, 3), np.nan if fill else 0.0)
        marks = np.full((3, N_FLAG_ROWS, 3), bool(fill))
        obs = np.full((3, sim._obs_high.shape[0]), np.nan if fill else 0.0, dtype=np.float32)
        rewards, ends = np.full(3, np.nan if fill else 0.0), np.full((3, 3), bool(fill))
        assert kernels.step_robots(
            0, 3, 0, _actions(1, 3, seed=7)[0].reshape(-1), *sim._fused_args, results, marks, obs, rewards, ends
        )
        runs.append((results, marks, obs, rewards, ends))
    for x, y in zip(*runs, strict=True):
        np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize(
    "kwargs",
    [{}, {"sensors": scenario_env_kwargs("realistic")["sensors"]}],
    ids=["state", "encoders"],  # the kept compiled observe; numba's dispatch (readings change layout)
)
def test_after_autoresets_only_the_reset_robots_are_observed_anew(kwargs: dict[str, Any]) -> None:
    # a step's observation stands for the robots that did not reset; those that did are observed
    # anew: the same bits as observing every robot again
    env = CSPRVectorEnv(6, reference=SHORT, preview_steps=2, **kwargs)
    env.reset(seed=3)
    resets = 0
    for a in _actions(80, 6, seed=5):
        obs, _, _, _, infos = env.step(a)
        resets += int(np.sum(infos.get("_reference_name", 0)))
        clipped = env._sim.observation_clipped.copy()
        env._sim._pending = None  # white box: observe all robots again
        np.testing.assert_array_equal(obs, env._sim.observe())
        np.testing.assert_array_equal(clipped, env._sim.observation_clipped)
    assert resets >= 6


def test_shared_rows_reuse_released_rows_and_keep_every_block() -> None:
    from cspr_gym.envs.rows import SharedRows

    rng = np.random.default_rng(0)
    shared, live, most = SharedRows(4), {}, 0
    keys = [object() for _ in range(300)]
    for k, key in enumerate(keys):
        rows = rng.normal(size=(int(rng.choice([50, 50, 80, 20])), 4))
        shared.acquire(key, lambda rows=rows: rows)
        live[k] = rows
        if len(live) > 8:  # an episode ends: its rows are released
            gone = int(rng.choice(list(live)))
            shared.release(keys[gone])
            del live[gone]
        for j, rows in live.items():
            start = shared.start(keys[j])
            np.testing.assert_array_equal(shared.data[start : start + len(rows)], rows)
        most = max(most, shared._end)
    assert most < 20 * 80  # released rows were used again (not 300 blocks one after another until a compaction)


class _PerRobotResetInfos(CSPRVectorEnv):
    """The reset infos as Gymnasium builds them: ``_add_info`` of each robot's ``reset_info``."""

    def _add_reset_infos(self, infos: dict[str, Any], robots: np.ndarray) -> None:
        from cspr_gym.envs.cspr_env import reset_info

        for i in robots:
            self._add_info(infos, reset_info(self._sim, int(i)), int(i))


def _assert_same_bits(a: dict[str, Any], b: dict[str, Any], where: object) -> None:
    assert list(a) == list(b), (where, list(a), list(b))  # the same keys in the same order
    for key in a:
        x, y = a[key], b[key]
        assert type(x) is type(y) and x.dtype == y.dtype and x.shape == y.shape, (where, key)
        if x.dtype == object:
            assert all(p is q or p == q for p, q in zip(x, y, strict=True)), (where, key, x, y)
        else:
            assert x.tobytes() == y.tobytes(), (where, key, x, y)


_RANDOMIZED_ONLY = {k: scenario_env_kwargs("randomized")[k] for k in ("params", "nominal_params", "randomization")}


@pytest.mark.parametrize(
    "kwargs",
    [
        {"reference": "random", "preview_steps": 2},
        {"reference": SHORT},  # one reference, the nominal robot: the compiled reset's one row for all
        {"reference": SHORT, "info_keys": ("cost", "tensions", "termination_reason")},
        {"reference": SHORT, **scenario_env_kwargs("randomized")},
        {"reference": SHORT, "preview_steps": 1, **_RANDOMIZED_ONLY},
    ],
    ids=["random", "one-reference", "some-info-keys", "randomized", "randomized-no-hooks"],
)
def test_reset_infos_of_a_step_in_one_pass_are_those_of_each_robot(kwargs: dict[str, Any]) -> None:
    # several robots reset in one step (autoreset and reset_mask), at different times: their
    # infos, built in one pass, have the keys, order, dtypes, values and masks of _add_info's;
    # and the compiled reset of their rows (without per-period hooks) is the Python one, robot
    # after robot, to the bit (the state, the packed buffers, the step's results, the observation)
    num_envs = 6
    batched, per_robot = CSPRVectorEnv(num_envs, **kwargs), _PerRobotResetInfos(num_envs, **kwargs)
    per_robot._sim.compiled_resets = False
    actions = _actions(90, num_envs, seed=3, scale=8.0)
    actions[:, :3] *= 0.05  # half the robots stay in the workspace
    outs = [e.reset(seed=5) for e in (batched, per_robot)]
    _assert_same_bits(outs[0][1], outs[1][1], "reset")
    assert {k for k in outs[0][1] if not k.startswith("_")} == RESET_INFO_NAMES  # the masks resets write into
    several = terminated = 0
    for t, a in enumerate(actions):
        if t in (20, 25, 45):  # white box: robots 0, 3 and 5, then 2 alone, then 0 and 2 reach their episode's end
            ending = {20: [0, 3, 5], 25: [2], 45: [0, 2]}[t]  # (random paths are long)
            for e in (batched, per_robot):
                e._sim.step_index[ending] = e._sim.n_steps[ending] - 1
        if t == 33:  # robot 4 leaves the workspace: it terminates, and its reset clears the flag
            for e in (batched, per_robot):
                e._sim.state[4, :3] = e._sim._bounds[1] + 0.5
        if t == 40:  # robots 1 and 4 start again by themselves
            mask = np.isin(np.arange(num_envs), [1, 4])
            outs = [e.reset(options={"reset_mask": mask}) for e in (batched, per_robot)]
            _assert_same_bits(outs[0][1], outs[1][1], "reset_mask")
        if t == 42:  # robot 2 on a reference of its own: its autoreset at 46 goes back with robot 0's
            mask = np.isin(np.arange(num_envs), [2])
            outs = [e.reset(options={"reset_mask": mask, "reference": "line"}) for e in (batched, per_robot)]
            _assert_same_bits(outs[0][1], outs[1][1], "reset_mask with a reference")
        if t == 60:  # robots 3 and 5 given a list of references, all the env's own
            mask = np.isin(np.arange(num_envs), [3, 5])
            same = [batched.default_reference] * num_envs
            outs = [e.reset(options={"reset_mask": mask, "reference": same}) for e in (batched, per_robot)]
            _assert_same_bits(outs[0][1], outs[1][1], "reset_mask with a list of references")
        (obs_b, *flags_b, infos_b), (obs_p, *flags_p, infos_p) = batched.step(a), per_robot.step(a)
        terminated += t == 33 and bool(flags_b[0][4])
        assert obs_b.tobytes() == obs_p.tobytes()
        for x, y in zip(flags_b, flags_p, strict=True):
            assert x.tobytes() == y.tobytes()
        _assert_same_bits(infos_b, infos_p, t)
        for name in ("_floats", "_ints", "slack"):
            assert getattr(batched._sim, name).tobytes() == getattr(per_robot._sim, name).tobytes(), (t, name)
        several += 2 <= int(infos_b.get("_reference_name", np.zeros(1)).sum()) < num_envs
    assert several >= 1  # a step where some robots (not all) reset together
    assert terminated  # robot 4 terminated at step 33 (and reset at 34)
    np.testing.assert_array_equal(batched.state, per_robot.state)
    assert (batched._sim._reset_entry is not None) == (not batched._sim._hooks)  # the compiled reset ran
    assert per_robot._sim._reset_entry is None


def test_autoresets_make_generators_only_where_a_reset_draws() -> None:
    # on the env's fixed reference with the nominal robot a reset draws nothing: robots never
    # seeded get no generator; disturbances draw at every reset, so there the vector env hands
    # each robot its generator (it matches single envs with the same seeds across autoresets)
    env = CSPRVectorEnv(3, reference=SHORT)
    env.reset()
    ends = sum(int(np.sum(out[2] | out[3])) for out in (env.step(a) for a in _actions(70, 3, seed=1)))
    assert ends >= 3 and not env._sim.draws_at_reset and env._rngs == [None, None, None]
    disturbed = {"reference": SHORT, "disturbances": scenario_env_kwargs("realistic")["disturbances"]}
    assert CSPRVectorEnv(1, **disturbed)._sim.draws_at_reset
    _, resets = _run_both(disturbed, 3, 100, seed=4, actions=_actions(100, 3, seed=5, scale=1.0))
    assert resets >= 3
    # no robots: nothing happens (the compiled reset is not even loaded)
    sim = Simulation(env.config, 3)
    sim.reset_robots([], [], [])
    assert sim._unset == 3 and sim._reset_entry is None
    with pytest.raises(ValueError, match="one reference and one generator per robot: got 2 robots, 1 references"):
        sim.reset_robots([0, 1], [SHORT], [None, None])


def test_reset_robots_at_once_is_reset_robot_after_robot() -> None:
    # one generator for all robots: randomization, disturbances and sensor noise draw from it in
    # the order of robot after robot
    config = CSPRVectorEnv(1, **scenario_env_kwargs("randomized")).config
    one_by_one, at_once = Simulation(config, 5), Simulation(config, 5)
    references = [make_reference(name) for name in ("random-1", "circle", "random-2", "line", "random-3")]
    for sim in (one_by_one, at_once):
        sim.reset_robots(range(5), references[::-1], [np.random.default_rng(0)] * 5)
        sim.step(np.zeros((5, 3)))
    rng = np.random.default_rng(1)
    for i in (4, 0, 2):
        one_by_one.reset_robot(i, references[i], rng)
    at_once.reset_robots([4, 0, 2], [references[4], references[0], references[2]], [np.random.default_rng(1)] * 3)
    for sim in (one_by_one, at_once):
        assert sim._unset == 0 and sim._stale == [4, 0, 2]
    np.testing.assert_array_equal(one_by_one.observe(), at_once.observe())
    for name in ("_floats", "_ints", "slack"):
        np.testing.assert_array_equal(getattr(one_by_one, name), getattr(at_once, name), err_msg=name)
    assert one_by_one.true_params == at_once.true_params and one_by_one.references == at_once.references
    assert one_by_one.disturbance is not None and at_once.disturbance is not None
    np.testing.assert_array_equal(one_by_one.disturbance._table, at_once.disturbance._table)
    for x, y in zip(one_by_one.step(np.ones((5, 3))).out, at_once.step(np.ones((5, 3))).out, strict=True):
        np.testing.assert_array_equal(x, y)


def test_a_list_of_references_resets_each_robot_on_its_own_path_in_one_call() -> None:
    # options["reference"] as a list: robot i on entry i (None where it is not reset), the same
    # bits as resetting the robots one after another on their own references
    kwargs = {"reference": SHORT, **scenario_env_kwargs("randomized")}
    at_once, one_by_one = CSPRVectorEnv(4, **kwargs), CSPRVectorEnv(4, **kwargs)
    for e in (at_once, one_by_one):
        e.reset(seed=3)
    references = [make_reference("random-1"), None, "line", "random"]
    mask = np.array([True, False, True, True])
    obs, infos = at_once.reset(seed=[None, None, 7, None], options={"reference": references, "reset_mask": mask})
    for i in (0, 2, 3):
        alone = np.arange(4) == i
        seeds = [7 if k == i == 2 else None for k in range(4)]
        obs_1, infos_1 = one_by_one.reset(seed=seeds, options={"reference": references[i], "reset_mask": alone})
        assert infos["reference_name"][i] == infos_1["reference_name"][i]
        np.testing.assert_array_equal(infos["position"][i], infos_1["position"][i])
    assert obs.tobytes() == obs_1.tobytes() and infos["_reference_name"].tolist() == mask.tolist()
    assert [r.name for r in at_once.references] == [r.name for r in one_by_one.references]  # type: ignore[union-attr]
    assert at_once.references[0].name == "random-1" and at_once.references[2].name == "line"  # type: ignore[union-attr]
    for name in ("_floats", "_ints", "slack"):
        assert getattr(at_once._sim, name).tobytes() == getattr(one_by_one._sim, name).tobytes(), name
    actions = np.full((4, 3), 0.2, dtype=np.float32)
    assert at_once.step(actions)[0].tobytes() == one_by_one.step(actions)[0].tobytes()
    with pytest.raises(
        ValueError, match=r"options\['reference'\] as a list needs one reference per robot \(4\), got 2"
    ):
        at_once.reset(options={"reference": ["line", "circle"]})


def test_returned_arrays_never_change_under_a_caller_who_keeps_them() -> None:
    # Gymnasium users keep observations and infos: a later step (with resets or without) must not
    # write into anything an earlier step returned, shared masks included (they are read-only)
    env = CSPRVectorEnv(4, reference=SHORT)
    env.reset(seed=2)
    kept = []
    for t, a in enumerate(_actions(70, 4, seed=3)):
        out = env.step(a)
        copies = (out[0].copy(), out[1].copy(), out[2].copy(), out[3].copy(), {k: v.copy() for k, v in out[4].items()})
        kept.append((t, out, copies))
    resets = [t for t, out, _ in kept if "_reference_name" in out[4]]
    plain = [t for t, out, _ in kept if "_reference_name" not in out[4] and out[4]]
    assert resets and plain  # both kinds of step were kept
    for t, out, copies in kept:
        for a, b in zip(out[:4], copies[:4], strict=True):
            np.testing.assert_array_equal(a, b, err_msg=f"step {t}")
        _assert_infos_equal(out[4], copies[4], f"kept step {t}")
        for key, value in out[4].items():
            if key.startswith("_") and not value.flags.writeable:  # a mask shared by entries or steps
                with pytest.raises(ValueError, match="read-only"):
                    value[0] = not value[0]


def test_randomized_robots_step_with_their_episodes_row_of_the_parameter_table() -> None:
    # without per-period hooks a randomized robot's true robot is its own row of the parameter
    # table, written anew at each of its resets (and only then); the nominal robot (the
    # encoders') is another row; across autoresets the vector env gives the single envs' numbers
    # (which read their rows alike: the next test checks the rows' numbers against step_robot)
    from cspr_gym.envs import kernels

    kwargs = {"reference": SHORT, "frame_skip": 2, **_RANDOMIZED_ONLY}
    _, resets = _run_both(kwargs, 3, 100, seed=9, actions=_actions(100, 3, seed=2, scale=1.0))
    assert resets >= 3
    env = CSPRVectorEnv(3, **kwargs)
    env.reset(seed=9)
    sim, first = env._sim, list(env._sim.true_params)
    for _ in range(2):
        assert list(sim._param_row) == [kernels.OWN_ROWS + i for i in range(3)]
        packed = np.array([physics.pack_params(p) for p in sim.true_params])
        np.testing.assert_array_equal(sim.param_table[sim._param_row], packed)
        np.testing.assert_array_equal(sim.param_table[kernels.NOMINAL_ROW], physics.pack_params(sim.config.nominal))
        assert len(set(sim.true_params) | {sim.config.params, sim.config.nominal}) == 5
        env.reset(options={"reset_mask": np.array([True, False, True])})
    assert sim.true_params[1] is first[1] and sim.true_params[0] != first[0] and sim.true_params[2] != first[2]


@pytest.mark.parametrize("num_threads", [1, 2])
def test_each_robot_steps_with_its_row_of_the_parameter_table(num_threads: int) -> None:
    # white box: robots that share the true robot's row, robots with their own rows and one that
    # reads another robot's row, in a full block of SIMD lanes and a last block of two (stepped
    # one by one); each robot's step must be physics.step_robot's with the parameters of its row,
    # its observed pose encoder_pose's with the nominal robot's
    from cspr_gym.envs import kernels

    config = CSPRVectorEnv(1, frame_skip=2, **_RANDOMIZED_ONLY).config
    n = physics.BLOCK + 2
    sim = Simulation(config, n, num_threads=num_threads)
    rng = np.random.default_rng(3)
    for i in range(n):
        sim.reset_robot(i, make_reference("circle"), rng)
    sim._param_row[::3] = kernels.SHARED_ROW
    sim._param_row[1] = sim._param_row[n - 1]
    table, rows = sim.param_table.copy(), sim._param_row.copy()
    assert len({tuple(row) for row in table[rows]}) == n - n // 3 - 1 > 2
    nominal = physics.pack_params(config.nominal)
    w, s = np.empty((physics.WORK_ROWS, 3)), np.empty((physics.N_STAGES, physics.N_STATE))
    tensions, slack = np.empty((n, 3)), np.empty((n, 3), dtype=bool)
    for a in _actions(4, n, seed=8, scale=0.3):
        expected = sim.state.copy()
        commanded = np.clip(a.astype(np.float64), -config.params.motor_torque_limit, config.params.motor_torque_limit)
        for k in range(n):
            known = -1
            for _ in range(config.frame_skip):
                known = physics.step_robot(
                    expected, k, commanded[k], np.zeros(3), table[rows[k]], config.params.control_period,
                    config.physics_substeps, tensions, slack, w, s, known,
                )  # fmt: skip
        sim.step(a)
        np.testing.assert_array_equal(sim.state, expected)
        np.testing.assert_array_equal(sim.tensions, tensions)
        pos, vel = np.empty((n, 3)), np.empty((n, 3))
        for k in range(n):
            physics.encoder_pose(expected[:, 6:9], expected[:, 9:12], nominal, k, pos, vel, w)
        obs = sim.observe()
        assert not sim.observation_clipped.any()
        np.testing.assert_array_equal(obs[:, :6], np.hstack([pos, vel]).astype(np.float32))
    np.testing.assert_array_equal(sim._param_row, rows)


@pytest.mark.parametrize("kwargs", [{}, {"torque_delay": 1}], ids=["one_call", "hooks"])
def test_step_results_rewards_and_ends_are_the_columns(kwargs: dict[str, Any]) -> None:
    # the contiguous rewards and end flags a step gives (written by the one-call kernel, else
    # copied) hold its columns' numbers; a robot reset after the step reads 0 and False there too
    from cspr_gym.envs.layout import END_FLAGS

    env = CSPRVectorEnv(5, reference=SHORT, **kwargs)
    env.reset(seed=4)
    sim = env._sim
    seen_reset = False
    for a in _actions(40, 5, seed=9):
        result = sim.step(a)
        ended = result["terminated"] | result["truncated"]
        if ended.any():
            robots = ended.nonzero()[0]
            env._reset_robots(robots, None, result)
            seen_reset = True
        np.testing.assert_array_equal(result.rewards, result["reward"])
        for k, name in enumerate(END_FLAGS[:2]):
            np.testing.assert_array_equal(result.ends[k], result[name])
        if not ended.any():
            np.testing.assert_array_equal(result.ends[2], result["observation_clipped"])
        sim.observe()
    assert seen_reset
