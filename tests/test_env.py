"""CSPR-v0: Gymnasium and SB3 checkers, determinism, pickling, registration, action validation,
the meaning of every info key, reset options, episode end, rendering, the preview."""

from __future__ import annotations

import pickle
import subprocess
import sys
import warnings
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import cspr_gym  # noqa: F401  (registers CSPR-v0)
from cspr_gym import physics
from cspr_gym.envs import CSPREnv
from cspr_gym.params import RobotParams, Workspace
from cspr_gym.references import Hold, make_reference

NORMALIZE_HINT = "we recommend using a symmetric and normalized"
SB3_NORMALIZE_HINT = "We recommend you to use a symmetric and normalized Box action space"
WRAPPED_HINT = "is different from the unwrapped version"


def _checker_warnings(check: Any, env: gym.Env[Any, Any]) -> list[str]:
    """Run an env checker and return the messages of every warning it raised."""
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        check(env)
    return [str(w.message) for w in record]


def _rescaled(env: gym.Env[Any, Any]) -> gym.Env[Any, Any]:
    return gym.wrappers.RescaleAction(env, min_action=np.full(3, -1, np.float32), max_action=np.full(3, 1, np.float32))


def _true_state(env: gym.Env[Any, Any]) -> np.ndarray:
    """The simulated robot's 12-state (tests only: a controller never reads it)."""
    return np.array(env.unwrapped.state)  # type: ignore[attr-defined]


def _rollout(env: gym.Env[Any, Any], actions: np.ndarray) -> list[tuple[Any, ...]]:
    out = []
    for a in actions:
        obs, reward, terminated, truncated, info = env.step(a)
        out.append((obs, reward, terminated, truncated, info))
        if terminated or truncated:
            break
    return out


def _assert_same(a: list[tuple[Any, ...]], b: list[tuple[Any, ...]]) -> None:
    assert len(a) == len(b)
    for (oa, ra, ta, ua, ia), (ob, rb, tb, ub, ib) in zip(a, b, strict=True):
        np.testing.assert_array_equal(oa, ob)
        assert (ra, ta, ua) == (rb, tb, ub)
        assert ia.keys() == ib.keys()
        for key in ia:
            if isinstance(ia[key], np.ndarray):
                np.testing.assert_array_equal(ia[key], ib[key])
            else:
                assert ia[key] == ib[key], key


def _wobbly_torques(env: CSPREnv, n: int, seed: int, scale: float = 0.3) -> np.ndarray:
    """Holding torques plus seeded noise (N·m), float32 like a policy's actions."""
    ref = env.reference
    assert ref is not None
    hold = physics.holding_torques(ref.initial_position, env.params)
    rng = np.random.default_rng(seed)
    return (hold + scale * rng.standard_normal((n, 3))).astype(np.float32)


# --- checkers -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs", [{}, {"reference": "random", "preview_steps": 3, "preview_stride": 2}, {"frame_skip": 4}]
)
def test_gymnasium_check_env_only_recommends_normalized_actions(kwargs: dict[str, Any]) -> None:
    messages = _checker_warnings(gym_check_env, gym.make("CSPR-v0", **kwargs).unwrapped)
    # actions are motor torques in N·m by design: the normalization hint is the only warning
    assert len(messages) == 1, messages
    assert NORMALIZE_HINT in messages[0]


def test_sb3_check_env_only_recommends_normalized_actions() -> None:
    messages = _checker_warnings(sb3_check_env, CSPREnv())
    assert len(messages) == 1, messages
    assert SB3_NORMALIZE_HINT in messages[0]


def test_checkers_pass_without_warnings_on_rescaled_actions() -> None:
    assert _checker_warnings(sb3_check_env, _rescaled(gym.make("CSPR-v0"))) == []
    # Gymnasium's checker warns about any wrapper as such, and about nothing else.
    messages = _checker_warnings(gym_check_env, _rescaled(gym.make("CSPR-v0")))
    assert len(messages) == 1 and WRAPPED_HINT in messages[0], messages


