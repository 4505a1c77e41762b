"""What the controller sees: the motor encoders, as a servo drive reads them.

The controller of the real robot knows the motor angles from the encoders and a speed estimate
computed by the drive; the pose of the mass comes from them through forward kinematics of the
*nominal* robot (:func:`cspr_gym.physics.encoder_pose_batch`). :class:`SensorConfig` selects
what separates that reading from the true motor state, every option off by default (the ideal
encoders of the paper):

* quantization: an encoder with ``encoder_counts`` counts per revolution reads
  ``θ_m = q·round(θ/q)`` with the count size ``q = 2π/encoder_counts`` (rad);
* measurement noise: Gaussian, ``angle_noise_std`` (rad) added to the angle before it is
  quantized (so the reading stays on the count grid), ``speed_noise_std`` (rad/s) added to the
  speed reading;
* speed estimation: with ``speed_filter_cutoff`` = f_c (Hz) the speed is not measured but
  estimated the way a drive does it, the finite difference of two successive angle readings
  low-passed by a first-order filter, ``ω̂_k = ω̂_{k-1} + α·((θ_m,k - θ_m,k-1)/T_s - ω̂_{k-1})``
  with ``α = 1 - exp(-2π·f_c·T_s)`` (exact discretization of ``1/(1 + s/(2π·f_c))`` for a
  piecewise-constant input); ``inf`` gives the raw finite difference;
* delay: the reading reaches the controller ``delay`` control periods after it was taken.

Everything is sampled at the control period T_s (also with ``frame_skip`` > 1). Noise is drawn
from one generator per robot, seeded at reset from the env's ``np_random``.

:class:`DelayLine` is the first-in-first-out buffer used for the measurement delay here and for
the torque delay of the actuators (``SimulationConfig.torque_delay``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from cspr_gym.params import check_non_negative, check_positive

FloatArray = NDArray[np.float64]


def check_count(name: str, value: object, minimum: int) -> int:
    """``value`` as an int >= ``minimum``; ValueError naming ``name`` otherwise (bools are refused)."""
    if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


@dataclass(frozen=True)
class SensorConfig:
    """The motor encoders and the drive's speed estimate (all off by default: ideal sensors)."""

    #: Encoder counts per motor revolution; ``None``: the exact angle (no quantization).
    encoder_counts: int | None = None
    #: Cutoff (Hz) of the drive's speed estimate from filtered finite differences of the angle
    #: readings; ``None``: the exact motor speed is read; ``math.inf``: raw finite differences.
    speed_filter_cutoff: float | None = None
    #: Standard deviation of Gaussian noise on each angle reading, before quantization (rad).
    angle_noise_std: float = 0.0
    #: Standard deviation of Gaussian noise on each speed reading (rad/s).
    speed_noise_std: float = 0.0
    #: Measurement delay: the controller sees the reading taken this many control periods ago.
    delay: int = 0

    def __post_init__(self) -> None:
        if self.encoder_counts is not None:
            check_count("sensors.encoder_counts", self.encoder_counts, 1)
        if self.speed_filter_cutoff is not None:
            cutoff = self.speed_filter_cutoff
            if not (isinstance(cutoff, (int, float)) and not isinstance(cutoff, bool) and cutoff > 0.0):
                raise ValueError(f"sensors.speed_filter_cutoff must be a frequency > 0 (Hz) or None, got {cutoff!r}")
        check_non_negative("sensors.angle_noise_std", self.angle_noise_std)
        check_non_negative("sensors.speed_noise_std", self.speed_noise_std)
        check_count("sensors.delay", self.delay, 0)

    @property
    def ideal(self) -> bool:
        """True when the controller reads the exact motor state (every option off)."""
        return (
            self.encoder_counts is None
            and self.speed_filter_cutoff is None
            and self.angle_noise_std == 0.0
            and self.speed_noise_std == 0.0
            and self.delay == 0
        )

    @property
    def noisy(self) -> bool:
        """True when readings carry random noise (a generator per robot is needed)."""
        return self.angle_noise_std > 0.0 or self.speed_noise_std > 0.0

    @property
    def count_size(self) -> float | None:
        """Angle of one encoder count, 2π/encoder_counts (rad); ``None`` without quantization."""
        return None if self.encoder_counts is None else 2.0 * math.pi / self.encoder_counts

    def filter_gain(self, control_period: float) -> float | None:
        """α = 1 - exp(-2π·f_c·T_s) of the speed estimate at period ``control_period`` (s)."""
        if self.speed_filter_cutoff is None:
            return None
        check_positive("control_period", control_period)
        return 1.0 - math.exp(-2.0 * math.pi * self.speed_filter_cutoff * control_period)


