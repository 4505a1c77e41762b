"""Bounds in the learning problem: a residual on a bounded PD law, and a cost on the plant's bounds.

The agent of ``rl-bounded`` acts through two pieces, both plain transforms of the observation
so that :class:`cspr_gym.baselines.rl.RLController` applies them outside an env too:

* :class:`BoundedFeedback` (wrapper :class:`BoundedResidualFeedback`): the agent's action in
  [-1, 1]³ times ``limit`` (N) is a force added to a task-space PD law with the reference
  acceleration as feed-forward, ``F = m·p̈_ref + K_p·e + K_d·ė + limit·a``. The tensions that
  give F at the *measured* pose solve Eq. 1 (``V(p)·T = m·g - F``); they are then projected
  onto the box [T_min + margin_low, T_max - margin_high], the Euclidean projection onto the
  feasible tensions (the box is separable, so it is the element-wise clip), and turned into
  torques by Eq. 15 with the reference's motor motion. The commanded tensions never leave the
  bounds, whatever the agent does, and the margin leaves room for the difference between the
  commanded and the plant tensions (friction, payload, the drums' actual acceleration). With a
  zero action the agent is this bounded PD law: training starts from a controller that already
  tracks, and learns what it misses (the unknown payload, friction, the bounds' effect).
* :class:`LogTrackingReward`: the tracking term of the reward on a log scale (training only).
* :class:`PlantBoundsCost`: a cost on the *plant* tensions in the reward,
  ``-w·cost - w_slack·[any cable slack]``, with the env's ``info["cost"]`` (the worst violation
  of [T_min, T_max] by the simulated tensions over the agent step, N). The projection bounds
  what is commanded; only this cost tells the agent what the plant did.

Why these (docs/rl.md has the measured comparison): the projection is a guarantee on the
command at no cost to learning (the agent cannot even try an infeasible command), and it makes
the bounds part of the action space rather than something to be learned from penalties; the
plant cost is a fixed weight rather than a Lagrange multiplier, because a multiplier's own
dynamics need a cost budget and their own tuning, which a 45-minute training budget leaves no
room to find.
"""

from __future__ import annotations

import math
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from cspr_gym import physics
from cspr_gym.params import RobotParams, check_non_negative, check_positive
from cspr_gym.wrappers import FloatArray, Residual, ResidualFeedForward, _nominal_of, _structure_of

#: How :class:`BoundedFeedback` keeps the commanded tensions feasible: clip each cable's tension
#: (the Euclidean projection onto the box) or scale the feedback force down until they are feasible
#: (keeps the force's direction).
PROJECTIONS = ("clip", "scale")
#: The motor motion of Eq. 15: the reference's (inverse kinematics of p_ref, v_ref, p̈_ref, as the
#: PID and the MPC do), or the one the command gives (of the measured p, v and the acceleration the
#: projected tensions produce).
MOTOR_MOTIONS = ("reference", "measured")


