"""Encoders, speed estimate, measurement delay and torque delay: each changes what it should only."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from cspr_gym import physics
from cspr_gym.config import SimulationConfig
from cspr_gym.envs import CSPREnv
from cspr_gym.envs.simulation import Simulation
from cspr_gym.references import make_reference
from cspr_gym.sensors import DelayLine, EncoderSensors, SensorConfig

MEASURED = ("position", "velocity", "motor_angles", "motor_speeds")


def _actions(n: int, seed: int = 0) -> np.ndarray:
    """Open-loop torques: the holding torques at the circle's start plus a small random walk (N·m)."""
    env = CSPREnv("circle")
    start = env.default_reference.initial_position  # type: ignore[union-attr]
    hold = physics.holding_torques(start, env.params)
    walk = np.cumsum(np.random.default_rng(seed).normal(0.0, 0.01, (n, 3)), axis=0)
    return (hold + walk).astype(np.float32)


def _rollout(env: CSPREnv, actions: np.ndarray, seed: int = 0) -> tuple[list[np.ndarray], list[dict]]:
    obs, info = env.reset(seed=seed)
    observations, infos = [obs], [info]
    for a in actions:
        obs, _, terminated, _truncated, info = env.step(a)
        observations.append(obs)
        infos.append(info)
        assert not terminated
    return observations, infos


def _blocks(env: CSPREnv, obs: np.ndarray, names: tuple[str, ...]) -> np.ndarray:
    s = env.observation_structure
    return np.concatenate([obs[s[n]] for n in names])


def test_ideal_sensors_by_default() -> None:
    assert SensorConfig().ideal
    assert CSPREnv().encoder_angles is None


def test_quantized_angles_are_whole_counts_and_position_is_their_forward_kinematics() -> None:
    counts = 2**12
    q = 2 * math.pi / counts
    actions = _actions(150)
    env = CSPREnv("circle", sensors=SensorConfig(encoder_counts=counts))
    plain = CSPREnv("circle")
    obs_q, info_q = _rollout(env, actions)
    obs_p, info_p = _rollout(plain, actions)
    s = env.observation_structure
    readings = env.encoder_angles
    k = readings / q
    assert np.all(np.abs(k - np.round(k)) < 1e-9)
    # The float32 observation holds those readings; its position is their forward kinematics.
    np.testing.assert_allclose(obs_q[-1][s["motor_angles"]], readings, rtol=0, atol=1e-6)
    fk = physics.forward_kinematics(readings, env.nominal_params)
    np.testing.assert_allclose(obs_q[-1][s["position"]], fk, rtol=0, atol=1e-6)
    for o in obs_q[1:]:
        kk = o[s["motor_angles"]].astype(np.float64) / q
        assert np.all(np.abs(kk - np.round(kk)) < 1e-2)  # float32 rounding of the whole counts
    # The reading is within half a count of the truth, and it is not the truth.
    true = info_q[-1]["motor_angles"]
    assert np.all(np.abs(readings - true) <= q / 2 + 1e-12)
    assert not np.array_equal(obs_q[-1][s["motor_angles"]], obs_p[-1][s["motor_angles"]])
    # Nothing else changes: the physics, the speeds (still exact) and the reference blocks.
    for a, b in zip(info_q[1:], info_p[1:], strict=True):
        np.testing.assert_array_equal(a["position"], b["position"])
        np.testing.assert_array_equal(a["tensions"], b["tensions"])
    np.testing.assert_array_equal(obs_q[-1][s["motor_speeds"]], obs_p[-1][s["motor_speeds"]])
    ref = ("reference_position", "reference_velocity", "reference_acceleration")
    np.testing.assert_array_equal(_blocks(env, obs_q[-1], ref), _blocks(plain, obs_p[-1], ref))