class DelayLine:
    """Per-robot FIFO of rows of ``width`` numbers: a row pushed now comes out ``delay`` pushes later."""

    def __init__(self, num_envs: int, width: int, delay: int) -> None:
        check_count("delay", delay, 0)
        self.delay = delay
        self._buffer = np.zeros((num_envs, delay + 1, width))
        self._head = 0

    def fill(self, i: int, value: FloatArray) -> None:
        """Robot i's whole history is ``value`` (at reset: the robot was at rest before)."""
        self._buffer[i, :] = value

    def push(self, values: FloatArray) -> FloatArray:
        """Store ``values`` (N, width) and return the rows pushed ``delay`` pushes ago (a copy)."""
        self._buffer[:, self._head] = values
        self._head = (self._head + 1) % self._buffer.shape[1]
        return self._buffer[:, self._head].copy()


class EncoderSensors:
    """The encoders and speed estimates of N robots (see the module docstring).

    :meth:`measure` takes one reading of every robot per control period; ``angles`` and
    ``speeds`` hold what the controllers see now (after the delay).
    """

    def __init__(self, config: SensorConfig, num_envs: int, control_period: float) -> None:
        self.config = config
        self.control_period = control_period
        self._count = config.count_size
        self._alpha = config.filter_gain(control_period)
        self._previous = np.zeros((num_envs, 3))  # last angle reading, for the finite difference
        self._estimate = np.zeros((num_envs, 3))  # the drive's filtered speed estimate
        self._line = DelayLine(num_envs, 6, config.delay)
        self._rngs: list[np.random.Generator | None] = [None] * num_envs
        #: Motor angles the controllers see now (rad), (N, 3).
        self.angles = np.zeros((num_envs, 3))
        #: Motor speeds the controllers see now (rad/s), (N, 3).
        self.speeds = np.zeros((num_envs, 3))

    def _noise(self, std: float, rows: range | list[int]) -> FloatArray | float:
        if std == 0.0:
            return 0.0
        out = np.empty((len(rows), 3))
        for k, i in enumerate(rows):
            rng = self._rngs[i]
            assert rng is not None  # set in reset_robot
            out[k] = rng.normal(0.0, std, 3)
        return out

    def _read_angles(self, angles: FloatArray, rows: range | list[int]) -> FloatArray:
        raw = angles + self._noise(self.config.angle_noise_std, rows)
        if self._count is None:
            return np.array(raw, dtype=np.float64)
        return np.asarray(self._count * np.round(raw / self._count), dtype=np.float64)

    def reset_robot(self, i: int, angles: FloatArray, speeds: FloatArray, rng: np.random.Generator | None) -> None:
        """Robot i at rest with true ``angles`` (rad) and ``speeds`` (rad/s) since forever."""
        if self.config.noisy:
            if rng is None:
                raise ValueError("sensor noise needs a random generator: pass rng (the env's np_random) at reset")
            self._rngs[i] = np.random.default_rng(int(rng.integers(2**63 - 1)))
        reading = self._read_angles(np.asarray(angles, dtype=np.float64)[None], [i])[0]
        self._previous[i] = reading
        self._estimate[i] = speeds
        speed = speeds + self._noise(self.config.speed_noise_std, [i])
        self._line.fill(i, np.concatenate([reading, np.reshape(speed, 3)]))
        self.angles[i] = reading
        self.speeds[i] = speed

    def measure(self, angles: FloatArray, speeds: FloatArray) -> None:
        """One reading of every robot's true motor ``angles`` (rad) and ``speeds`` (rad/s), (N, 3)."""
        rows = range(angles.shape[0])
        reading = self._read_angles(angles, rows)
        if self._alpha is None:
            speed = np.array(speeds, dtype=np.float64)
        else:
            difference = (reading - self._previous) / self.control_period
            self._estimate += self._alpha * (difference - self._estimate)
            speed = self._estimate.copy()
        self._previous = reading
        speed = speed + self._noise(self.config.speed_noise_std, rows)
        seen = self._line.push(np.concatenate([reading, speed], axis=1))
        self.angles = seen[:, :3]
        self.speeds = seen[:, 3:]
