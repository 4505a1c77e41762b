"""Named scenarios: the one place that says which world a controller is evaluated or trained in.

A :class:`Scenario` is a set of ``CSPREnv`` / ``SimulationConfig`` options: the true robot, the
nominal robot the controllers are built from, the sensors, the torque delay, the disturbances
and the domain randomization. Evaluation, training and the leaderboard build their envs through
:func:`scenario_env_kwargs` or :func:`make_env`, so they agree; a new scenario is one more entry
in :data:`SCENARIOS`.

* ``nominal``: the paper's ideal robot (Table 1): rigid cables, exact encoders, no friction
  beyond f_v, no delay, no disturbance; controllers know it exactly. Bit-identical to the plain
  ``CSPR-v0``.
* ``realistic``: what a lab robot of this size does to a controller built from Table 1. The
  values and the reasons are in :data:`REALISTIC_REASONS` and in docs/scenarios.md.
* ``randomized``: ``realistic`` with the true robot drawn at every reset from ranges that contain
  the ``realistic`` robot (domain randomization for RL training).
* ``randomized-dynamics``: ``randomized`` with the kinematics exact (drum radii and anchors as in
  Table 1, as ``realistic`` has them): the dynamics drawn at every reset, for training agents whose
  lever is below the millimetre errors that calibration errors cause (docs/rl.md).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym

from cspr_gym import ENV_ID
from cspr_gym.config import SimulationConfig
from cspr_gym.disturbances import DisturbanceConfig, GustDisturbance, ImpulseDisturbance, RandomizationConfig
from cspr_gym.params import RobotParams
from cspr_gym.references import Reference
from cspr_gym.sensors import SensorConfig


@dataclass(frozen=True)
class Scenario:
    """A named world: the options of ``CSPREnv`` that are not about the task or the agent."""

    #: Short name, the key in :data:`SCENARIOS`.
    name: str
    #: One line for tables and ``--help``.
    description: str
    #: The true robot (the base of the draws under ``randomization``).
    params: RobotParams = field(default_factory=RobotParams)
    #: The robot as controllers know it.
    nominal_params: RobotParams = field(default_factory=RobotParams)
    sensors: SensorConfig = field(default_factory=SensorConfig)
    #: Control periods between a torque command and its action.
    torque_delay: int = 0
    disturbances: DisturbanceConfig = field(default_factory=DisturbanceConfig)
    randomization: RandomizationConfig | None = None

    def __post_init__(self) -> None:
        # SimulationConfig validates every field (types, torque_delay >= 0), once, here.
        SimulationConfig(**self.env_kwargs())

    def env_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of ``CSPREnv`` (and of ``SimulationConfig``) for this scenario."""
        return {
            "params": self.params,
            "nominal_params": self.nominal_params,
            "sensors": self.sensors,
            "torque_delay": self.torque_delay,
            "disturbances": self.disturbances,
            "randomization": self.randomization,
        }

    @property
    def stochastic(self) -> bool:
        """True if the env's seed changes the episode: sensor noise, disturbances or randomization."""
        noise = self.sensors.angle_noise_std > 0.0 or self.sensors.speed_noise_std > 0.0
        return noise or self.disturbances.active or self.randomization is not None

    def simulation_config(self, **changes: Any) -> SimulationConfig:
        """The ``SimulationConfig`` of this scenario with ``changes`` (e.g. ``frame_skip``) applied."""
        return SimulationConfig(**{**self.env_kwargs(), **changes})

    def replace(self, **changes: Any) -> Scenario:
        """A copy with ``changes`` applied (validated again)."""
        return dataclasses.replace(self, **changes)


# --- the realistic robot ------------------------------------------------------------------

_PAPER = RobotParams()

#: Value and reason of each departure of ``realistic`` from the paper's robot.
REALISTIC_REASONS: dict[str, tuple[str, str]] = {
    "payload": (
        "mass 3.528 kg = 1.2 × 2.94 kg; controllers keep 2.94 kg",
        "a tool or load of 0.59 kg that nobody told the controller about; the static tensions rise by 20 %",
    ),
    "coulomb_friction": (
        "0.025 N·m per motor, smoothed as C·tanh(θ̇/0.5 rad/s)",
        "J = 2.6e-5 kg·m² is the rotor of a 400 W servo (rated 1.27 N·m): 2 % of rated torque, "
        "2.5-3.6 % of the 0.7-1.0 N·m holding torques (0.7 N of cable tension)",
    ),
    "viscous_friction": (
        "1.5e-4 N·m·s/rad per motor (5 × Table 1's 3e-5)",
        "drum bearings, pulleys and cable bending on top of the rotor's damping: 3.4e-3 N·m at the "
        "circle's 23 rad/s peak drum speed",
    ),
    "encoders": (
        "2^16 counts/rev (9.6e-5 rad, 3.5 µm of cable per count)",
        "a 16-bit encoder, mid-range of the 2^14-2^18 of servo drives of this class",
    ),
    "speed_estimate": (
        "filtered finite differences of the counts, first-order low-pass at 50 Hz",
        "drives estimate speed from the encoder: the raw difference at 2 ms has a 0.048 rad/s "
        "(1.7 mm/s of cable) resolution; a 50 Hz filter (3.2 ms time constant) smooths it and "
        "attenuates the cable stretch the drum angles carry (at 100 Hz the MPC diverges)",
    ),
    "measurement_delay": (
        "1 control period (2 ms)",
        "fieldbus (EtherCAT/CANopen) cycle plus computation: readings reach the controller one cycle late",
    ),
    "cables": (
        "elastic, 2e5 N/m and 50 N·s/m (20 RK4 sub-steps)",
        "about 1.3 m of 2 mm steel wire rope or 3 mm Dyneema, EA ≈ 2.6e5 N; the drum-cable mode "
        "sqrt(k·r²/J) is at 500 Hz, damping ratio 0.4",
    ),
    "disturbance": (
        "gust: 0.3 N per axis, correlation time 0.5 s; impulse: 3 N for 0.1 s at a random time in "
        "[1, 4] s, random direction",
        "draughts and cable/hose drag of about 1 % of the payload's 35 N weight, and a light bump "
        "(0.3 N·s, a hand or a snagged cable)",
    ),
}

