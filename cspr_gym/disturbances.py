"""What the world does to the robot: external forces on the mass and the spread of the true robot.

* :class:`DisturbanceConfig`: a seeded external force on the mass (N), drawn at every reset from
  the env's ``np_random`` and applied at the control period (zero-order hold) through the
  ``forces`` input of :func:`cspr_gym.physics.step_batch`. Two parts, each optional:

  - :class:`ImpulseDisturbance`: a constant force of ``magnitude`` N for ``duration`` s (a push,
    a bump), starting at a time drawn uniformly from ``start_window``, in a fixed or a random
    direction;
  - :class:`GustDisturbance`: a smoothly varying random force, each axis a stationary first-order
    low-pass filtered white noise (Ornstein-Uhlenbeck) with standard deviation ``std`` N and
    correlation time ``correlation_time`` s, around a steady ``mean`` (N).

* :class:`RandomizationConfig`: domain randomization, the ranges from which the true robot's
  parameters are drawn (uniformly, independently per motor and per coordinate) at every reset;
  :func:`randomize_params` draws one robot.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from cspr_gym.params import RobotParams, Vec3, check_finite, check_non_negative, check_positive

FloatArray = NDArray[np.float64]
Range = tuple[float, float]


def _vector(name: str, value: object) -> FloatArray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be three finite numbers (x, y, z), got {value!r}")
    return arr


def _range(name: str, value: object, minimum: float = -math.inf, strict: bool = False) -> None:
    """``value`` must be (lo, hi), finite, lo <= hi, lo >= minimum (> minimum when strict)."""
    if not (isinstance(value, tuple) and len(value) == 2):
        raise ValueError(f"{name} must be a (low, high) pair, got {value!r}")
    lo, hi = value
    check_finite(f"{name}[0]", lo)
    check_finite(f"{name}[1]", hi)
    if lo > hi:
        raise ValueError(f"{name} must have low <= high, got {value!r}")
    if lo < minimum or (strict and lo <= minimum):
        raise ValueError(f"{name} must lie {'>' if strict else '>='} {minimum}, got {value!r}")


# =========================================================================================
# External force on the mass
# =========================================================================================


@dataclass(frozen=True)
class ImpulseDisturbance:
    """A constant force of ``magnitude`` (N) for ``duration`` (s), rounded to whole control periods."""

    #: Size of the force (N).
    magnitude: float
    #: How long it acts (s); at least one control period.
    duration: float
    #: Episode time window (s) from which the start is drawn uniformly; (t0, t0) for a fixed start.
    start_window: Range = (1.0, 5.0)
    #: Direction (normalized here); ``None``: uniformly random on the unit sphere at each reset.
    direction: Vec3 | None = None

    def __post_init__(self) -> None:
        check_non_negative("impulse.magnitude", self.magnitude)
        check_positive("impulse.duration", self.duration)
        _range("impulse.start_window", self.start_window, minimum=0.0)
        if self.direction is not None:
            d = _vector("impulse.direction", self.direction)
            if np.linalg.norm(d) < 1e-12:
                raise ValueError(f"impulse.direction must be a non-zero vector, got {self.direction!r}")


@dataclass(frozen=True)
class GustDisturbance:
    """A random force, per axis an Ornstein-Uhlenbeck process: stationary, std ``std``, correlation time τ."""

    #: Standard deviation of each axis of the random part (N).
    std: float
    #: Correlation time τ of the first-order filter (s); the force changes over about τ.
    correlation_time: float
    #: Steady part of the force (N), e.g. a constant draught.
    mean: Vec3 = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        check_non_negative("gust.std", self.std)
        check_positive("gust.correlation_time", self.correlation_time)
        _vector("gust.mean", self.mean)


@dataclass(frozen=True)
class DisturbanceConfig:
    """External force on the mass: an optional impulse plus an optional gust (none by default)."""

    impulse: ImpulseDisturbance | None = None
    gust: GustDisturbance | None = None

    def __post_init__(self) -> None:
        if self.impulse is not None and not isinstance(self.impulse, ImpulseDisturbance):
            raise ValueError(f"disturbances.impulse must be an ImpulseDisturbance, got {type(self.impulse).__name__}")
        if self.gust is not None and not isinstance(self.gust, GustDisturbance):
            raise ValueError(f"disturbances.gust must be a GustDisturbance, got {type(self.gust).__name__}")

    @property
    def active(self) -> bool:
        """True when some external force is applied."""
        return self.impulse is not None or self.gust is not None


def force_profile(
    config: DisturbanceConfig, n_periods: int, control_period: float, rng: np.random.Generator
) -> FloatArray:
    """External force (N) in each of ``n_periods`` control periods, (n_periods, 3), drawn from ``rng``.

    Draws, in this order: the impulse's start and (if random) direction, then the gust's noise.
    """
    if n_periods < 1:
        raise ValueError(f"n_periods must be >= 1, got {n_periods}")
    check_positive("control_period", control_period)
    force = np.zeros((n_periods, 3))
    imp = config.impulse
    if imp is not None:
        t0 = float(rng.uniform(*imp.start_window)) if imp.start_window[0] < imp.start_window[1] else imp.start_window[0]
        if imp.direction is None:
            direction = rng.normal(size=3)
        else:
            direction = np.asarray(imp.direction, dtype=np.float64)
        direction = direction / np.linalg.norm(direction)
        start = round(t0 / control_period)
        stop = start + max(round(imp.duration / control_period), 1)
        force[start:stop] += imp.magnitude * direction
    gust = config.gust
    if gust is not None:
        a = math.exp(-control_period / gust.correlation_time)
        from scipy.signal import lfilter  # scipy.signal takes seconds to import: only where gusts are drawn

        white = rng.normal(size=(n_periods, 3))
        white[1:] *= gust.std * math.sqrt(1.0 - a * a)
        white[0] *= gust.std  # start in the stationary distribution
        force += np.asarray(lfilter([1.0], [1.0, -a], white, axis=0), dtype=np.float64) + np.asarray(gust.mean)
    return force


class ForceProfiles:
    """The external-force tables of N robots, one row per control period of the episode."""

    def __init__(self, config: DisturbanceConfig, num_envs: int, control_period: float) -> None:
        self.config = config
        self.control_period = control_period
        self._table = np.zeros((num_envs, 1, 3))

    def reset_robot(self, i: int, n_periods: int, rng: np.random.Generator | None) -> None:
        """Draw robot i's force for an episode of ``n_periods`` control periods (zero after it)."""
        if rng is None:
            raise ValueError("disturbances need a random generator: pass rng (the env's np_random) at reset")
        profile = force_profile(self.config, n_periods, self.control_period, rng)
        if self._table.shape[1] < n_periods + 1:
            grown = np.zeros((self._table.shape[0], n_periods + 1, 3))
            grown[:, : self._table.shape[1]] = self._table
            self._table = grown
        self._table[i] = 0.0
        self._table[i, :n_periods] = profile

    def at(self, period: NDArray[np.int64]) -> FloatArray:
        """Force (N) on each robot in its control period ``period`` (N,), counted from its reset."""
        index = np.minimum(period, self._table.shape[1] - 1)
        return np.asarray(self._table[np.arange(self._table.shape[0]), index], dtype=np.float64)