# --- registration -------------------------------------------------------------------------


def test_make_without_prior_import_in_a_fresh_interpreter() -> None:
    code = (
        "import sys, gymnasium as gym, numpy as np\n"
        "assert 'cspr_gym' not in sys.modules\n"
        "env = gym.make('cspr_gym:CSPR-v0', reference='line')\n"
        "obs, info = env.reset(seed=0)\n"
        "obs, r, term, trunc, info = env.step(np.zeros(3, np.float32))\n"
        "print(type(env.unwrapped).__name__, env.unwrapped.reference.name, obs.shape)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.split() == ["CSPREnv", "line", "(21,)"]


def test_registered_spec() -> None:
    spec = gym.spec("CSPR-v0")
    assert spec.entry_point == "cspr_gym.envs:CSPREnv"
    env = gym.make("CSPR-v0")
    assert isinstance(env.unwrapped, CSPREnv)


# --- determinism and pickling -------------------------------------------------------------


@pytest.mark.parametrize("reference", ["circle", "random"])
def test_same_seed_same_trajectory(reference: str) -> None:
    runs = []
    for _ in range(2):
        env = CSPREnv(reference=reference)
        env.reset(seed=11)
        first = _rollout(env, _wobbly_torques(env, 200, seed=1))
        _, info = env.reset()  # unseeded follow-up reset continues the seeded stream
        runs.append((first, info["reference_name"], _rollout(env, _wobbly_torques(env, 50, seed=2))))
    _assert_same(runs[0][0], runs[1][0])
    assert runs[0][1] == runs[1][1]
    _assert_same(runs[0][2], runs[1][2])


def test_random_reference_depends_on_the_seed() -> None:
    env = CSPREnv(reference="random")
    names = {env.reset(seed=s)[1]["reference_name"] for s in range(5)}
    assert len(names) == 5 and all(n.startswith("random-") for n in names)
    assert env.reset(seed=3)[1]["reference_name"] == env.reset(seed=3)[1]["reference_name"]


@pytest.mark.parametrize("reference", ["lemniscate", "random"])
def test_pickle_round_trip_mid_episode(reference: str) -> None:
    env = CSPREnv(reference=reference, preview_steps=2)
    env.reset(seed=5)
    _rollout(env, _wobbly_torques(env, 150, seed=3))
    clone = pickle.loads(pickle.dumps(env))
    actions = _wobbly_torques(env, 200, seed=4)
    _assert_same(_rollout(env, actions), _rollout(clone, actions))
    # the random stream travelled too: the next episodes agree
    assert env.reset()[1]["reference_name"] == clone.reset()[1]["reference_name"]


# --- actions ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("action", "message"),
    [
        (np.array([np.nan, 0.0, 0.0]), r"^action must be finite motor torques \(N·m\), got \[?\[nan, 0\.0, 0\.0\]"),
        (np.array([0.0, np.inf, 0.0]), r"^action must be finite motor torques \(N·m\), got \[?\[0\.0, inf, 0\.0\]"),
        (np.array([0.0, 0.0, -np.inf], np.float32), r"^action must be finite motor torques"),
        (np.zeros(2), r"^action must be motor torques of shape \(3,\) \(N·m\), got shape \(2,\)"),
        (np.zeros(4), r"^action must be motor torques of shape \(3,\) \(N·m\), got shape \(4,\)"),
        (np.zeros((3, 1)), r"^action must be motor torques of shape \(3,\) \(N·m\), got shape \(3, 1\)"),
        (np.zeros((2, 3)), r"^action must be motor torques of shape \(3,\) \(N·m\), got shape \(2, 3\)"),
        (np.zeros((1, 3)), r"^action must be motor torques of shape \(3,\) \(N·m\), got shape \(1, 3\)"),
        (np.float32(1.0), r"^action must be motor torques of shape \(3,\) \(N·m\), got shape \(\)"),
    ],
)
def test_bad_actions_raise(action: np.ndarray, message: str) -> None:
    env = CSPREnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match=message):
        env.step(action)