_REALISTIC_PARAMS = _PAPER.replace(
    mass=1.2 * _PAPER.mass,
    viscous_friction=(1.5e-4, 1.5e-4, 1.5e-4),
    coulomb_friction=(0.025, 0.025, 0.025),
    coulomb_velocity_scale=0.5,
    cable_model="elastic",
    cable_stiffness=2e5,
    cable_damping=50.0,
)
_REALISTIC_SENSORS = SensorConfig(encoder_counts=2**16, speed_filter_cutoff=50.0, delay=1)
_REALISTIC_DISTURBANCES = DisturbanceConfig(
    impulse=ImpulseDisturbance(magnitude=3.0, duration=0.1, start_window=(1.0, 4.0)),
    gust=GustDisturbance(std=0.3, correlation_time=0.5),
)
#: Ranges of ``randomized``; each contains the ``realistic`` value (in brackets).
RANDOMIZED_RANGES = RandomizationConfig(
    mass_scale=(0.9, 1.4),  # [1.2] × 2.94 kg
    motor_inertia_scale=(0.8, 1.25),  # [1] × 2.6e-5 kg·m²
    viscous_friction=(3e-5, 3e-4),  # [1.5e-4] N·m·s/rad
    coulomb_friction=(0.0, 0.05),  # [0.025] N·m
    drum_radius_scale=(0.99, 1.01),  # [1] × 36 mm: cable winding on the drum
    anchor_offset=0.005,  # [0] m: frame built and measured to ±5 mm
    cable_stiffness_scale=(1.0, 2.5),  # [1] × 2e5 N/m; softer destabilizes encoder-speed feedback
)
#: Ranges of ``randomized-dynamics``: ``randomized``'s dynamics, the kinematics exact as in ``realistic``
#: (±1 % of drum radius puts the pose mm off after a 0.3 m change of cable length, ten times the
#: cables' stretch, the error that separates the best controllers on the smooth realistic paths).
DYNAMICS_RANGES = dataclasses.replace(RANDOMIZED_RANGES, drum_radius_scale=None, anchor_offset=0.0)

_RANDOMIZED = Scenario(
    name="randomized",
    description="realistic with the true robot drawn at every reset (domain randomization)",
    params=_REALISTIC_PARAMS.replace(mass=_PAPER.mass, viscous_friction=_PAPER.viscous_friction),
    sensors=_REALISTIC_SENSORS,
    disturbances=_REALISTIC_DISTURBANCES,
    randomization=RANDOMIZED_RANGES,
)

#: Every named scenario: add a new one here.
SCENARIOS: dict[str, Scenario] = {
    s.name: s
    for s in (
        Scenario(
            name="nominal",
            description="the paper's ideal robot, known exactly to the controllers",
        ),
        Scenario(
            name="realistic",
            description="+20 % unknown payload, friction, 16-bit encoders, 2 ms delay, elastic cables, disturbances",
            params=_REALISTIC_PARAMS,
            sensors=_REALISTIC_SENSORS,
            disturbances=_REALISTIC_DISTURBANCES,
        ),
        _RANDOMIZED,
        dataclasses.replace(
            _RANDOMIZED,
            name="randomized-dynamics",
            description="randomized with the kinematics exact: drum radii and anchors as realistic has them",
            randomization=DYNAMICS_RANGES,
        ),
    )
}


def get_scenario(scenario: str | Scenario) -> Scenario:
    """The scenario called ``scenario`` (a :class:`Scenario` is returned as it is)."""
    if isinstance(scenario, Scenario):
        return scenario
    if isinstance(scenario, str) and scenario in SCENARIOS:
        return SCENARIOS[scenario]
    raise ValueError(f"unknown scenario {scenario!r}; expected one of {sorted(SCENARIOS)}")


def scenario_env_kwargs(scenario: str | Scenario) -> dict[str, Any]:
    """``CSPREnv`` keyword arguments of a scenario, e.g. ``gym.make("CSPR-v0", **scenario_env_kwargs("realistic"))``."""
    return get_scenario(scenario).env_kwargs()


def make_env(reference: str | Reference = "circle", scenario: str | Scenario = "nominal", **overrides: Any) -> gym.Env:
    """``gym.make("CSPR-v0")`` in a scenario; ``overrides`` are further ``CSPREnv`` arguments.

    An override replaces the scenario's value of the same argument (e.g. ``params=...``).
    """
    return gym.make(ENV_ID, reference=reference, **{**scenario_env_kwargs(scenario), **overrides})
