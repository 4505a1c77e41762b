"""Residual RL on the strongest model-based controller: the agent corrects ``mpc-ff``'s command.

:class:`MPCResidual` is the transform, a plain object that both the training wrapper
(:class:`MPCResidualFeedback`) and :class:`cspr_gym.baselines.rl.RLController` (at deployment,
on raw observations) call, so the agent acts through exactly the same numbers in both places.
Every control period (2 ms) the base controller (``mpc-ff``, built by the registry, so it is the
registered controller whatever its configuration) computes its optimal tensions ``T_mpc`` and its
torques. The agent's action a ∈ [-1, 1]³ times ``limit`` (N) is an extra force ΔF on the mass;
the extra tensions solve ``-V(p_ref)·ΔT = ΔF`` (Eq. 1, the nominal structure matrix at the
reference pose, always well conditioned); the total ``T_mpc + ΔT`` is projected onto the box
[T_min + margin_low + μ_f·w⁺, T_max - margin_high - μ_f·w⁻] (element-wise clip: the Euclidean
projection onto a box; w⁺, w⁻ the friction allowance of a drum winding in or paying out, as
``mpc-ff``'s own bounds), never moving a tension the MPC chose outside it; the torques follow by
Eq. 15 with the MPC's own motor motion, and the agent's part is their difference from the MPC's.
With ``offset_limit`` > 0 the action has three more numbers, an offset (up to ``offset_limit`` m
per axis) of the reference the MPC tracks (its reference position and its preview): a force
cannot hold the mass off the measured pose against the MPC's integrator, an offset can, and the
largest error mpc-ff leaves on smooth paths is of that kind (the cables stretch by T/k, so the
encoders place the mass about 0.1-0.2 mm above where it is). The agent decides every ``hold``
control periods and its action is held while the MPC acts at every one.
With a zero action the command *is* ``mpc-ff``'s, bit for bit, so training only learns what the
MPC misses (the unknown payload, friction, the delay, the elastic cables, the bounds).

:class:`ZeroMeanPolicy` is SB3's ``MlpPolicy`` with its action mean initialized at exactly zero,
so that the untrained agent is ``mpc-ff`` too (docs/rl.md).

The MPC is stateful (embedded integrator, the last tensions): the transform's :meth:`reset`
starts an episode, the wrapper calls it at every env reset and the controller at every episode.
"""

from __future__ import annotations

import copy
import math
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from numpy.typing import NDArray
from stable_baselines3.common.policies import ActorCriticPolicy

from cspr_gym import physics
from cspr_gym.params import RobotParams, check_non_negative

from .base import FloatArray
from .mpc import MPC
from .registry import ENV_REQUIREMENTS, make_controller

#: The base controllers the residual accepts: registered MPCs (their tensions are what is corrected).
BASES = ("mpc-ff",)


def checked_inputs(observation: NDArray[Any], action: NDArray[Any], size: int) -> tuple[FloatArray, FloatArray]:
    """The raw observation and the flat action as float64; ValueError unless the action is ``size``
    finite numbers (the observation may be non-finite: the caller holds its last command then)."""
    obs = np.asarray(observation, dtype=np.float64)
    a = np.asarray(action, dtype=np.float64).reshape(-1)
    if a.size != size or not np.all(np.isfinite(a)):
        raise ValueError(f"action must be {size} finite numbers in [-1, 1], got {a.tolist()}")
    return obs, a