@pytest.mark.parametrize("cutoff", [math.inf, 100.0])
def test_speed_is_filtered_finite_difference_of_the_readings(cutoff: float) -> None:
    dt = 2e-3
    config = SensorConfig(encoder_counts=2**14, speed_filter_cutoff=cutoff)
    sim = Simulation(SimulationConfig(sensors=config), 1)
    sim.reset_robot(0, make_reference("circle"))
    sensors = sim.sensors
    assert sensors is not None
    alpha = 1.0 - math.exp(-2 * math.pi * cutoff * dt)
    previous = sensors.angles[0].copy()
    estimate = np.zeros(3)
    actions = _actions(200).astype(np.float64)
    for a in actions:
        sim.step(a[None])
        reading = sensors.angles[0]
        estimate = estimate + alpha * ((reading - previous) / dt - estimate)
        previous = reading.copy()
        np.testing.assert_allclose(sensors.speeds[0], estimate, rtol=1e-12, atol=1e-12)
    if math.isinf(cutoff):
        assert alpha == 1.0
    # The estimate follows the true speed to within a few counts per period.
    assert np.all(np.abs(sensors.speeds[0] - sim.state[0, physics.S_SPEED]) < 20 * config.count_size / dt)  # type: ignore[operator]


@pytest.mark.parametrize(("delay", "frame_skip"), [(1, 1), (3, 1), (2, 2)])
def test_delayed_observation_equals_the_undelayed_one_delay_periods_earlier(delay: int, frame_skip: int) -> None:
    actions = _actions(60)
    sensors = SensorConfig(encoder_counts=2**16, speed_filter_cutoff=100.0)
    late = CSPREnv("circle", frame_skip=frame_skip, sensors=dataclasses.replace(sensors, delay=delay))
    now = CSPREnv("circle", frame_skip=frame_skip, sensors=sensors)
    obs_late, info_late = _rollout(late, actions)
    obs_now, info_now = _rollout(now, actions)
    lag = delay // frame_skip  # agent steps (the delay is counted in control periods)
    for t in range(len(actions) + 1):
        expected = obs_now[max(t - lag, 0)]
        np.testing.assert_array_equal(_blocks(late, obs_late[t], MEASURED), _blocks(now, expected, MEASURED))
        # The reference is known, not measured: never delayed. The physics is the same.
        np.testing.assert_array_equal(
            obs_late[t][late.observation_structure["reference_position"]],
            obs_now[t][now.observation_structure["reference_position"]],
        )
        np.testing.assert_array_equal(info_late[t]["tensions"], info_now[t]["tensions"])


def test_noise_is_seeded_has_the_stated_size_and_leaves_the_physics_alone() -> None:
    actions = _actions(400)
    sigma = 1e-3
    cfg = SensorConfig(angle_noise_std=sigma, speed_noise_std=0.05)
    obs_a, info_a = _rollout(CSPREnv("circle", sensors=cfg), actions, seed=1)
    obs_b, _ = _rollout(CSPREnv("circle", sensors=cfg), actions, seed=1)
    obs_c, _ = _rollout(CSPREnv("circle", sensors=cfg), actions, seed=2)
    _, info_p = _rollout(CSPREnv("circle"), actions, seed=1)
    np.testing.assert_array_equal(np.array(obs_a), np.array(obs_b))
    assert not np.array_equal(np.array(obs_a), np.array(obs_c))
    s = CSPREnv().observation_structure
    angle_error = np.array(
        [o[s["motor_angles"]] - i["motor_angles"] for o, i in zip(obs_a[1:], info_a[1:], strict=True)]
    )
    speed_error = np.array(
        [o[s["motor_speeds"]] - i["motor_speeds"] for o, i in zip(obs_a[1:], info_a[1:], strict=True)]
    )
    assert abs(angle_error.std() / sigma - 1) < 0.1
    assert abs(speed_error.std() / 0.05 - 1) < 0.1
    for a, p in zip(info_a[1:], info_p[1:], strict=True):
        np.testing.assert_array_equal(a["position"], p["position"])