class BoundedFeedback(Residual):
    """Action in [-1, 1]³ → motor torques (N·m): bounded PD law plus the agent's force (see the module).

    Arguments: the nominal robot, the env's ``observation_structure``, ``limit`` (N, the force of
    a full action), ``bandwidth`` ω (rad/s) of the PD law, ``K_p = 3mω²``, ``K_d = 3mω`` (the
    PID's pole-placement gains without the integral, which the agent supplies from its observed
    integral of the error), the tension margins (N) of the projection, ``projection`` (one of
    :data:`PROJECTIONS`), ``motor_motion`` (one of :data:`MOTOR_MOTIONS`) and ``error_limit`` (m),
    the longest position error the PD law acts on.
    """

    def __init__(
        self,
        params: RobotParams,
        observation_structure: dict[str, slice],
        limit: float = 20.0,
        bandwidth: float = 10.0,
        margin_low: float = 1.0,
        margin_high: float = 5.0,
        projection: str = "clip",
        motor_motion: str = "reference",
        error_limit: float = 0.2,
    ) -> None:
        super().__init__(params, observation_structure, mode="force", limit=limit, bound_tensions=True)
        self.error_limit = check_positive("error_limit", error_limit, "m")
        w = check_positive("bandwidth", bandwidth, "rad/s")
        self.kp, self.kd = 3.0 * params.mass * w**2, 3.0 * params.mass * w
        self.tension_low = params.tension_min + check_non_negative("margin_low", margin_low, "N")
        self.tension_high = params.tension_max - check_non_negative("margin_high", margin_high, "N")
        if self.tension_low >= self.tension_high:
            raise ValueError(f"the margins leave no tensions: [{self.tension_low}, {self.tension_high}] N is empty")
        if projection not in PROJECTIONS:
            raise ValueError(f"projection must be one of {PROJECTIONS}, got {projection!r}")
        if motor_motion not in MOTOR_MOTIONS:
            raise ValueError(f"motor_motion must be one of {MOTOR_MOTIONS}, got {motor_motion!r}")
        self.projection = projection
        self.motor_motion = motor_motion

    def _project(self, feedforward: FloatArray, extra: FloatArray) -> FloatArray:
        """Feasible tensions (N) from the feed-forward ones and the feedback's extra ones."""
        lo, hi = self.tension_low, self.tension_high
        if self.projection == "clip":
            return np.clip(feedforward + extra, lo, hi)
        start = np.clip(feedforward, lo, hi)  # a reference that needs infeasible tensions: clipped
        with np.errstate(divide="ignore", invalid="ignore"):
            room = np.where(extra > 0.0, (hi - start) / extra, np.where(extra < 0.0, (lo - start) / extra, np.inf))
        scale = np.clip(np.min(room, axis=-1, keepdims=True), 0.0, 1.0)
        return np.clip(start + scale * extra, lo, hi)

    def _torques(self, obs: FloatArray, force: FloatArray) -> FloatArray:
        """Motor torques (N·m) that exert the feedback ``force`` (N) on top of the reference's
        acceleration, with feasible tensions."""
        s, prm = self.structure, self.params
        p_ref, v_ref = obs[..., s["reference_position"]], obs[..., s["reference_velocity"]]
        a_ref = obs[..., s["reference_acceleration"]]
        p, v = obs[..., s["position"]], obs[..., s["velocity"]]
        # a reading forward kinematics could not resolve (a slack cable): act at the reference
        bad = ~np.all(np.isfinite(np.concatenate([p, v], axis=-1)), axis=-1, keepdims=True)
        p, v = np.where(bad, p_ref, p), np.where(bad, v_ref, v)
        matrix = physics.structure_matrix(p, prm)
        feedforward = physics.inverse_dynamics_tensions(p, a_ref, prm)  # Eq. 1 at the measured pose
        extra = np.asarray(np.linalg.solve(matrix, -force[..., None])[..., 0], dtype=np.float64)  # V·ΔT = -F (Eq. 1)
        tensions = self._project(feedforward, extra)
        if self.motor_motion == "reference":
            return physics.motion_torques(tensions, p_ref, v_ref, a_ref, prm)  # Eq. 15
        # the acceleration these tensions give at p: m·p̈ = m·g - V·T (Eq. 1)
        achieved = a_ref - (matrix @ (tensions - feedforward)[..., None])[..., 0] / prm.mass
        return physics.motion_torques(tensions, p, v, achieved, prm)  # Eq. 15

    def torques(self, observation: NDArray[Any], action: NDArray[Any]) -> tuple[FloatArray, FloatArray]:
        """(bounded PD law, agent's correction) motor torques (N·m) for one raw observation and one
        action in [-1, 1]³, or for (N, ·) rows of both; the command is their sum."""
        obs = np.asarray(observation, dtype=np.float64)
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(obs.shape[:-1] + (3,)), -1.0, 1.0)
        s = self.structure
        p, v = obs[..., s["position"]], obs[..., s["velocity"]]
        p_ref, v_ref = obs[..., s["reference_position"]], obs[..., s["reference_velocity"]]
        error = np.nan_to_num(p_ref - p)
        # a far target (a step) is approached at about K_p·e_max/K_d = ω·e_max, not with the force
        # of the whole distance: the error is limited to error_limit in length, keeping its direction
        length = np.linalg.norm(error, axis=-1, keepdims=True)
        error = error * np.minimum(1.0, self.error_limit / np.maximum(length, 1e-12))
        feedback = self.kp * error + self.kd * np.nan_to_num(v_ref - v)
        base = self._torques(obs, feedback)
        return base, self._torques(obs, feedback + self.limit * a) - base