class MPCResidual:
    """Raw observation and action in [-1, 1]³ → (base, correction) motor torques (N·m); stateful.

    Arguments: the *nominal* robot, the env's ``observation_structure`` (with the base's preview:
    an env built with :meth:`env_requirements`), ``limit`` (N): the force of a full action per
    axis, ``margin_low`` / ``margin_high`` (N): the box of the total tensions inside [T_min, T_max],
    ``friction_margin`` μ_f (N): more room on a cable whose drum winds in (lower bound) or pays
    out (upper bound), scaled by tanh(θ̇/ω_s) as ``mpc-ff`` does, ``offset_limit`` (m): the
    largest offset of the MPC's reference per axis (0: no offset, a 3-number action; else 6
    numbers, force then offset), ``hold``: control periods per decision (the wrapper and the
    controller hold the action that long), and ``base``: the registered controller corrected
    (one of :data:`BASES`).

    Call :meth:`torques` once per control period, in order: each call is one step of the base
    MPC. A non-finite observation (a reading forward kinematics could not resolve), on which the
    MPC raises, holds the last command and adds no correction; so does a non-finite command of
    the MPC, which then restarts (``mpc-ff`` alone would end such an episode as failed).
    """

    def __init__(
        self,
        params: RobotParams,
        observation_structure: dict[str, slice],
        limit: float = 10.0,
        margin_low: float = 0.3,
        margin_high: float = 0.3,
        friction_margin: float = 0.5,
        offset_limit: float = 0.0,
        hold: int = 1,
        base: str = "mpc-ff",
    ) -> None:
        if base not in BASES:
            raise ValueError(f"base must be one of {BASES}, got {base!r}")
        self.limit = check_non_negative("limit", limit, "N")
        self.tension_low = params.tension_min + check_non_negative("margin_low", margin_low, "N")
        self.tension_high = params.tension_max - check_non_negative("margin_high", margin_high, "N")
        self.friction_margin = check_non_negative("friction_margin", friction_margin, "N")
        self.offset_limit = check_non_negative("offset_limit", offset_limit, "m")
        if not (isinstance(hold, int) and not isinstance(hold, bool) and hold >= 1):
            raise ValueError(f"hold must be an integer >= 1 (control periods per decision), got {hold!r}")
        #: Control periods per decision of the agent: the MPC acts at every one, the action is held.
        self.hold = hold
        if self.limit == 0.0 and self.offset_limit == 0.0:
            raise ValueError("limit (N) and offset_limit (m) are both 0: the agent would have no action")
        #: Action size: the force (3) if ``limit`` > 0, then the offset of the MPC's reference (3) if
        #: ``offset_limit`` > 0.
        self.action_size = 3 * (self.limit > 0.0) + 3 * (self.offset_limit > 0.0)
        self._force = slice(0, 3) if self.limit > 0.0 else slice(0, 0)
        self._offset = slice(self.action_size - 3, self.action_size) if self.offset_limit > 0.0 else slice(0, 0)
        if self.tension_low + self.friction_margin >= self.tension_high - self.friction_margin:
            raise ValueError(
                f"the margins leave no tensions: [{self.tension_low} + {self.friction_margin}, "
                f"{self.tension_high} - {self.friction_margin}] N is empty"
            )
        if "motor_speeds" not in observation_structure:
            raise ValueError("MPCResidual needs the observation's 'motor_speeds' (the friction allowance)")
        mpc = make_controller(base, params, observation_structure)
        if not isinstance(mpc, MPC):
            raise ValueError(f"base {base!r} is not an MPC (got {type(mpc).__name__})")
        self.base = base
        self.mpc = mpc
        self.params = params
        self.structure = dict(observation_structure)
        #: The blocks the reference offset moves: the reference position and its preview.
        self._targets = [observation_structure["reference_position"]]
        if "preview" in observation_structure:
            self._targets.append(observation_structure["preview"])
        self._gravity = np.asarray(params.gravity_vector, dtype=np.float64)
        self._lookahead = mpc.guarantee_lookahead * params.control_period
        self._last = np.zeros(3)

    @staticmethod
    def env_requirements(base: str = "mpc-ff") -> dict[str, Any]:
        """Env options the base controller needs (its preview, ``frame_skip=1``)."""
        return dict(ENV_REQUIREMENTS.get(base, {}))

    def reset(self) -> None:
        """Start an episode: the MPC forgets its state, integrator and last tensions."""
        self.mpc.reset()
        self._last = np.zeros(3)

    def _eq15(self, tensions: FloatArray, obs: FloatArray) -> FloatArray:
        """Eq. 15 (N·m) for ``tensions`` (N) with the base MPC's motor motion: the reference's, or
        with its plant-tension guarantee the nominal model's motion under these tensions,
        p̈ = g - V(p)·T/m (Eq. 1) from the measured p, ṗ, taken the MPC's look-ahead ahead."""
        s, prm = self.structure, self.params
        if not self.mpc.tension_guarantee:
            return physics.motion_torques(
                tensions,
                obs[s["reference_position"]],
                obs[s["reference_velocity"]],
                obs[s["reference_acceleration"]],
                prm,
            )
        p, v = obs[s["position"]], obs[s["velocity"]]
        acc = self._gravity - physics.structure_matrix(p, prm) @ tensions / prm.mass
        tau = self._lookahead
        return physics.motion_torques(tensions, p + v * tau + 0.5 * acc * tau * tau, v + acc * tau, acc, prm)

    def bounds(self, obs: FloatArray) -> tuple[FloatArray, FloatArray]:
        """The box (N) of the total tensions at this observation: the margins and the friction allowance."""
        winding = np.tanh(obs[self.structure["motor_speeds"]] / self.params.coulomb_velocity_scale)
        low = self.tension_low + self.friction_margin * np.maximum(winding, 0.0)
        high = self.tension_high - self.friction_margin * np.maximum(-winding, 0.0)
        return low, high

    def tensions(self, obs: FloatArray, action: NDArray[Any]) -> tuple[FloatArray, FloatArray]:
        """(T_mpc, total) tensions (N) of the MPC's last step and of its correction by ``action``."""
        base = self.mpc.last_tensions
        assert base is not None, "call torques() first: the MPC has not stepped"
        a = np.zeros(3)
        a[: self._force.stop] = np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[self._force], -1.0, 1.0)
        matrix = physics.structure_matrix(obs[self.structure["reference_position"]], self.params)
        extra = np.linalg.solve(matrix, -self.limit * a)  # -V·ΔT = ΔF (Eq. 1)
        low, high = self.bounds(obs)
        # projection onto the box; a tension the MPC itself put outside it stays where it is
        return base, np.clip(base + extra, np.minimum(low, base), np.maximum(high, base))

    def torques(self, observation: NDArray[Any], action: NDArray[Any]) -> tuple[FloatArray, FloatArray]:
        """(base MPC, agent's correction) motor torques (N·m) for one raw observation; the command
        is their sum. One step of the base MPC."""
        obs, a = checked_inputs(observation, action, self.action_size)
        if not np.all(np.isfinite(obs)):
            return self._last.copy(), np.zeros(3)
        seen = obs
        if np.any(a[self._offset]):
            # the MPC tracks a reference moved by the offset (its preview too): what a force cannot do
            # against the MPC's integrator, e.g. aim off the measured pose where the cables stretch
            seen = obs.copy()
            offset = self.offset_limit * np.clip(a[self._offset], -1.0, 1.0)
            for block in self._targets:
                seen[block] += np.tile(offset, (block.stop - block.start) // 3)
        base_torques = np.array(self.mpc.control_observation(seen), dtype=np.float64)  # a copy of the MPC's buffer
        if not np.all(np.isfinite(base_torques)):
            # the MPC's state went non-finite (a pose where its model breaks down): it restarts, and
            # the last command is held for this period rather than handing the env a NaN
            self.mpc.reset()
            return self._last.copy(), np.zeros(3)
        self._last = base_torques
        if not np.any(a[self._force]):  # no force: the MPC's command (the box never moves the MPC's own tensions)
            return base_torques.copy(), np.zeros(3)
        base, total = self.tensions(obs, a)
        if np.array_equal(base, total):
            return base_torques.copy(), np.zeros(3)
        return base_torques.copy(), self._eq15(total, obs) - self._eq15(base, obs)


class MPCResidualFeedback(gym.Wrapper[NDArray[np.float32], NDArray[np.float32], NDArray[np.float32], Any]):
    """The agent corrects ``mpc-ff``'s command (:class:`MPCResidual`) instead of commanding torques.

    Action: `Box(-1, 1, (3,) or (6,), float32)`, a force of up to ``limit`` N per axis on the
    mass, then with ``offset_limit`` the offset of the MPC's reference; one step is ``hold``
    control periods. The env must be built with the base's options
    (:meth:`MPCResidual.env_requirements`: its preview of the reference, ``frame_skip=1``: the MPC
    acts every control period). Observations and ``info`` pass through;
    ``info["residual_torque"]`` is the force's part of the torques (N·m). Wrap it directly around
    the env or the wrappers that choose its paths (it needs the raw observation). The options are
    those of :class:`MPCResidual`, and ``baseline`` (training only): run a twin of the env under
    the base MPC alone, on the same seed and path, and report its step in ``info["baseline"]``
    (``reward``, ``reward_tracking``, ``tracking_error``, ``contour_error``, ``cost``, ``slack``)
    so that the reward wrappers can charge the agent only for what it changes
    (``LogTrackingReward(relative=True)``, ``PlantBoundsCost(relative=True)``); a reset without
    a seed then seeds both from the wrapper's own generator.
    """

    def __init__(
        self, env: gym.Env[NDArray[np.float32], NDArray[np.float32]], baseline: bool = False, **options: Any
    ) -> None:
        super().__init__(env)
        unwrapped: Any = env.unwrapped
        params, structure = (
            getattr(unwrapped, "nominal_params", None),
            getattr(unwrapped, "observation_structure", None),
        )
        if not isinstance(params, RobotParams) or not isinstance(structure, dict):
            raise ValueError("the wrapped env must provide nominal_params and observation_structure (a CSPR-v0 env)")
        frame_skip = round(float(getattr(unwrapped, "dt", params.control_period)) / params.control_period)
        if frame_skip != 1:
            raise ValueError(
                f"the base MPC acts every control period: build the env with frame_skip=1, not {frame_skip}"
            )
        self.residual: Any = self.controller_transform(params, structure, **options)
        #: With ``baseline``: a twin of the env driven by the base MPC alone (a zero action), reset with
        #: the same seed and path; its step's terms go to ``info["baseline"]`` (for training only).
        self.baseline = bool(baseline)
        self._twin: Any = copy.deepcopy(unwrapped) if self.baseline else None
        self._twin_residual: Any = self.base_transform(params, structure, **options) if self.baseline else None
        self._twin_obs: NDArray[np.float32] | None = None
        self._seeds: np.random.Generator | None = None
        self.action_space = spaces.Box(-1.0, 1.0, (self.residual.action_size,), dtype=np.float32)
        self._last_obs: NDArray[np.float32] | None = None

    @classmethod
    def controller_transform(cls, params: RobotParams, observation_structure: dict[str, slice], **options: Any) -> Any:
        """The transform this wrapper applies (an :class:`MPCResidual`), for a controller on raw
        observations (RLController); ``baseline`` is a training option, without effect on it."""
        options.pop("baseline", None)
        return MPCResidual(params, observation_structure, **options)

    @classmethod
    def base_transform(cls, params: RobotParams, observation_structure: dict[str, slice], **options: Any) -> Any:
        """The transform the twin runs with a zero action (the base controller alone): the same one."""
        return cls.controller_transform(params, observation_structure, **options)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[NDArray[np.float32], dict[str, Any]]:
        """Reset the env and the base MPC (and the twin on the same seed and path)."""
        if self._twin is not None:
            # both robots draw the same world only if seeded alike: a reset without a seed gets one
            # from the wrapper's own generator (seeded by the first seed it is given)
            if seed is None:
                if self._seeds is None:
                    self._seeds = np.random.default_rng(0)
                seed = int(self._seeds.integers(2**31 - 1))
            elif self._seeds is None:
                self._seeds = np.random.default_rng(seed)
        obs, info = self.env.reset(seed=seed, options=options)
        self.residual.reset()
        self._last_obs = obs
        if self._twin is not None and self._twin_residual is not None:
            reference = self.env.unwrapped.reference  # type: ignore[attr-defined]
            self._twin_obs, _ = self._twin.reset(seed=seed, options=options)
            if self._twin.reference is not reference:  # a wrapper inside chose the path: the same one
                self._twin_obs, _ = self._twin.reset(seed=seed, options={**(options or {}), "reference": reference})
            self._twin_residual.reset()
        return obs, info

    def _twin_step(self) -> dict[str, Any] | None:
        """One decision's periods of the twin under the base MPC alone: its terms as ``step`` reports them."""
        if self._twin_obs is None or self._twin_residual is None:
            return None
        zero = np.zeros(self._twin_residual.action_size)
        worst_tension, worst_cost, slack = 0.0, 0.0, np.zeros(3, dtype=bool)
        for _ in range(self._twin_residual.hold):
            base, _ = self._twin_residual.torques(self._twin_obs, zero)
            obs, reward, terminated, truncated, info = self._twin.step(base.astype(np.float32))
            self._twin_obs = None if terminated or truncated else obs
            worst_tension = min(worst_tension, float(info["reward_tension"]))
            worst_cost = max(worst_cost, float(info["cost"]))
            slack |= np.asarray(info["slack"], dtype=bool)
            if self._twin_obs is None:
                break
        if self._twin_residual.hold > 1:
            reward = float(reward) - float(info["reward_tension"]) + worst_tension
        keys = ("reward_tracking", "tracking_error", "contour_error")
        return {"reward": float(reward), **{k: float(info[k]) for k in keys}, "cost": worst_cost, "slack": slack}

    def step(
        self, action: NDArray[np.float32]
    ) -> tuple[NDArray[np.float32], SupportsFloat, bool, bool, dict[str, Any]]:
        """``hold`` control periods with the action held: the MPC's command plus the agent's
        correction at each. Like the env's own ``frame_skip``: the reward and ``info`` of the last
        period, with the tension term, ``cost`` and ``slack`` the worst over the periods."""
        if self._last_obs is None:
            raise RuntimeError("call reset() before step()")
        worst_tension, worst_cost, slack = 0.0, 0.0, np.zeros(3, dtype=bool)
        for _ in range(self.residual.hold):
            base, correction = self.residual.torques(self._last_obs, action)
            obs, reward, terminated, truncated, info = self.env.step((base + correction).astype(np.float32))
            self._last_obs = obs
            worst_tension = min(worst_tension, float(info["reward_tension"]))
            worst_cost = max(worst_cost, float(info["cost"]))
            slack |= np.asarray(info["slack"], dtype=bool)
            if terminated or truncated:
                break
        if self.residual.hold > 1 and math.isfinite(float(reward)):
            reward = float(reward) - float(info["reward_tension"]) + worst_tension
            info.update(reward_tension=worst_tension, cost=worst_cost, slack=slack)
        info["residual_torque"] = correction
        if self._twin is not None:
            twin = self._twin_step()
            if twin is not None:
                info["baseline"] = twin
        return obs, reward, terminated, truncated, info


class ZeroMeanPolicy(ActorCriticPolicy):
    """SB3's ``MlpPolicy`` (``ActorCriticPolicy``) whose action mean starts at exactly zero.

    The last layer of the actor (``action_net``) is zeroed after SB3's (orthogonal) init; the
    hidden layers, the value network and ``log_std`` keep theirs. A residual agent then starts as
    its base controller: deterministic evaluation of the untrained agent is the base itself, and
    the gradient of the first update (through the zero layer's weights) starts the learning.
    """

    def _build(self, lr_schedule: Any) -> None:
        super()._build(lr_schedule)
        with torch.no_grad():
            for parameter in self.action_net.parameters():
                parameter.zero_()