def test_step_before_reset_raises() -> None:
    with pytest.raises(RuntimeError, match=r"call reset\(\) before step\(\)"):
        CSPREnv().step(np.zeros(3, np.float32))


def test_torques_beyond_the_limit_are_saturated_and_flagged() -> None:
    env = CSPREnv(reference="hold")
    limit = env.params.motor_torque_limit
    assert limit == pytest.approx(8.0)
    np.testing.assert_array_equal(env.action_space.high, np.full(3, limit, np.float32))
    np.testing.assert_array_equal(env.action_space.low, np.full(3, -limit, np.float32))
    env.reset(seed=0)
    before = _true_state(env)
    _, _, _, _, info = env.step(np.array([20.0, -50.0, limit]))
    np.testing.assert_array_equal(info["applied_torque"], [limit, -limit, limit])
    np.testing.assert_array_equal(info["torque_saturated"], [True, True, False])
    expected, tensions, _ = physics.step(before, info["applied_torque"], env.params)
    np.testing.assert_array_equal(_true_state(env), expected)
    np.testing.assert_array_equal(info["tensions"], tensions)
    _, _, _, _, info = env.step(np.zeros(3, np.float32))
    assert not info["torque_saturated"].any()


# --- info ---------------------------------------------------------------------------------


def test_info_keys_and_their_meaning() -> None:
    env = CSPREnv(reference="circle")
    _, info = env.reset(seed=0)
    p = env.params
    ref = env.reference
    assert ref is not None
    np.testing.assert_allclose(info["tensions"], physics.static_tensions(ref.initial_position, p))
    assert (info["tension_min"], info["tension_max"], info["time"]) == (5.0, 200.0, 0.0)
    dt = env.dt
    t = np.arange(round(ref.duration / dt)) * dt
    feedforward = physics.feedforward_torques(*ref.sample(t), p)
    rng = np.random.default_rng(7)
    actions = feedforward + 0.6 * rng.standard_normal(feedforward.shape)  # strays, violates bounds
    w = env.config.reward_weights
    previous = physics.holding_torques(ref.initial_position, p)
    seen_violation = seen_clean = False
    for k, a in enumerate(actions[:1500]):
        state = _true_state(env)
        _, reward, terminated, truncated, info = env.step(a)
        assert not terminated
        tens, viol = info["tensions"], info["tension_violation"]
        assert tens.shape == viol.shape == info["slack"].shape == (3,)
        assert info["slack"].dtype == bool
        np.testing.assert_allclose(viol, np.maximum(5.0 - tens, 0.0) + np.maximum(tens - 200.0, 0.0), atol=1e-12)
        assert viol.min() >= 0.0
        assert (info["cost"] > 0.0) == bool(viol.max() > 0.0)
        assert info["cost"] == pytest.approx(viol.sum())
        seen_violation |= info["cost"] > 0.0
        seen_clean |= info["cost"] == 0.0
        assert info["time"] == pytest.approx((k + 1) * dt, abs=1e-12)
        np.testing.assert_allclose(info["reference_position"], ref.sample(info["time"])[0], atol=1e-15)
        now = _true_state(env)
        assert info["tracking_error"] == pytest.approx(np.linalg.norm(now[:3] - info["reference_position"]), abs=1e-15)
        # the contour error is the distance to the whole path: never above the distance to one of
        # its points (up to the polyline's 4e-8 m chord error)
        assert info["contour_error"] <= info["tracking_error"] + 4e-8
        assert info["contour_error"] == pytest.approx(ref.path.distance(now[:3])[()], abs=1e-15)
        terms = info["reward_tracking"] + info["reward_tension"] + info["reward_torque_change"]
        assert reward == pytest.approx(terms, abs=1e-12)
        assert info["reward_tracking"] == pytest.approx(-w.tracking * info["tracking_error"])
        assert info["reward_tension"] == pytest.approx(-w.tension * viol.sum())
        assert info["reward_torque_change"] == pytest.approx(-w.torque_change * np.sum((a - previous) ** 2))
        previous = info["applied_torque"]
        # the tensions are the physics' answer for the state reached under the applied torque
        expected, _, _ = physics.step(state, info["applied_torque"], p)
        np.testing.assert_array_equal(now, expected)
        if k % 50 == 0:
            # Eq. 1 with p̈ from the dynamics: m·p̈ = m·g - V·T, to 1e-9 N
            acc = physics.derivative(now, info["applied_torque"], p)[3:6]
            _, units = physics.cable_geometry(now[:3], p)
            np.testing.assert_allclose(p.mass * acc, p.mass * p.gravity_vector - units.T @ tens, atol=1e-9)
        assert truncated is False
    assert seen_violation and seen_clean


