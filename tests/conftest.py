"""Session set-up: the compiled kernels are loaded (or compiled, on a cold numba cache) once,
before the first test, so that each test's duration measures the test and not the compiler."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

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


#: The shipped hyperparameter files (train/hyperparams/, installed as cspr_gym.train).
HYPERPARAMS = Path(__file__).resolve().parent.parent / "train" / "hyperparams"


@pytest.fixture
def small_hyperparams(tmp_path: Path) -> Callable[..., Path]:
    """``small_hyperparams(name, file=None, **changes)``: train/hyperparams/NAME with its CSPR-v0
    entries updated by ``changes`` (a tiny budget), written to ``tmp_path / (file or name)``."""

    def write(name: str, file: str | None = None, **changes: Any) -> Path:
        data = yaml.safe_load((HYPERPARAMS / name).read_text())
        data["CSPR-v0"].update(changes)
        path = tmp_path / (file or name)
        path.write_text(yaml.safe_dump(data))
        return path

    return write


@pytest.fixture
def policy_weights() -> Callable[[Path], dict[str, np.ndarray]]:
    """``policy_weights(model_zip)``: the saved PPO policy's parameters as numpy arrays, by name."""

    def load(path: Path) -> dict[str, np.ndarray]:
        from stable_baselines3 import PPO

        return {k: v.numpy() for k, v in PPO.load(path).policy.state_dict().items()}

    return load
