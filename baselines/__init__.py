"""Controllers for the cable-suspended robot, all behind SB3's ``predict`` interface.

Installed as ``cspr_gym.baselines`` (the repository's ``baselines/`` folder).
"""

from __future__ import annotations

from .base import Controller, PolicyPredictor
from .feedforward import FeedForward
from .mpc import MPC
from .pid import PID
from .registry import CONTROLLERS, evaluate, make_controller

__all__ = ["CONTROLLERS", "MPC", "PID", "Controller", "FeedForward", "PolicyPredictor", "evaluate", "make_controller"]
