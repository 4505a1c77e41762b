"""A limit on how fast a commanded tension may fall, for the cable–drum ringing of elastic cables.

Every controller here plans its tensions on the rigid model (Eq. 1) and turns them into motor
torques by Eq. 15. On elastic cables the drum and its cable form an oscillator the rigid model
lacks: the drum's inertia J on the cable's stiffness k and damping c through the drum radius r
(the mass, ~100 times heavier than J/r², stands still on its time scale), with

    ω = r·sqrt(k/J),   ζ = c·r/(2·sqrt(k·J)),   M = exp(-π·ζ/sqrt(1 - ζ²))   (ζ < 1)

M the oscillator's step overshoot. A command that drops a tension by ΔT within one control period
rings M·ΔT below its new value. The paper's robot with the ``realistic`` scenario's cables
(k = 2e5 N/m, c = 50 N·s/m) has ω = 3.2 krad/s, ζ = 0.39, M = 0.26: the first command of the 1 m
step drops cable 3 from its static 34 N to T_min = 5 N and the cable goes slack.

The limit, per cable and control period (T(-1) the static tensions of the start pose, Eq. 1 on the
nominal model, within [T_min, T_max]):

    T(k) >= T_min + ρ·(T(k-1) - T_min),   0 <= ρ < 1,

a fall of at most (1 - ρ)·(T(k-1) - T_min). With T(k) at that floor the ringing's trough is
T_min + (ρ - M·(1 - ρ))·(T(k-1) - T_min), at or above T_min for **ρ >= M/(1 + M)**
(:func:`fall_ratio`). ρ = 0 is no limit. The limit never raises a command above T_max (T(k-1) is
within the bounds) and only acts while a tension falls fast towards T_min; rises are left alone
(their ringing overshoots by M·ΔT, and no path of the leaderboard needs the plant near
T_max = 200 N but ``top-dwell``, whose excess is its own need). docs/controllers.md has the
choice of ρ and its measurements.

:func:`fall_floor` is the one formula, compiled, called by the MPC's QP step (an input-rate bound
in its box) and by :class:`TensionFallLimit` (the supervisor's blend).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from cspr_gym import physics
from cspr_gym._numba import njit_noalloc_using
from cspr_gym.params import RobotParams

from .base import FloatArray

__all__ = ["TensionFallLimit", "check_fall_ratio", "fall_floor", "fall_limited_tensions", "fall_ratio"]


def fall_ratio(stiffness: float, damping: float, inertia: float, radius: float) -> float:
    """ρ = M/(1 + M) for a cable of ``stiffness`` k (N/m) and ``damping`` c (N·s/m) on a drum of
    ``inertia`` J (kg·m²) and ``radius`` r (m): the smallest ρ whose limited fall does not ring
    below T_min (M = exp(-πζ/sqrt(1 - ζ²)), ζ = c·r/(2·sqrt(k·J)); 0 for ζ >= 1, no overshoot)."""
    values = {"stiffness": stiffness, "damping": damping, "inertia": inertia, "radius": radius}
    for name, value in values.items():
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0.0):
            raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    zeta = damping * radius / (2.0 * math.sqrt(stiffness * inertia))
    if zeta >= 1.0:
        return 0.0
    overshoot = math.exp(-math.pi * zeta / math.sqrt(1.0 - zeta * zeta))
    return overshoot / (1.0 + overshoot)


def check_fall_ratio(value: float) -> float:
    """``value`` as a float if it is a valid ρ (a finite number in [0, 1)); ValueError otherwise."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating)):
        raise ValueError(f"fall_ratio must be a number in [0, 1), got {value!r}")
    if not (math.isfinite(value) and 0.0 <= value < 1.0):
        raise ValueError(f"fall_ratio must be in [0, 1) (0: no limit), got {value!r}")
    return float(value)


@njit_noalloc_using(inline=True)
def fall_floor(previous: float, tension_min: float, ratio: float) -> float:
    """The lowest tension (N) one control period after ``previous`` (N): T_min + ρ·(T(k-1) - T_min)."""
    return tension_min + ratio * (previous - tension_min)


def fall_limited_tensions(tensions: ArrayLike, previous: ArrayLike, tension_min: float, ratio: float) -> FloatArray:
    """``tensions`` (N) raised cable by cable to :func:`fall_floor` of ``previous`` (N), the last
    command; ρ = 0 returns them unchanged (bit for bit)."""
    rho = check_fall_ratio(ratio)
    command = np.array(tensions, dtype=np.float64)
    last = np.asarray(previous, dtype=np.float64)
    if command.shape != (3,) or last.shape != (3,) or not np.all(np.isfinite(last)):
        raise ValueError(
            f"tensions and previous must be 3 numbers each (N), previous finite; got {command.tolist()} "
            f"and {last.tolist()}"
        )
    if rho == 0.0:
        return command
    for i in range(3):
        command[i] = max(command[i], fall_floor(float(last[i]), float(tension_min), rho))
    return command


class TensionFallLimit:
    """The fall limit over an episode: :meth:`apply` once per control period, in order.

    ``params``: the nominal robot (T_min, T_max, and Eq. 1 for the start pose's static tensions),
    ``ratio``: ρ in [0, 1) (0: no limit). ``previous`` is the last limited command (N), None
    before the first.
    """

    def __init__(self, params: RobotParams, ratio: float) -> None:
        self.params = params
        self.ratio = check_fall_ratio(ratio)
        self.previous: FloatArray | None = None

    def reset(self) -> None:
        """Start an episode: the next command falls from the static tensions of its pose."""
        self.previous = None

    def start_tensions(self, position: ArrayLike) -> FloatArray:
        """T(-1): the static tensions at ``position`` (m) on the nominal model (Eq. 1), within
        [T_min, T_max] (N)."""
        prm = self.params
        return np.clip(physics.static_tensions(position, prm), prm.tension_min, prm.tension_max)

    def apply(self, tensions: ArrayLike, position: ArrayLike) -> FloatArray:
        """The command ``tensions`` (N) limited against the last one (or, first, against the
        static tensions at the measured ``position``, m); it becomes the last one."""
        previous = self.start_tensions(position) if self.previous is None else self.previous
        limited = fall_limited_tensions(tensions, previous, self.params.tension_min, self.ratio)
        self.previous = limited.copy()
        return limited
