"""Controllers for the cable-suspended robot, all behind SB3's ``predict`` interface."""

from __future__ import annotations

from baselines.base import Controller, PolicyPredictor
from baselines.feedforward import FeedForward

__all__ = ["Controller", "FeedForward", "PolicyPredictor"]