class BoundedResidualFeedback(ResidualFeedForward):
    """The agent corrects a bounded PD law (:class:`BoundedFeedback`) instead of commanding torques.

    Action: `Box(-1, 1, (3,), float32)`, a force of up to ``limit`` N per axis; the commanded
    tensions stay in [T_min + margin_low, T_max - margin_high]. Observations, rewards and
    ``info`` pass through; ``info["residual_torque"]`` is the agent's part of the torques (N·m).
    Wrap it directly around the env (it needs the raw observation).
    """

    def __init__(
        self,
        env: gym.Env[NDArray[np.float32], NDArray[np.float32]],
        limit: float = 20.0,
        bandwidth: float = 10.0,
        margin_low: float = 1.0,
        margin_high: float = 5.0,
        projection: str = "clip",
        motor_motion: str = "reference",
        error_limit: float = 0.2,
    ) -> None:
        super().__init__(env, mode="force", limit=limit)
        self.residual = BoundedFeedback(
            _nominal_of(env),
            _structure_of(env),
            limit,
            bandwidth,
            margin_low,
            margin_high,
            projection,
            motor_motion,
            error_limit,
        )


class PlantBoundsCost(gym.Wrapper[Any, Any, Any, Any]):
    """Subtract ``weight``·``info["cost"]`` (N outside [T_min, T_max], plant tensions) and
    ``slack_penalty`` if a cable went slack during the step from the reward. For training only."""

    def __init__(self, env: gym.Env[Any, Any], weight: float = 0.5, slack_penalty: float = 1.0) -> None:
        super().__init__(env)
        self.weight = check_non_negative("weight", weight, "reward per N")
        self.slack_penalty = check_non_negative("slack_penalty", slack_penalty, "reward")

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """Step the env and charge the plant's bound violation and slack."""
        obs, reward, terminated, truncated, info = self.env.step(action)
        charge = self.weight * float(info["cost"]) + self.slack_penalty * float(np.any(info["slack"]))
        return obs, float(reward) - charge, terminated, truncated, info


class LogTrackingReward(gym.Wrapper[Any, Any, Any, Any]):
    """Replace the env's tracking term ``-w_tracking·|e|`` by ``-weight·log(1 + |e|/scale)``.

    The training paths mix smooth ones (millimetre errors) with steps and paths that need more
    than the bounds allow (decimetre errors). A term linear in |e| lets the large errors decide
    what the agent learns; the logarithm makes 1 → 10 mm count as much as 10 → 100 mm, so the
    precision on the smooth paths is not traded for a little less error where no controller can
    track. The env's tension and torque-change terms stay. For training only.
    """

    def __init__(self, env: gym.Env[Any, Any], weight: float = 0.2, scale: float = 1e-3) -> None:
        super().__init__(env)
        self.weight = check_non_negative("weight", weight, "reward")
        self.scale = check_positive("scale", scale, "m")

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """Step the env; swap the tracking term."""
        obs, reward, terminated, truncated, info = self.env.step(action)
        error = float(info["tracking_error"])
        shaped = float(reward) - float(info["reward_tracking"]) - self.weight * math.log1p(error / self.scale)
        return obs, shaped if math.isfinite(error) else float(reward), terminated, truncated, info
