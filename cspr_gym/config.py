"""Configuration of a simulated world: :class:`SimulationConfig` and :class:`RewardWeights`.

Typed, frozen and validated where they are built. The env (``cspr_gym.envs``) runs a
:class:`SimulationConfig`; scenarios (``cspr_gym.scenarios``) are named sets of its options, so
both build on this module and neither imports the other.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields

import numpy as np
from numpy.typing import NDArray

from cspr_gym.disturbances import DisturbanceConfig, RandomizationConfig
from cspr_gym.params import RobotParams
from cspr_gym.sensors import SensorConfig, check_count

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


def column_slices(*blocks: tuple[str, int]) -> dict[str, slice]:
    """Name → slice of consecutive blocks of the given sizes (a flat array's columns)."""
    out: dict[str, slice] = {}
    start = 0
    for name, size in blocks:
        out[name] = slice(start, start + size)
        start += size
    return out


#: The largest reward weight: with it the reward terms stay far from float64's overflow for any
#: finite state (tracking errors of metres, violations of kN, torque changes of N·m).
MAX_REWARD_WEIGHT = 1e12


@dataclass(frozen=True)
class RewardWeights:
    """Weights of the reward r = -(w_tracking·|e| + w_tension·Σ violation + w_torque_change·|ΔC|²).

    ``|e|`` is the tracking error (m), the violation is how far each tension lies outside
    [T_min, T_max] (N), ``ΔC`` the change of the commanded torques since the last step (N·m);
    see :func:`cspr_gym.envs.kernels.reward` (which also gives a non-finite state -1000).
    """

    tracking: float = 10.0
    tension: float = 0.01
    torque_change: float = 1.0

    def __post_init__(self) -> None:
        for name in ("tracking", "tension", "torque_change"):
            v = getattr(self, name)
            number = isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)
            if not (number and math.isfinite(v) and 0.0 <= v <= MAX_REWARD_WEIGHT):
                raise ValueError(
                    f"reward weight {name} must be a number in [0, {MAX_REWARD_WEIGHT:g}] (larger ones let the "
                    f"reward overflow to -inf), got {v!r}"
                )


def reward_weights_from(value: RewardWeights | Mapping[str, float] | None) -> RewardWeights:
    """``value`` as :class:`RewardWeights`: None gives the defaults, a mapping of its fields (as in
    an rl-zoo YAML's ``env_kwargs``) the weights it names over the defaults."""
    if value is None:
        return RewardWeights()
    if isinstance(value, RewardWeights):
        return value
    if isinstance(value, Mapping):
        known = {f.name for f in fields(RewardWeights)}
        unknown = sorted(str(k) for k in value if k not in known)
        if unknown:
            raise ValueError(f"reward_weights has unknown key(s) {unknown}; expected some of {sorted(known)}")
        return RewardWeights(**value)
    raise ValueError(f"reward_weights must be a RewardWeights or a mapping of its fields, got {value!r}")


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
        if self.randomization is not None:
            self._check_anchor_offset(self.randomization.anchor_offset)

    def _check_anchor_offset(self, offset: float) -> None:
        """ValueError if a drawn anchor could lie at or below the workspace's top (a robot that the
        draw at some reset could not build), so the error comes now rather than at some seed."""
        lowest = float(self.params.anchor_array[:, 2].min()) - offset
        if offset > 0.0 and lowest < self.params.workspace_z_max:
            room = float(self.params.anchor_array[:, 2].min()) - self.params.workspace_z_max
            raise ValueError(
                f"randomization.anchor_offset={offset!r} m can move an anchor down to z = {lowest:g} m, "
                f"below the workspace's top workspace_z_max = {self.params.workspace_z_max:g} m; "
                f"expected an offset of at most {room:g} m"
            )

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
        return column_slices(*blocks)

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
