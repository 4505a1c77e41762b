"""The batched simulation behind both the single and the vector environment.

It combines the physics (``cspr_gym.physics``) and the references (``cspr_gym.references``)
for N robots at once: state, reference tables, observation, reward, and the per-step info
arrays. :class:`~cspr_gym.envs.cspr_env.CSPREnv` runs it with N = 1; the vector env with N robots.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from cspr_gym import physics
from cspr_gym.disturbances import DisturbanceConfig, ForceProfiles, RandomizationConfig, randomize_params
from cspr_gym.params import RobotParams
from cspr_gym.references import Reference
from cspr_gym.sensors import DelayLine, EncoderSensors, SensorConfig, check_count

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: Observation blocks in order, with their size; ``preview`` is added when preview_steps > 0.
BASE_OBSERVATION = (
    ("position", 3),
    ("velocity", 3),
    ("motor_angles", 3),
    ("motor_speeds", 3),
    ("reference_position", 3),
    ("reference_velocity", 3),
    ("reference_acceleration", 3),
)
#: Bound of each observation block's Box, in the block's SI unit: far beyond anything physical.
OBSERVATION_BOUNDS = {
    "position": 10.0,
    "velocity": 100.0,
    "motor_angles": 1e4,
    "motor_speeds": 1e5,
    "reference_position": 10.0,
    "reference_velocity": 100.0,
    "reference_acceleration": 1e4,
    "preview": 10.0,
}


@dataclass(frozen=True)
class RewardWeights:
    """Weights of the reward r = -(w_tracking·|e| + w_tension·Σ violation + w_torque_change·|ΔC|²).

    ``|e|`` is the tracking error (m), the violation is how far each tension lies outside
    [T_min, T_max] (N), ``ΔC`` the change of the commanded torques since the last step (N·m).
    """

    tracking: float = 10.0
    tension: float = 0.01
    torque_change: float = 1.0

    def __post_init__(self) -> None:
        for name in ("tracking", "tension", "torque_change"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"reward weight {name} must be a finite number >= 0, got {v!r}")


@dataclass(frozen=True)
class SimulationConfig:
    """Everything that defines the simulated world of an environment (typed, validated).

    The *true* robot (``params``, or a draw around it under ``randomization``) is what is
    simulated; the *nominal* robot (``nominal``) is what controllers are built from and what the
    encoders' forward kinematics uses. Controllers only ever get the nominal one. Every realism
    option (``sensors``, ``torque_delay``, ``disturbances``, ``randomization``) is off by default.
    """

    #: The true robot that is simulated (the base of the draws under ``randomization``).
    params: RobotParams = field(default_factory=RobotParams)
    #: The robot as controllers know it (nominal model); defaults to ``params``.
    nominal_params: RobotParams | None = None
    #: Future reference positions in the observation, every ``preview_stride`` agent steps.
    preview_steps: int = 0
    preview_stride: int = 1
    #: Control periods per agent step (the physics still runs at the control period).
    frame_skip: int = 1
    #: RK4 sub-steps per control period; ``None``: 1 for rigid cables, 20 for elastic ones.
    substeps: int | None = None
    reward_weights: RewardWeights = field(default_factory=RewardWeights)
    #: Encoders and speed estimate: quantization, noise, measurement delay (ideal by default).
    sensors: SensorConfig = field(default_factory=SensorConfig)
    #: Actuation delay: the torque commanded now is applied this many control periods later.
    torque_delay: int = 0
    #: External force on the mass, drawn at every reset (none by default).
    disturbances: DisturbanceConfig = field(default_factory=DisturbanceConfig)
    #: Domain randomization: ranges of the true robot drawn at every reset; ``None``: ``params``.
    randomization: RandomizationConfig | None = None

    def __post_init__(self) -> None:
        for name, lo in (("preview_steps", 0), ("preview_stride", 1), ("frame_skip", 1)):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < lo:
                raise ValueError(f"{name} must be an integer >= {lo}, got {v!r}")
        if self.substeps is not None and (
            not isinstance(self.substeps, (int, np.integer)) or isinstance(self.substeps, bool) or self.substeps < 1
        ):
            raise ValueError(f"substeps must be an integer >= 1 or None, got {self.substeps!r}")
        if not isinstance(self.params, RobotParams):
            raise ValueError(f"params must be a RobotParams, got {type(self.params).__name__}")
        if self.nominal_params is not None and not isinstance(self.nominal_params, RobotParams):
            raise ValueError(f"nominal_params must be a RobotParams, got {type(self.nominal_params).__name__}")
        for name, kind in (("sensors", SensorConfig), ("disturbances", DisturbanceConfig)):
            if not isinstance(getattr(self, name), kind):
                raise ValueError(f"{name} must be a {kind.__name__}, got {type(getattr(self, name)).__name__}")
        if self.randomization is not None and not isinstance(self.randomization, RandomizationConfig):
            raise ValueError(f"randomization must be a RandomizationConfig or None, got {self.randomization!r}")
        check_count("torque_delay", self.torque_delay, 0)

    @property
    def nominal(self) -> RobotParams:
        """The robot as controllers know it."""
        return self.params if self.nominal_params is None else self.nominal_params

    @property
    def physics_substeps(self) -> int:
        """RK4 sub-steps per control period actually used."""
        if self.substeps is not None:
            return int(self.substeps)
        return 20 if self.params.cable_model == "elastic" else 1

    @property
    def agent_period(self) -> float:
        """Time between two agent steps (s)."""
        return self.frame_skip * self.params.control_period

    @property
    def observation_structure(self) -> dict[str, slice]:
        """Name → slice of the flat observation."""
        blocks = list(BASE_OBSERVATION)
        if self.preview_steps > 0:
            blocks.append(("preview", 3 * self.preview_steps))
        out: dict[str, slice] = {}
        start = 0
        for name, size in blocks:
            out[name] = slice(start, start + size)
            start += size
        return out

    @property
    def observation_size(self) -> int:
        """Observation size."""
        return max(s.stop for s in self.observation_structure.values())

    @property
    def observation_high(self) -> NDArray[np.float32]:
        """Upper bound of the observation Box (the lower bound is its negative)."""
        high = np.empty(self.observation_size, dtype=np.float32)
        for name, sl in self.observation_structure.items():
            high[sl] = OBSERVATION_BOUNDS[name]
        return high


class Simulation:
    """N robots tracking their references. All arrays have the robots along axis 0."""

    def __init__(self, config: SimulationConfig, num_envs: int) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.config = config
        self.num_envs = num_envs
        p = config.params
        self.packed = np.tile(physics.pack_params(p), (num_envs, 1))
        self.state = np.zeros((num_envs, physics.N_STATE))
        self.torque = np.zeros((num_envs, 3))
        self.force = np.zeros((num_envs, 3))
        self.tensions = np.zeros((num_envs, 3))
        self.slack = np.zeros((num_envs, 3), dtype=bool)
        self.step_index = np.zeros(num_envs, dtype=np.int64)
        self.n_steps = np.ones(num_envs, dtype=np.int64)
        self.references: list[Reference | None] = [None] * num_envs
        self._table = np.zeros((num_envs, 1, 9))
        self._ws_low = p.workspace.low
        self._ws_high = p.workspace.high
        self._torque_limit = p.motor_torque_limit
        #: The true robot of each robot's current episode (``params`` unless randomized).
        self.true_params: list[RobotParams] = [p] * num_envs
        #: The nominal robot, packed: the encoders' forward kinematics uses it, as a real controller would.
        self.nominal_packed = np.tile(physics.pack_params(config.nominal), (num_envs, 1))
        self.sensors = None if config.sensors.ideal else EncoderSensors(config.sensors, num_envs, p.control_period)
        self._torque_line = DelayLine(num_envs, 3, config.torque_delay) if config.torque_delay > 0 else None
        self.disturbance = (
            ForceProfiles(config.disturbances, num_envs, p.control_period) if config.disturbances.active else None
        )

    # --- episodes -------------------------------------------------------------------------
    def reset_robot(self, i: int, reference: Reference, rng: np.random.Generator | None = None) -> None:
        """Put robot i at rest at the reference's start, the motors holding it.

        ``rng`` (the env's ``np_random``) is needed only by the random options (randomization,
        disturbances, sensor noise); it is drawn from in that order, and not at all without them.
        """
        cfg = self.config
        dt = cfg.agent_period
        n_steps = max(round(reference.duration / dt), 1)
        horizon = n_steps + cfg.preview_steps * cfg.preview_stride + 1
        times = np.arange(horizon) * dt
        pos, vel, acc = reference.sample(times)
        table = np.concatenate([pos, vel, acc], axis=-1)
        if self._table.shape[1] < horizon:
            grown = np.zeros((self.num_envs, horizon, 9))
            grown[:, : self._table.shape[1]] = self._table
            grown[:, self._table.shape[1] :] = self._table[:, -1:]
            self._table = grown
        self._table[i, :horizon] = table
        self._table[i, horizon:] = table[-1]
        self.references[i] = reference
        self.n_steps[i] = n_steps
        self.step_index[i] = 0
        start = reference.initial_position
        true = cfg.params
        if cfg.randomization is not None:
            if rng is None:
                raise ValueError("domain randomization needs a random generator: pass rng (the env's np_random)")
            true = randomize_params(cfg.params, cfg.randomization, rng)
            self.packed[i] = physics.pack_params(true)
        self.true_params[i] = true
        self.state[i] = physics.initial_state(start, true)
        self.torque[i] = physics.holding_torques(start, true)
        self.tensions[i] = physics.static_tensions(start, true)
        self.slack[i] = False
        self.force[i] = 0.0
        if self._torque_line is not None:
            self._torque_line.fill(i, self.torque[i])  # the motors held the mass before the episode
        if self.disturbance is not None:
            self.disturbance.reset_robot(i, n_steps * cfg.frame_skip, rng)
        if self.sensors is not None:
            self.sensors.reset_robot(i, self.state[i, physics.S_ANGLE], self.state[i, physics.S_SPEED], rng)

    # --- what the controller sees ---------------------------------------------------------
    def reference_now(self) -> FloatArray:
        """(N, 9): reference position, velocity, acceleration at each robot's current time."""
        return self._table[np.arange(self.num_envs), self.step_index]

    def observe(self) -> NDArray[np.float32]:
        """The flat observation of every robot (see ``observation_structure``)."""
        cfg = self.config
        if self.sensors is None:
            angles = self.state[:, physics.S_ANGLE]
            speeds = self.state[:, physics.S_SPEED]
        else:  # quantized, noisy, estimated, delayed readings
            angles = self.sensors.angles
            speeds = self.sensors.speeds
        pos = np.empty((self.num_envs, 3))
        vel = np.empty((self.num_envs, 3))
        physics.encoder_pose_batch(angles, speeds, self.nominal_packed, pos, vel)
        parts = [pos, vel, angles, speeds, self.reference_now()]
        if cfg.preview_steps > 0:
            k = self.step_index[:, None] + cfg.preview_stride * np.arange(1, cfg.preview_steps + 1)
            parts.append(self._table[np.arange(self.num_envs)[:, None], k, :3].reshape(self.num_envs, -1))
        return np.concatenate(parts, axis=1).astype(np.float32)

    # --- one agent step ------------------------------------------------------------------
    def validate_actions(self, actions: object) -> FloatArray:
        """Actions as a float64 (N, 3) array; ValueError for a wrong shape or non-finite value."""
        arr = np.asarray(actions, dtype=np.float64)
        expected = (self.num_envs, 3)
        if arr.shape != expected and not (self.num_envs == 1 and arr.shape == (3,)):
            shown = "(3,)" if self.num_envs == 1 else str(expected)
            raise ValueError(f"action must be motor torques of shape {shown} (N·m), got shape {arr.shape}")
        arr = arr.reshape(expected)
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"action must be finite motor torques (N·m), got {arr.tolist()}")
        return arr

    def step(self, actions: FloatArray) -> dict[str, FloatArray | BoolArray]:
        """Advance every robot one agent step under motor torques ``actions`` (N, 3), N·m.

        Returns the per-robot arrays the envs turn into reward, flags and info.
        """
        cfg = self.config
        p = cfg.params
        limit = self._torque_limit
        applied = np.clip(actions, -limit, limit)
        saturated = applied != actions
        previous = self.torque
        self.torque = applied
        violation = np.zeros((self.num_envs, 3))
        slack_any = np.zeros((self.num_envs, 3), dtype=bool)
        acting = applied
        for j in range(cfg.frame_skip):
            if self._torque_line is not None:
                acting = self._torque_line.push(applied)
            if self.disturbance is not None:
                self.force[:] = self.disturbance.at(self.step_index * cfg.frame_skip + j)
            physics.step_batch(
                self.state,
                acting,
                self.force,
                self.packed,
                p.control_period,
                cfg.physics_substeps,
                self.tensions,
                self.slack,
            )
            violation = np.maximum(violation, _violation(self.tensions, p.tension_min, p.tension_max))
            slack_any |= self.slack
            if self.sensors is not None:
                self.sensors.measure(self.state[:, physics.S_ANGLE], self.state[:, physics.S_SPEED])
        self.step_index = np.minimum(self.step_index + 1, self.n_steps)
        ref = self.reference_now()
        pos = self.state[:, physics.S_POS]
        finite = np.all(np.isfinite(self.state), axis=1)
        inside = np.all((pos >= self._ws_low) & (pos <= self._ws_high), axis=1) & finite
        tracking_error = np.linalg.norm(pos - ref[:, :3], axis=1)
        contour_error = np.array(
            [
                r.path.distance(pos[i])[()] if (r is not None and finite[i]) else np.nan
                for i, r in enumerate(self.references)
            ]
        )
        w = cfg.reward_weights
        r_track = -w.tracking * tracking_error
        r_tension = -w.tension * violation.sum(axis=1)
        r_dtorque = -w.torque_change * np.sum((applied - previous) ** 2, axis=1)
        reward = r_track + r_tension + r_dtorque
        reward = np.where(finite, reward, -1e3)
        return {
            "reward": reward,
            "terminated": ~inside,
            "truncated": inside & (self.step_index >= self.n_steps),
            "left_workspace": finite & ~inside,
            "non_finite": ~finite,
            "tensions": self.tensions.copy(),
            "tension_violation": violation,
            "slack": slack_any,
            "cost": violation.sum(axis=1),
            "tracking_error": tracking_error,
            "contour_error": contour_error,
            "reference_position": ref[:, :3].copy(),
            # the true state (not the encoders' view), for metrics and plots
            "position": pos.copy(),
            "motor_angles": self.state[:, physics.S_ANGLE].copy(),
            "motor_speeds": self.state[:, physics.S_SPEED].copy(),
            "time": self.step_index * cfg.agent_period,
            "applied_torque": acting.copy(),
            "commanded_torque": applied.copy(),
            "disturbance_force": self.force.copy(),
            "torque_saturated": saturated,
            "reward_tracking": r_track,
            "reward_tension": r_tension,
            "reward_torque_change": r_dtorque,
        }


def _violation(tensions: FloatArray, t_min: float, t_max: float) -> FloatArray:
    """How far each tension lies outside [t_min, t_max] (N, >= 0)."""
    return np.maximum(t_min - tensions, 0.0) + np.maximum(tensions - t_max, 0.0)
