"""The single-robot Gymnasium environment ``CSPR-v0``."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from cspr_gym.config import RewardWeights, SimulationConfig, reward_weights_from
from cspr_gym.disturbances import DisturbanceConfig, RandomizationConfig
from cspr_gym.envs.simulation import Simulation
from cspr_gym.params import RobotParams
from cspr_gym.references import Reference, make_reference, random_reference
from cspr_gym.scenarios import scenario_env_kwargs
from cspr_gym.sensors import SensorConfig

INFO_BOUNDS = ("tension_min", "tension_max")


class ConfigView:
    """What users and controllers may read of an env built on a :class:`SimulationConfig`
    (shared by the single and the vector env)."""

    config: SimulationConfig

    @property
    def params(self) -> RobotParams:
        """The true robot (the base of the draws under randomization; the episode's is ``true_params``)."""
        return self.config.params

    @property
    def nominal_params(self) -> RobotParams:
        """The robot as controllers know it."""
        return self.config.nominal

    @property
    def observation_structure(self) -> dict[str, slice]:
        """Name → slice of a robot's flat observation."""
        return self.config.observation_structure

    @property
    def dt(self) -> float:
        """Agent period (s)."""
        return self.config.agent_period


def check_reference(reference: object, params: RobotParams) -> str | Reference:
    """A reference argument checked and built (``"random"`` stays a name: a new path every reset)."""
    if reference == "random":
        return "random"
    if isinstance(reference, (str, Reference)):
        return make_reference(reference, params)
    raise ValueError(f"reference must be a name or a Reference, got {type(reference).__name__}")


def check_options(options: dict[str, Any] | None, allowed: tuple[str, ...]) -> None:
    """ValueError for a reset option not in ``allowed``."""
    unknown = set(options or {}) - set(allowed)
    if unknown:
        raise ValueError(f"unknown reset option(s) {sorted(unknown)}; expected only {', '.join(map(repr, allowed))}")


def episode_reference(
    default: str | Reference, options: dict[str, Any] | None, rng: np.random.Generator, params: RobotParams
) -> Reference:
    """The reference of a new episode: ``options["reference"]`` or ``default``; ``"random"`` draws
    a new seeded random path from ``rng``."""
    chosen = check_reference(options["reference"], params) if options and "reference" in options else default
    if chosen == "random":
        chosen = random_reference(int(rng.integers(2**31 - 1)), params)
    assert isinstance(chosen, Reference)
    return chosen


def reset_info(sim: Simulation, i: int) -> dict[str, Any]:
    """The ``info`` of robot i's episode start."""
    reference = sim.references[i]
    assert reference is not None
    true = sim.true_params[i]
    state = sim.state[i]
    return {
        "reference_name": reference.name,
        "position": state[:3].copy(),
        "motor_angles": state[6:9].copy(),
        "motor_speeds": state[9:12].copy(),
        "tensions": sim.tensions[i].copy(),
        "tension_min": sim.config.params.tension_min,
        "tension_max": sim.config.params.tension_max,
        "time": 0.0,
        "true_params": true,
    }


class CSPREnv(ConfigView, gym.Env[NDArray[np.float32], NDArray[np.float32]]):
    r"""
    ## Description

    A point mass of 2.94 kg hangs from three cables wound on motor-driven drums at the anchors
    A1 = (-0.89, 0.85, 0), A2 = (0.89, 0.85, 0), A3 = (0, -0.85, 0) m (Bettega, Richiedei,
    Trevisani, *Machines* 2022, 10, 453, Table 1). The agent commands the three **motor
    torques**; the cable tensions are an output of the coupled mass-and-motors dynamics
    (Eq. 1 and Eq. 15), never the action. The task is to track a reference path while the
    tensions stay in [T_min, T_max] = [5, 200] N. Rigid, massless cables by default; a cable
    that would need a negative tension goes slack and re-tautens with an inelastic impulse.

    ## Action Space

    `Box(-C_max, C_max, (3,), float32)`, the motor torques in N·m; positive winds the cable in.
    C_max is `params.motor_torque_limit` (8.0 N·m by default: r·T_max = 7.2 N·m plus headroom
    for the drums' inertia). Torques beyond it are saturated and flagged in `info["torque_saturated"]`;
    NaN, inf or a wrong shape raise `ValueError`. For SB3, rescale to [-1, 1] with
    `gymnasium.wrappers.RescaleAction`.

    | Num | Action              | Min    | Max   | Unit |
    |-----|---------------------|--------|-------|------|
    | 0   | torque of motor 1   | -C_max | C_max | N·m  |
    | 1   | torque of motor 2   | -C_max | C_max | N·m  |
    | 2   | torque of motor 3   | -C_max | C_max | N·m  |

    ## Observation Space

    A flat float32 `Box`; `env.unwrapped.observation_structure` maps names to slices. The bounds
    (±10 m, ±100 m/s, ±1e4 rad, ±1e5 rad/s, ±1e4 m/s²) lie far beyond anything physical.
    Position and velocity are what the encoders give through forward kinematics (exact by
    default); there is no tension measurement (the paper uses none). A value outside the Box
    (e.g. the forward kinematics of the encoders while a cable is slack) is clipped to it, and
    NaN reads 0, so the observation is always in the space; `info["observation_clipped"]` flags
    every step where that happened.

    | Slice   | Name                     | Unit   |
    |---------|--------------------------|--------|
    | 0:3     | position (x, y, z)       | m      |
    | 3:6     | velocity                 | m/s    |
    | 6:9     | motor_angles θ           | rad    |
    | 9:12    | motor_speeds θ̇           | rad/s  |
    | 12:15   | reference_position       | m      |
    | 15:18   | reference_velocity       | m/s    |
    | 18:21   | reference_acceleration   | m/s²   |
    | 21:21+3n| preview: the next n reference positions, every `preview_stride` agent steps | m |

    ## Rewards

    r = -(w_tracking·|p - p_ref| + w_tension·Σ_i violation_i + w_torque_change·|C_k - C_{k-1}|²)
    with the weights of `reward_weights` (defaults 10 per m, 0.01 per N, 1 per (N·m)²):
    |p - p_ref| the tracking error (m) at the step's end, violation_i how far tension i lay
    outside [T_min, T_max] (N, the worst over the agent step), C the commanded (saturated) motor
    torques (N·m). Each term is echoed in `info` as `reward_tracking`, `reward_tension`,
    `reward_torque_change`. A step after which the state is no longer finite (NaN or inf)
    instead gets r = -1000 and terminates the episode (`termination_reason` "non_finite_state";
    its terms in `info` are as computed, NaN where the state is). The code is
    `cspr_gym.envs.kernels.reward`.

    ## Info

    Every step: `tensions` (N), `tension_min`/`tension_max` (N), `tension_violation` (N outside
    the bounds, >= 0, worst over the agent step), `slack` (bool per cable), `cost` (> 0 exactly
    when a bound is violated: the safe-RL convention), `tracking_error` and `contour_error` (m),
    `reference_position` (m), the true `position` (m), `motor_angles` (rad) and `motor_speeds`
    (rad/s) (not the encoders' view), `time` (s), `applied_torque` (N·m, acting on the motors in
    the last control period: after saturation and `torque_delay`), `commanded_torque` (N·m, the
    saturated action), `torque_saturated`, `disturbance_force` (N, the external force on the mass
    in the last control period), the reward terms, and `termination_reason` (None,
    "left_workspace" or "non_finite_state"). On the step that ends an episode with
    "non_finite_state", and only there, the state-derived `position`, `motor_angles`,
    `motor_speeds`, `tracking_error`, `contour_error` and `reward_tracking` may be NaN or ±inf
    (the state they describe is not finite; the reward is -1000 and the observation is clipped,
    NaN read as 0); every other value of `info` is finite. `reset` returns `reference_name`, the
    starting `position` (m), `motor_angles` (rad) and `motor_speeds` (rad/s), `tensions` (N) and
    their bounds, `time` (0 s), and `true_params`: the `RobotParams` of this episode's true robot
    (for logging; controllers must use `nominal_params` only).

    ## Starting State

    The mass at rest at the reference's start, cables taut at the static tensions, motors
    exerting the holding torques.

    ## Episode End

    Truncation at the end of the reference (duration / agent period steps). Termination when
    the mass leaves `params.workspace` or the state stops being finite.

    ## Arguments

    - `reference`: a name (`"step"`, `"circle"`, `"lemniscate"`, `"line"`, `"hold"`,
      `"random-<seed>"`), a `Reference`, or `"random"` for a new seeded random feasible path at
      every reset. `reset(options={"reference": ...})` overrides it for one episode.
    - `params`: the true robot (`RobotParams`, Table 1 by default); the base of the draws
      under `randomization`.
    - `nominal_params`: the robot as controllers know it (defaults to `params`); exposed as
      `env.unwrapped.nominal_params`. The observation's position and velocity are the forward
      kinematics of the encoder readings on this nominal robot, as a real controller computes them.
    - `sensors`: a `SensorConfig` (`cspr_gym.sensors`): encoder counts per revolution, the
      drive's speed estimate (filtered finite differences, cutoff in Hz), Gaussian angle (rad) and
      speed (rad/s) noise, measurement delay in control periods. Ideal by default.
    - `torque_delay`: control periods between a command and its action on the motors (default 0).
    - `disturbances`: a `DisturbanceConfig` (`cspr_gym.disturbances`): an impulse (N for s at a
      random time) and/or a gust (Ornstein-Uhlenbeck force, N and s) on the mass, drawn at every
      reset from `np_random`. None by default.
    - `randomization`: a `RandomizationConfig`: ranges of the true robot's mass, motor inertias,
      frictions, drum radii, anchors and cable stiffness, drawn at every reset from `np_random`.
    - `scenario`: a name of `cspr_gym.scenarios.SCENARIOS` (`nominal`, `realistic`,
      `randomized`, `randomized-dynamics`) that sets the six options above at once, e.g.
      `gym.make("CSPR-v0", scenario="realistic")` (and so rl-zoo's `env_kwargs`); passing it
      together with any of them is a `ValueError`.
    - `preview_steps`, `preview_stride`: future reference positions in the observation.
    - `frame_skip`: control periods (2 ms each) per agent step.
    - `substeps`: RK4 sub-steps per control period (default 1 rigid, 20 elastic cables).
    - `reward_weights`: a `RewardWeights`.
    - `render_mode`: `"rgb_array"` or `"human"` (matplotlib 3-D view, one frame per agent
      step; `metadata["render_fps"]` is 1 / agent period, so a video of the frames, e.g.
      Gymnasium's `RecordVideo`, plays in real time).

    ## Version History

    - v0: initial version.
    """

    # render_fps: one frame per agent step in real time at the default 2 ms; each env sets its own
    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 500}  # noqa: RUF012 (an instance variable in gym.Env)

    def __init__(
        self,
        reference: str | Reference = "circle",
        params: RobotParams | None = None,
        nominal_params: RobotParams | None = None,
        preview_steps: int = 0,
        preview_stride: int = 1,
        frame_skip: int = 1,
        substeps: int | None = None,
        reward_weights: RewardWeights | Mapping[str, float] | None = None,
        render_mode: str | None = None,
        sensors: SensorConfig | None = None,
        torque_delay: int = 0,
        disturbances: DisturbanceConfig | None = None,
        randomization: RandomizationConfig | None = None,
        scenario: str | None = None,
    ) -> None:
        if scenario is not None:  # a named world of cspr_gym.scenarios sets these six arguments
            world = {
                "params": params,
                "nominal_params": nominal_params,
                "sensors": sensors,
                "disturbances": disturbances,
                "randomization": randomization,
            }
            given = sorted(k for k, v in world.items() if v is not None) + (["torque_delay"] if torque_delay else [])
            if given:
                raise ValueError(f"scenario={scenario!r} sets {given}; pass either the scenario or these arguments")
            named = scenario_env_kwargs(scenario)
            params, nominal_params, sensors = named["params"], named["nominal_params"], named["sensors"]
            torque_delay, disturbances = named["torque_delay"], named["disturbances"]
            randomization = named["randomization"]
        self.scenario = scenario
        self.config = SimulationConfig(
            params=RobotParams() if params is None else params,
            nominal_params=nominal_params,
            preview_steps=preview_steps,
            preview_stride=preview_stride,
            frame_skip=frame_skip,
            substeps=substeps,
            reward_weights=reward_weights_from(reward_weights),
            sensors=SensorConfig() if sensors is None else sensors,
            torque_delay=torque_delay,
            disturbances=DisturbanceConfig() if disturbances is None else disturbances,
            randomization=randomization,
        )
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}")
        self.render_mode = render_mode
        self.default_reference = check_reference(reference, self.params)
        self._sim = Simulation(self.config, 1)
        self._tension_bounds = (self.params.tension_min, self.params.tension_max)
        limit = np.full(3, self.params.motor_torque_limit, dtype=np.float32)
        self.action_space = spaces.Box(-limit, limit, dtype=np.float32)
        high = self.config.observation_high
        self.observation_space = spaces.Box(-high, high, dtype=np.float32)
        self._renderer: Any = None
        self._trace: list[NDArray[np.float64]] = []
        # one rendered frame per agent step: a video at this rate plays in real time
        self.metadata = {**type(self).metadata, "render_fps": 1.0 / self.dt}
        self._time = 0.0

    # --- what users and controllers may read (and ConfigView's params, nominal_params, ...) --
    @property
    def reference(self) -> Reference | None:
        """The reference of the current episode."""
        return self._sim.references[0]

    @property
    def state(self) -> NDArray[np.float64]:
        """A copy of the simulated robot's true 12-state ``[p, ṗ, θ, θ̇]`` (m, m/s, rad, rad/s),
        for tests and logging: a controller sees the observation only."""
        return self._sim.state[0].copy()

    @property
    def encoder_angles(self) -> NDArray[np.float64] | None:
        """A copy of the encoders' angle readings (rad) in the current observation (before its
        float32 rounding); None with ideal sensors, whose readings are the true angles."""
        sensors = self._sim.sensors
        return None if sensors is None else sensors.angles[0].copy()

    # --- Gymnasium API ---------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[NDArray[np.float32], dict[str, Any]]:
        """Start an episode (Gymnasium API)."""
        super().reset(seed=seed)
        check_options(options, ("reference",))
        chosen = episode_reference(self.default_reference, options, self.np_random, self.params)
        self._sim.reset_robot(0, chosen, self.np_random)
        self._trace = [self._sim.state[0, :3].copy()]
        self._time = 0.0
        obs = self._sim.observe()[0]
        info = reset_info(self._sim, 0)
        if self.render_mode == "human":
            self.render()
        return obs, info

    def step(
        self, action: NDArray[np.float32]
    ) -> tuple[NDArray[np.float32], SupportsFloat, bool, bool, dict[str, Any]]:
        """Advance one agent step (Gymnasium API)."""
        sim = self._sim
        if sim.references[0] is None:
            raise RuntimeError("call reset() before step()")
        if sim.one_call and type(action) is np.ndarray and action.shape == (3,):
            returns = sim.step_one(action)
        else:
            if np.shape(action) != (3,):
                raise ValueError(f"action must be motor torques of shape (3,) (N·m), got shape {np.shape(action)}")
            if sim.one_call:
                returns = sim.step_one(action)
            else:
                result = sim.step(action)
                returns = result.returns(sim.observe()[0], 0, self._tension_bounds)
        self._time = returns[4]["time"]
        if self.render_mode is not None:
            self._trace.append(sim.state[0, :3].copy())
            if self.render_mode == "human":
                self.render()
        return returns

    def render(self) -> NDArray[np.uint8] | None:
        """Render the current frame (Gymnasium API)."""
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array' or 'human'")
            return None
        from cspr_gym.render import Renderer

        if self._renderer is None:
            self._renderer = Renderer(self.params, human=self.render_mode == "human")
        ref = self.reference
        frame = self._renderer.draw(
            position=self._sim.state[0, :3],
            tensions=self._sim.tensions[0],
            path=None if ref is None else ref.path.vertices,
            reference_position=self._sim.reference_now()[0, :3],
            trace=np.asarray(self._trace),
            time=self._time,
        )
        return frame if self.render_mode == "rgb_array" else None

    def close(self) -> None:
        """Release the renderer."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_renderer"] = None  # a matplotlib figure is not picklable; it is rebuilt on demand
        return state
