"""Gymnasium environments of the cable-suspended robot."""

from cspr_gym.envs.core import RewardWeights, Simulation, SimulationConfig
from cspr_gym.envs.cspr_env import CSPREnv

__all__ = ["CSPREnv", "RewardWeights", "Simulation", "SimulationConfig"]
