"""Gymnasium environments of the cable-suspended robot."""

from cspr_gym.config import RewardWeights, SimulationConfig
from cspr_gym.envs.cspr_env import CSPREnv
from cspr_gym.envs.simulation import Simulation
from cspr_gym.envs.vector_env import CSPRVectorEnv

__all__ = ["CSPREnv", "CSPRVectorEnv", "RewardWeights", "Simulation", "SimulationConfig"]
