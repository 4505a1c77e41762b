"""Session set-up: the compiled kernels are loaded (or compiled, on a cold numba cache) once,
before the first test, so that each test's duration measures the test and not the compiler."""

from __future__ import annotations

import numpy as np
import pytest

from cspr_gym import physics
from cspr_gym.envs import CSPREnv, CSPRVectorEnv
from cspr_gym.params import RobotParams
from cspr_gym.references import Polyline


@pytest.fixture(scope="session", autouse=True)
def compiled_kernels() -> None:
    """Run every kernel of the physics, the references and the env steps once (numba compiles
    or loads each at its first call): one step of a single env, rigid and elastic, and of a
    vector env in one thread and in two (the parallel forms)."""
    p = RobotParams()
    position = np.array([0.0, 0.0, -0.5])
    physics.step(physics.initial_state(position, p), physics.holding_torques(position, p), p)
    physics.derivative(physics.initial_state(position, p), np.zeros(3), p)
    physics.outputs(physics.initial_state(position, p), np.zeros(3), p)
    physics.forward_kinematics(np.zeros(3), p)
    physics.feedforward_torques(position, np.zeros(3), np.zeros(3), p)
    physics.inverse_kinematics(position, np.zeros(3), np.zeros(3), p)
    Polyline(np.array([[0.0, 0.0, -0.5], [0.1, 0.0, -0.5]])).distance(position)
    for params in (p, p.replace(cable_model="elastic")):
        env = CSPREnv("hold", params=params)
        env.reset(seed=0)
        env.step(np.zeros(3, dtype=np.float32))
    for threads in (1, 2):
        vector = CSPRVectorEnv(2, num_threads=threads, reference="hold")
        vector.reset(seed=0)
        vector.step(np.zeros((2, 3), dtype=np.float32))
