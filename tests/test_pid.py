"""Task-space PID with tension saturation: pole placement, windup, bounds, bad gains."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import cspr_gym  # noqa: F401  (registers CSPR-v0)
from cspr_gym import physics
from cspr_gym.baselines.pid import DEFAULT_BANDWIDTH, PID, pole_placement_gains, sampled_axis_loop
from cspr_gym.baselines.registry import make_controller
from cspr_gym.config import SimulationConfig
from cspr_gym.params import RobotParams
from cspr_gym.references import make_reference

PARAMS = RobotParams()
STRUCTURE = SimulationConfig().observation_structure
HOME = np.array([0.0, 0.0, -0.5])


def _observation(position: np.ndarray, velocity: np.ndarray, ref: np.ndarray) -> np.ndarray:
    obs = np.zeros(max(s.stop for s in STRUCTURE.values()))
    obs[STRUCTURE["position"]] = position
    obs[STRUCTURE["velocity"]] = velocity
    obs[STRUCTURE["reference_position"]] = ref
    return obs


def _feedback_force(ctrl: PID, position: np.ndarray) -> np.ndarray:
    """The feedback force (N) the controller asked for, recovered from its tensions by Eq. 1."""
    assert ctrl.last_desired_tensions is not None
    v = physics.structure_matrix(position, PARAMS)
    acc = PARAMS.gravity_vector - v @ ctrl.last_desired_tensions / PARAMS.mass
    return PARAMS.mass * acc


def test_pole_placement_puts_the_axis_poles_where_stated() -> None:
    w = DEFAULT_BANDWIDTH
    ctrl = PID(PARAMS, STRUCTURE)
    # Probe the controller's gains through its tensions, one axis and one term at a time.
    delta = 1e-3
    for axis in range(3):
        e = np.zeros(3)
        e[axis] = delta
        ctrl.reset()
        ctrl.predict(_observation(HOME, np.zeros(3), HOME + e))
        kp = _feedback_force(ctrl, HOME)[axis] / delta
        ki = 0.0
        ctrl.predict(_observation(HOME, np.zeros(3), HOME))  # no error now: only the integral acts
        ki = _feedback_force(ctrl, HOME)[axis] / (PARAMS.control_period * delta)
        ctrl.reset()
        ctrl.predict(_observation(HOME, -e, HOME))
        kd = _feedback_force(ctrl, HOME)[axis] / delta
        np.testing.assert_allclose([kp, ki, kd], pole_placement_gains(PARAMS.mass, w), rtol=1e-6)
        # Continuous loop m·s³ + K_d·s² + K_p·s + K_i: a triple pole at -ω_n.
        poles = np.roots([PARAMS.mass, kd, kp, ki])
        np.testing.assert_allclose(poles, -w, rtol=1e-3)
        # The sampled loop (exact ZOH, 2 ms) is stable and near e^{-ω_n·T_s}: a triple root splits
        # like (ω_n·T_s)^(1/3) under the sampling's perturbation, so compare the symmetric
        # functions of the poles, sum (-3ω_n) and product (-ω_n³), which move like ω_n·T_s.
        z = np.linalg.eigvals(sampled_axis_loop(PARAMS.mass, PARAMS.control_period, kp, ki, kd))
        s = np.log(z.astype(complex)) / PARAMS.control_period
        assert np.all(np.abs(z) < 1.0) and np.all(s.real < 0.0)
        np.testing.assert_allclose(np.sum(s).real, -3.0 * w, rtol=0.05)
        np.testing.assert_allclose(np.prod(s).real, -(w**3), rtol=0.05)


def _step_episode(ctrl: PID) -> dict[str, np.ndarray]:
    env = gym.make("CSPR-v0", reference="step")
    obs, _ = env.reset(seed=0)
    ctrl.reset()
    rec: dict[str, list[np.ndarray]] = {"z": [], "integral": [], "tensions": [], "desired": []}
    done = False
    while not done:
        action, _ = ctrl.predict(obs)
        rec["integral"].append(ctrl.integral.copy())
        rec["tensions"].append(ctrl.last_tensions.copy())  # type: ignore[union-attr]
        rec["desired"].append(ctrl.last_desired_tensions.copy())  # type: ignore[union-attr]
        obs, _, terminated, truncated, _ = env.step(action)
        assert not terminated
        rec["z"].append(np.array(obs[2], dtype=float))
        done = terminated or truncated
    return {k: np.asarray(v) for k, v in rec.items()}


def _overshoot(z: np.ndarray) -> float:
    ref = make_reference("step")
    assert ref.step_from is not None and ref.step_to is not None
    s = (z - ref.step_from[2]) / (ref.step_to[2] - ref.step_from[2])
    return float(100.0 * (s.max() - 1.0))


def test_windup_on_the_step() -> None:
    plain = _step_episode(make_controller("pid", PARAMS, STRUCTURE))
    guarded = _step_episode(make_controller("pid-antiwindup", PARAMS, STRUCTURE))
    for rec in (plain, guarded):
        # Saturation after the fact: the commanded tensions are within the bounds, the desired
        # ones are not (the step asks for negative tensions).
        assert rec["tensions"].min() >= PARAMS.tension_min and rec["tensions"].max() <= PARAMS.tension_max
        assert rec["desired"].min() < PARAMS.tension_min
    # While the tensions are clipped on the way down, the plain integral keeps growing.
    target = make_reference("step").step_to[2]  # type: ignore[index]
    descending = np.any(plain["desired"] < PARAMS.tension_min, axis=1) & (plain["z"] > target)
    first = int(np.argmin(descending))  # end of the first saturated stretch above the target
    assert first > 50
    xi_plain, xi_guarded = -plain["integral"][:first, 2], -guarded["integral"][:first, 2]
    assert np.all(np.diff(xi_plain) > 0.0)
    assert xi_plain[-1] > 3.0 * abs(xi_guarded).max()
    over_plain, over_guarded = _overshoot(plain["z"]), _overshoot(guarded["z"])
    print(f"PID step overshoot: plain {over_plain:.1f} %, anti-windup {over_guarded:.1f} % (MPC paper 1.95 %)")
    assert over_plain > over_guarded + 10.0
    assert over_guarded < 10.0


@pytest.mark.parametrize("feedforward", [True, False])
def test_circle_closed_loop(feedforward: bool) -> None:
    ctrl = PID(PARAMS, STRUCTURE, anti_windup=True, acceleration_feedforward=feedforward)
    env = gym.make("CSPR-v0", reference="circle")
    obs, _ = env.reset(seed=0)
    contour, tensions, done = [], [], False
    while not done:
        action, _ = ctrl.predict(obs)
        tensions.append(ctrl.last_tensions)
        obs, _, terminated, truncated, info = env.step(action)
        contour.append(info["contour_error"])
        done = terminated or truncated
    assert not terminated
    c = np.asarray(contour)
    rms = float(np.sqrt(np.mean(c**2)))
    print(f"PID circle (feed-forward {feedforward}): contour max {c.max() * 1e3:.3f} mm, RMS {rms * 1e3:.3f} mm")
    assert rms < (1e-4 if feedforward else 5e-3)
    assert np.min(tensions) >= PARAMS.tension_min


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"proportional_gain": -1.0}, "proportional_gain must be finite and >= 0"),
        ({"integral_gain": float("nan")}, "integral_gain must be finite"),
        ({"derivative_gain": [1.0, 2.0]}, "derivative_gain must be a number or one per axis"),
        ({"derivative_gain": 0.0}, "unstable loop"),
        ({"proportional_gain": 1.0, "integral_gain": 10.0, "derivative_gain": 1.0}, "unstable loop"),
        ({"bandwidth": 0.0}, "bandwidth must be a finite number > 0"),
        ({"bandwidth": 1500.0}, "too high for the 0.002 s control period"),
        ({"tracking_time": -0.1}, "tracking_time must be a finite number > 0"),
        ({"anti_windup": 1}, "must be True or False"),
    ],
)
def test_bad_gains_raise(kwargs: dict[str, object], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        PID(PARAMS, STRUCTURE, **kwargs)  # type: ignore[arg-type]


def test_registry_names_and_defaults() -> None:
    plain = make_controller("pid", PARAMS, STRUCTURE)
    guarded = make_controller("pid-antiwindup", PARAMS, STRUCTURE)
    assert isinstance(plain, PID) and not plain.anti_windup and plain.name == "pid"
    assert isinstance(guarded, PID) and guarded.anti_windup and guarded.name == "pid-antiwindup"
    w = DEFAULT_BANDWIDTH
    np.testing.assert_allclose(guarded.tracking_time, np.sqrt(3.0) / w)  # sqrt(T_i·T_d) for the triple pole
    # At rest on the reference the PID holds the mass: static tensions, holding torques.
    action, _ = plain.predict(_observation(HOME, np.zeros(3), HOME))
    np.testing.assert_allclose(action, physics.holding_torques(HOME, PARAMS), rtol=1e-6)
