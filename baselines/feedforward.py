"""Feed-forward only: the inverse dynamics of the reference, no feedback at all.

Tensions by Eq. 1 from the reference acceleration, torques by Eq. 15 from the reference motor
speeds and accelerations. On the ideal robot it tracks the paper's paths to about a
micrometre; it is the floor every feedback controller has to beat under realistic conditions.
"""

from __future__ import annotations

from cspr_gym import physics
from cspr_gym.params import RobotParams

from .base import Controller, FloatArray


class FeedForward(Controller):
    """Inverse dynamics of the reference (nominal model), no feedback."""

    name = "feedforward"

    def __init__(self, params: RobotParams, observation_structure: dict[str, slice]) -> None:
        super().__init__(params, observation_structure)

    def control(self, obs: dict[str, FloatArray]) -> FloatArray:
        """Torques that would make the nominal robot follow the reference exactly."""
        return physics.feedforward_torques(
            obs["reference_position"], obs["reference_velocity"], obs["reference_acceleration"], self.params
        )