def test_tensions_in_info_satisfy_eq1_on_the_reference() -> None:
    """Feed-forward on the line: tensions in info equal the inverse dynamics of the actual motion."""
    env = CSPREnv(reference="line")
    env.reset(seed=0)
    ref = env.reference
    assert ref is not None
    t = np.arange(round(ref.duration / env.dt)) * env.dt
    torques = physics.feedforward_torques(*ref.sample(t), env.params)
    worst = 0.0
    for a in torques:
        _, _, _, truncated, info = env.step(a)
        s = _true_state(env)
        acc = physics.derivative(s, info["applied_torque"], env.params)[3:6]
        lhs = env.params.mass * acc
        _, units = physics.cable_geometry(s[:3], env.params)
        rhs = env.params.mass * env.params.gravity_vector - units.T @ info["tensions"]
        worst = max(worst, float(np.abs(lhs - rhs).max()))
    assert truncated
    assert worst < 1e-9
    # and the open-loop feed-forward tracks the line closely (exact inverse dynamics)
    assert info["tracking_error"] < 1e-4


# --- reset --------------------------------------------------------------------------------


def test_reset_options() -> None:
    env = CSPREnv(reference="circle")
    with pytest.raises(ValueError, match=r"^unknown reset option\(s\) \['speed'\]; expected only 'reference'"):
        env.reset(seed=0, options={"speed": 2})
    obs, info = env.reset(seed=0, options={"reference": "line"})
    s = env.observation_structure
    assert info["reference_name"] == "line" and env.reference is not None and env.reference.name == "line"
    np.testing.assert_allclose(obs[s["position"]], [-0.1, -0.1, -1.0], atol=1e-6)
    np.testing.assert_array_equal(obs[s["velocity"]], 0.0)
    np.testing.assert_allclose(obs[s["reference_position"]], [-0.1, -0.1, -1.0], atol=1e-7)
    custom = Hold((0.2, -0.1, -1.2), duration=0.5, name="mine")
    obs, info = env.reset(options={"reference": custom})
    assert env.reference is custom and info["reference_name"] == "mine"
    np.testing.assert_allclose(obs[s["position"]], [0.2, -0.1, -1.2], atol=1e-6)
    obs, info = env.reset(options={"reference": "random-4"})
    assert info["reference_name"] == "random-4"
    assert env.reset()[1]["reference_name"] == "circle"  # the option lasts one episode
    with pytest.raises(ValueError, match=r"^unknown reference 'square'"):
        env.reset(options={"reference": "square"})
    with pytest.raises(ValueError, match=r"^reference must be a name or a Reference, got int"):
        env.reset(options={"reference": 3})
    deep = Hold((0.0, 0.0, -2.8), workspace=Workspace(-1.0, 1.0, -1.0, 1.0, -3.0, -0.1), name="deep")
    with pytest.raises(ValueError, match=r"^reference 'deep' leaves the workspace"):
        env.reset(options={"reference": deep})


def test_reset_starts_at_rest_with_the_motors_holding() -> None:
    env = CSPREnv(reference="lemniscate")
    env.reset(seed=0)
    ref = env.reference
    assert ref is not None
    start = _true_state(env)
    np.testing.assert_array_equal(start[:3], ref.initial_position)
    np.testing.assert_array_equal(start[3:6], 0.0)
    hold = physics.holding_torques(ref.initial_position, env.params)
    for _ in range(500):  # the lemniscate rests for 1 s: float64 holding torques keep the mass still
        _, _, _, _, info = env.step(hold)
    assert np.abs(_true_state(env)[:3] - ref.initial_position).max() < 1e-9
    assert info["cost"] == 0.0 and not info["slack"].any()