# =========================================================================================
# Domain randomization of the true robot
# =========================================================================================


@dataclass(frozen=True)
class RandomizationConfig:
    """Ranges of the true robot drawn at every reset, uniformly; ``None`` keeps the base value.

    Factors multiply the base robot's value (``SimulationConfig.params``); frictions are absolute.
    Per-motor quantities are drawn independently for each motor, anchor offsets for each
    coordinate of each anchor. The encoders are zeroed at ``home_position`` on the drawn robot.
    """

    #: Factor on the mass (payload) (-).
    mass_scale: Range | None = None
    #: Factor on each motor's inertia J_i (-).
    motor_inertia_scale: Range | None = None
    #: Viscous friction f_v,i of each motor (N·m·s/rad).
    viscous_friction: Range | None = None
    #: Coulomb friction torque of each motor (N·m).
    coulomb_friction: Range | None = None
    #: Factor on each drum radius r_i (-).
    drum_radius_scale: Range | None = None
    #: Each anchor coordinate is offset by a draw from [-anchor_offset, anchor_offset] (m).
    anchor_offset: float = 0.0
    #: Factor on the cable stiffness and damping (elastic cables only) (-).
    cable_stiffness_scale: Range | None = None

    def __post_init__(self) -> None:
        for name in ("mass_scale", "motor_inertia_scale", "drum_radius_scale", "cable_stiffness_scale"):
            value = getattr(self, name)
            if value is not None:
                _range(f"randomization.{name}", value, minimum=0.0, strict=True)
        for name in ("viscous_friction", "coulomb_friction"):
            value = getattr(self, name)
            if value is not None:
                _range(f"randomization.{name}", value, minimum=0.0)
        check_non_negative("randomization.anchor_offset", self.anchor_offset)


def randomize_params(base: RobotParams, config: RandomizationConfig, rng: np.random.Generator) -> RobotParams:
    """One true robot drawn from ``config``'s ranges around ``base`` (validated like any RobotParams).

    Draws, in this order and only for the ranges that are set: mass, inertias, viscous and
    Coulomb frictions, drum radii, anchors, cable stiffness.
    """
    changes: dict[str, object] = {}

    def per_motor(values: Vec3, bounds: Range, scale: bool) -> Vec3:
        draw = rng.uniform(bounds[0], bounds[1], 3)
        out = np.asarray(values) * draw if scale else draw
        return (float(out[0]), float(out[1]), float(out[2]))

    if config.mass_scale is not None:
        changes["mass"] = base.mass * float(rng.uniform(*config.mass_scale))
    if config.motor_inertia_scale is not None:
        changes["motor_inertia"] = per_motor(base.motor_inertia, config.motor_inertia_scale, True)
    if config.viscous_friction is not None:
        changes["viscous_friction"] = per_motor(base.viscous_friction, config.viscous_friction, False)
    if config.coulomb_friction is not None:
        changes["coulomb_friction"] = per_motor(base.coulomb_friction, config.coulomb_friction, False)
    if config.drum_radius_scale is not None:
        changes["drum_radius"] = per_motor(base.drum_radius, config.drum_radius_scale, True)
    if config.anchor_offset > 0.0:
        anchors = base.anchor_array + rng.uniform(-config.anchor_offset, config.anchor_offset, (3, 3))
        changes["anchors"] = tuple((float(a[0]), float(a[1]), float(a[2])) for a in anchors)
    if config.cable_stiffness_scale is not None:
        factor = float(rng.uniform(*config.cable_stiffness_scale))
        changes["cable_stiffness"] = base.cable_stiffness * factor
        changes["cable_damping"] = base.cable_damping * factor
    return base.replace(**changes) if changes else base