def test_torque_delay_shifts_the_applied_torque() -> None:
    k = 2
    actions = _actions(40)
    delayed = CSPREnv("circle", torque_delay=k)
    _, info_d = _rollout(delayed, actions)
    hold = physics.holding_torques(delayed.default_reference.initial_position, delayed.params)  # type: ignore[union-attr]
    for t in range(1, len(actions) + 1):
        expected = actions[t - 1 - k].astype(np.float64) if t - 1 >= k else hold
        np.testing.assert_array_equal(info_d[t]["applied_torque"], expected)
        np.testing.assert_array_equal(info_d[t]["commanded_torque"], actions[t - 1].astype(np.float64))
    # The delayed robot moves exactly as an undelayed one fed the shifted commands.
    shifted = np.concatenate([np.tile(hold, (k, 1)), actions[:-k].astype(np.float64)])
    sim = Simulation(SimulationConfig(), 1)
    sim.reset_robot(0, delayed.default_reference)  # type: ignore[arg-type]
    for t, a in enumerate(shifted, start=1):
        out = sim.step(a[None])
        np.testing.assert_array_equal(out["position"][0], info_d[t]["position"])


def test_delay_line_and_batched_sensors() -> None:
    line = DelayLine(2, 1, 2)
    line.fill(0, np.array([9.0]))
    line.fill(1, np.array([7.0]))
    outs = [line.push(np.array([[float(t)], [10.0 + t]]))[:, 0].tolist() for t in range(4)]
    assert outs == [[9.0, 7.0], [9.0, 7.0], [0.0, 10.0], [1.0, 11.0]]
    # Two robots in one batch read like two single robots with the same generators.
    cfg = SensorConfig(encoder_counts=2**10, angle_noise_std=1e-3, speed_filter_cutoff=50.0, delay=1)
    batch = EncoderSensors(cfg, 2, 2e-3)
    singles = [EncoderSensors(cfg, 1, 2e-3) for _ in range(2)]
    rng = np.random.default_rng(5)
    states = rng.normal(size=(30, 2, 6))
    for i in range(2):
        batch.reset_robot(i, states[0, i, :3], np.zeros(3), np.random.default_rng(i))
        singles[i].reset_robot(0, states[0, i, :3], np.zeros(3), np.random.default_rng(i))
    for s in states[1:]:
        batch.measure(s[:, :3], s[:, 3:])
        for i in range(2):
            singles[i].measure(s[i : i + 1, :3], s[i : i + 1, 3:])
            np.testing.assert_array_equal(batch.angles[i], singles[i].angles[0])
            np.testing.assert_array_equal(batch.speeds[i], singles[i].speeds[0])


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"encoder_counts": 0}, "sensors.encoder_counts must be an integer >= 1"),
        ({"encoder_counts": 1.5}, "sensors.encoder_counts must be an integer >= 1"),
        ({"encoder_counts": True}, "sensors.encoder_counts must be an integer >= 1"),
        ({"speed_filter_cutoff": 0.0}, "sensors.speed_filter_cutoff must be a frequency > 0"),
        ({"speed_filter_cutoff": float("nan")}, "sensors.speed_filter_cutoff must be a frequency > 0"),
        ({"angle_noise_std": -1e-3}, "sensors.angle_noise_std must be >= 0"),
        ({"speed_noise_std": float("inf")}, "sensors.speed_noise_std must be a finite number"),
        ({"delay": -1}, "sensors.delay must be an integer >= 0"),
    ],
)
def test_invalid_sensor_values(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        SensorConfig(**kwargs)


def test_invalid_torque_delay_and_missing_generator() -> None:
    with pytest.raises(ValueError, match="torque_delay must be an integer >= 0"):
        CSPREnv(torque_delay=-1)
    with pytest.raises(ValueError, match="sensors must be a SensorConfig"):
        SimulationConfig(sensors="exact")  # type: ignore[arg-type]
    sim = Simulation(SimulationConfig(sensors=SensorConfig(angle_noise_std=1e-4)), 1)
    with pytest.raises(ValueError, match="sensor noise needs a random generator"):
        sim.reset_robot(0, make_reference("hold"))