# --- episode end --------------------------------------------------------------------------


@pytest.mark.parametrize(("reference", "frame_skip"), [("line", 1), ("step", 5), ("random-2", 2)])
def test_truncation_at_the_end_of_the_path(reference: str, frame_skip: int) -> None:
    env = CSPREnv(reference=reference, frame_skip=frame_skip)
    env.reset(seed=0)
    ref = env.reference
    assert ref is not None and env.dt == pytest.approx(frame_skip * 2e-3)
    expected = round(ref.duration / env.dt)
    hold = physics.holding_torques(ref.initial_position, env.params)
    steps = 0
    while True:
        _, _, terminated, truncated, info = env.step(hold)
        steps += 1
        if terminated or truncated:
            break
    assert truncated and not terminated and info["termination_reason"] is None
    assert steps == expected
    assert info["time"] == pytest.approx(expected * env.dt)


def test_termination_when_the_mass_leaves_the_workspace() -> None:
    env = CSPREnv(reference="hold")
    env.reset(seed=0)
    ws = env.params.workspace
    steps = 0
    while steps < 2000:  # full unwinding torque: the cables pay out, the mass falls
        obs, reward, terminated, truncated, info = env.step(np.full(3, -8.0, np.float32))
        steps += 1
        if terminated or truncated:
            break
    assert terminated and not truncated
    assert info["termination_reason"] == "left_workspace"
    assert info["slack"].all() and np.all(info["tensions"] == 0.0)
    assert not ws.contains(_true_state(env)[:3])
    assert np.isfinite(reward) and np.all(np.isfinite(obs))
    # free fall from z = -0.5 to below z_min = -2.5 m takes about sqrt(2·2/9.81) = 0.64 s
    assert steps * env.dt == pytest.approx(np.sqrt(2 * 2.0 / 9.81), abs=0.02)


# --- observation, preview, render ---------------------------------------------------------


def test_observation_structure_and_encoder_pose() -> None:
    env = CSPREnv(reference="circle", preview_steps=3)
    obs, _ = env.reset(seed=0)
    s = env.observation_structure
    sizes = {name: sl.stop - sl.start for name, sl in s.items()}
    assert sizes == {
        "position": 3,
        "velocity": 3,
        "motor_angles": 3,
        "motor_speeds": 3,
        "reference_position": 3,
        "reference_velocity": 3,
        "reference_acceleration": 3,
        "preview": 9,
    }
    assert sorted(i for sl in s.values() for i in range(sl.start, sl.stop)) == list(range(obs.shape[0]))
    assert obs.dtype == np.float32 and env.observation_space.contains(obs)
    for a in _wobbly_torques(env, 700, seed=9, scale=0.1):
        obs, *_ = env.step(a)
        assert env.observation_space.contains(obs)
    state = _true_state(env)
    ref_p, ref_v, ref_a = env.reference.sample(700 * env.dt)  # type: ignore[union-attr]
    np.testing.assert_allclose(obs[s["position"]], state[:3], atol=1e-6)
    np.testing.assert_allclose(obs[s["velocity"]], state[3:6], atol=1e-5)
    np.testing.assert_allclose(obs[s["motor_angles"]], state[6:9], rtol=1e-6)
    np.testing.assert_allclose(obs[s["motor_speeds"]], state[9:12], rtol=1e-6)
    np.testing.assert_allclose(obs[s["reference_position"]], ref_p, atol=1e-6)
    np.testing.assert_allclose(obs[s["reference_velocity"]], ref_v, atol=1e-6)
    np.testing.assert_allclose(obs[s["reference_acceleration"]], ref_a, atol=1e-5)


