"""Controllers for the cable-suspended robot, all behind SB3's ``predict`` interface."""

from __future__ import annotations

from baselines.base import Controller, PolicyPredictor
from baselines.feedforward import FeedForward
from baselines.mpc import MPC
from baselines.pid import PID

__all__ = ["MPC", "PID", "Controller", "FeedForward", "PolicyPredictor"]