def test_preview_is_the_future_reference() -> None:
    stride, n = 3, 4
    env = CSPREnv(reference="circle", preview_steps=n, preview_stride=stride, frame_skip=2)
    obs, _ = env.reset(seed=0)
    ref = env.reference
    assert ref is not None
    sl = env.observation_structure["preview"]
    total = round(ref.duration / env.dt)
    hold = physics.holding_torques(ref.initial_position, env.params)
    k = 0
    while True:
        future = (k + stride * np.arange(1, n + 1)) * env.dt
        expected = ref.sample(np.minimum(future, total * env.dt))[0]
        np.testing.assert_allclose(obs[sl].reshape(n, 3), expected, atol=1e-7)
        obs, _, terminated, truncated, _ = env.step(hold)
        k += 1
        if terminated or truncated:
            break
    assert k == total


def test_render_rgb_array() -> None:
    env = CSPREnv(reference="circle", render_mode="rgb_array")
    env.reset(seed=0)
    for _ in range(5):
        env.step(np.zeros(3, np.float32))
    frame = env.render()
    assert frame is not None
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.shape[0] > 50 and frame.shape[1] > 50
    assert frame.dtype == np.uint8
    assert frame.std() > 1.0  # something was drawn
    clone = pickle.loads(pickle.dumps(env))  # the figure is dropped and rebuilt
    frame2 = clone.render()
    assert frame2 is not None and frame2.shape == frame.shape
    env.close()
    clone.close()


def test_render_without_mode_warns() -> None:
    env = CSPREnv()
    env.reset(seed=0)
    with pytest.warns(UserWarning, match="render_mode"):
        assert env.render() is None
    with pytest.raises(ValueError, match=r"^render_mode must be one of \['human', 'rgb_array'\] or None"):
        CSPREnv(render_mode="ascii")


def test_reference_outside_the_robot_workspace_raises_at_construction() -> None:
    low = RobotParams(home_position=(0.0, 0.0, -1.0), workspace_z_max=-0.6)
    with pytest.raises(ValueError, match=r"reference 'circle' leaves the workspace"):
        CSPREnv(reference="circle", params=low)
    with pytest.raises(ValueError, match=r"reference 'step' leaves the workspace"):
        make_reference("step", low)
    assert CSPREnv(reference=Hold((0.0, 0.0, -1.0)), params=low).default_reference is not None


def test_observation_outside_the_box_is_clipped_and_flagged() -> None:
    # Large unwinding torques slacken the cables; the encoders' forward kinematics then gives
    # poses and speeds beyond the Box: the observation is clipped into it and the step flagged.
    env = gym.make("CSPR-v0", reference="hold")
    obs, _ = env.reset(seed=0)
    flagged = False
    rng = np.random.default_rng(0)
    for _ in range(200):
        obs, _, terminated, truncated, info = env.step(rng.uniform(-8, 8, 3).astype(np.float32))
        assert env.observation_space.contains(obs)
        assert isinstance(info["observation_clipped"], bool)
        flagged |= info["observation_clipped"]
        if terminated or truncated:
            break
    assert flagged
    env.reset(seed=0)
    from cspr_gym.physics import holding_torques

    hold = holding_torques(env.unwrapped.reference.initial_position, env.unwrapped.params)
    _, _, _, _, info = env.step(hold.astype(np.float32))
    assert info["observation_clipped"] is False


def test_reward_is_the_sum_of_its_terms_and_minus_1000_for_a_non_finite_state() -> None:
    from cspr_gym.envs.kernels import NON_FINITE_REWARD, reward

    weights = np.array([10.0, 0.01, 1.0])
    r, tracking, tension, torque_change = reward(0.02, 3.0, 0.5, True, weights)
    assert (tracking, tension, torque_change) == (-10.0 * 0.02, -0.01 * 3.0, -1.0 * 0.5)
    assert r == tracking + tension + torque_change
    assert reward(np.nan, 0.0, 0.0, False, weights)[0] == NON_FINITE_REWARD == -1000.0
    assert "r = -1000" in (CSPREnv.__doc__ or "")  # the env's Rewards section says so
    env = CSPREnv("circle")
    env.reset(seed=0)
    _, r_env, _, _, info = env.step(np.zeros(3, dtype=np.float32))
    assert r_env == info["reward_tracking"] + info["reward_tension"] + info["reward_torque_change"]


# --- the one-call step --------------------------------------------------------------------


def test_the_one_call_step_gives_what_the_general_step_gives() -> None:
    # the single env's step without hooks (Simulation.step_one, numba's compiled entry after the
    # first call of each action dtype) against Simulation.step + observe + StepResult.returns on
    # the same actions: the same observation, reward, flags and info, key order included
    from cspr_gym.envs.layout import INFO_NAMES

    fast, general = CSPREnv("lemniscate", preview_steps=2), CSPREnv("lemniscate", preview_steps=2)
    general._sim.one_call = False  # white box: take the general path
    fast.reset(seed=1)
    general.reset(seed=1)
    actions = _wobbly_torques(fast, 300, seed=2, scale=1.5)
    mixed = [a if k % 3 else a.astype(np.float64) for k, a in enumerate(actions)]  # both dtypes' entries
    mixed[5] = list(map(float, actions[5]))  # and a list
    a, b = _rollout(fast, mixed), _rollout(general, mixed)
    _assert_same(a, b)
    assert all(list(info) == list(INFO_NAMES) for *_, info in a)
    assert any(info["slack"].any() for *_, info in a) and any(info["cost"] > 0 for *_, info in a)
    # infos are kept: a later step never overwrites an earlier one's arrays
    first = a[0][4]
    assert not np.shares_memory(first["position"], a[1][4]["position"])
    # the compiled entry checks the actions as the dispatch does, and nothing moves
    state = fast.state
    with pytest.raises(ValueError, match=r"^action must be finite motor torques \(N·m\), got \[\[nan, 0\.0, 0\.0\]\]"):
        fast.step(np.array([np.nan, 0.0, 0.0], np.float32))
    np.testing.assert_array_equal(fast.state, state)


def test_robot_arrays_are_views_of_the_packed_buffers_also_after_pickling() -> None:
    env = CSPREnv()
    env.reset(seed=0)
    env.step(np.zeros(3, np.float32))
    clone = pickle.loads(pickle.dumps(env))
    for sim in (env._sim, clone._sim):
        for name in ("state", "torque", "tensions", "param_table", "force"):
            assert np.shares_memory(getattr(sim, name), sim._floats), name
        assert np.shares_memory(sim.step_index, sim._ints)
        assert sim._fused_args[0] is sim._floats
    np.testing.assert_array_equal(env.state, clone.state)
    _assert_same(_rollout(env, np.zeros((20, 3), np.float32)), _rollout(clone, np.zeros((20, 3), np.float32)))


def test_step_reuses_only_arrays_the_caller_dropped() -> None:
    # the single env's step writes into a kept set of arrays only when nothing refers to them any
    # more: an observation, an info or a view of it that the caller holds is never written again
    env = gym.make("CSPR-v0")
    env.reset(seed=4)
    env.action_space.seed(4)
    held_obs, _, _, _, held_info = env.step(env.action_space.sample())
    _, _, _, _, info = env.step(env.action_space.sample())
    held_view = info["tensions"]
    del info
    expected = (held_obs.copy(), held_info["position"].copy(), held_info["slack"].copy(), held_view.copy())
    spares = env.unwrapped._sim._spares
    reused = 0
    for _ in range(40):
        obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
        reused += any(obs is arrays[2] for arrays in spares)
        if terminated or truncated:
            env.reset()
    np.testing.assert_array_equal(held_obs, expected[0])
    np.testing.assert_array_equal(held_info["position"], expected[1])
    np.testing.assert_array_equal(held_info["slack"], expected[2])
    np.testing.assert_array_equal(held_view, expected[3])
    assert not np.array_equal(obs, expected[0]) and reused >= 15  # every other step: the last obs is still bound
