"""Robot parameters: the paper's Table 1 as frozen, validated dataclasses.

Every quantity is SI: kg, m, s, N, N·m, rad. Derived values (cable lengths at the
encoder zero, workspace box, torque limit) are properties, never stored twice.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray

Vec3 = tuple[float, float, float]

#: Paper, Table 1: anchor points A1, A2, A3 (m).
PAPER_ANCHORS: tuple[Vec3, Vec3, Vec3] = (
    (-0.89, 0.85, 0.0),
    (0.89, 0.85, 0.0),
    (0.0, -0.85, 0.0),
)


def _in_unit(unit: str | None) -> str:
    return f" ({unit})" if unit else ""


def check_finite(name: str, value: float, unit: str | None = None) -> float:
    """``value`` as a float; ValueError naming ``name`` (and its SI ``unit``) unless it is finite."""
    scalar_array = isinstance(value, np.ndarray) and value.ndim == 0 and value.dtype.kind in "iuf"
    if isinstance(value, (bool, np.bool_)) or not (isinstance(value, numbers.Real) or scalar_array):
        raise ValueError(f"{name} must be a number{_in_unit(unit)}, got {value!r} ({type(value).__name__})")
    if not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number{_in_unit(unit)}, got {value!r}")
    return float(value)


def check_positive(name: str, value: float, unit: str | None = None) -> float:
    """``value`` as a float; ValueError naming ``name`` (and its SI ``unit``) unless finite and > 0."""
    v = check_finite(name, value, unit)
    if v <= 0.0:
        raise ValueError(f"{name} must be > 0{_in_unit(unit)}, got {value!r}")
    return v


def check_non_negative(name: str, value: float, unit: str | None = None) -> float:
    """``value`` as a float; ValueError naming ``name`` (and its SI ``unit``) unless finite and >= 0."""
    v = check_finite(name, value, unit)
    if v < 0.0:
        raise ValueError(f"{name} must be >= 0{_in_unit(unit)}, got {value!r}")
    return v


def check_at_most(name: str, value: float, limit: float, unit: str | None = None, hint: str = "") -> float:
    """``value`` as a float; ValueError naming ``name`` (and its SI ``unit``) unless finite, > 0 and
    <= ``limit``; ``hint`` (e.g. what to use instead) ends the message."""
    v = check_positive(name, value, unit)
    if v > limit:
        raise ValueError(f"{name} must be <= {limit:g}{_in_unit(unit)}{hint}, got {value!r}")
    return v


#: The stiffest elastic cable (N/m): a 1 m steel cable of 5 mm² is 1e6 N/m; stiffer than this is
#: an inextensible cable, ``cable_model="rigid"``, and far beyond what the elastic model's explicit
#: sub-steps integrate (at the paper's drums, 20 RK4 sub-steps of the 2 ms period are stable up to
#: about 1.5e7 N/m). A huge stiffness would otherwise overflow the tensions inside a step.
MAX_CABLE_STIFFNESS = 1e9


def _per_motor(name: str, value: tuple[float, ...]) -> None:
    if not isinstance(value, (tuple, list, np.ndarray)) or len(value) != 3:
        shown = len(value) if isinstance(value, (tuple, list, np.ndarray)) else repr(value)
        raise ValueError(f"{name} must have one value per motor (3), got {shown}")


@dataclass(frozen=True)
class Workspace:
    """Axis-aligned box the mass must stay in (m). Leaving it ends an episode."""

    x_min: float
    x_max: float
    y_min: float
    y_max: float
    z_min: float
    z_max: float

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            check_finite(f"workspace.{f.name}", getattr(self, f.name))
        for axis in "xyz":
            lo, hi = getattr(self, f"{axis}_min"), getattr(self, f"{axis}_max")
            if lo >= hi:
                raise ValueError(f"workspace.{axis}_min ({lo}) must be < workspace.{axis}_max ({hi})")

    @property
    def low(self) -> NDArray[np.float64]:
        """Lower corner (x, y, z) of the box (m)."""
        return np.array([self.x_min, self.y_min, self.z_min])

    @property
    def high(self) -> NDArray[np.float64]:
        """Upper corner (x, y, z) of the box (m)."""
        return np.array([self.x_max, self.y_max, self.z_max])

    def contains(self, points: NDArray[np.float64]) -> NDArray[np.bool_]:
        """True for each point (``(..., 3)`` array) inside the box, bounds included."""
        pts = np.asarray(points, dtype=float)
        return np.all((pts >= self.low) & (pts <= self.high), axis=-1)


@dataclass(frozen=True)
class RobotParams:
    """The 3-cable suspended robot with a point-mass end-effector (paper, Table 1).

    Per-motor quantities are tuples of three values, one per cable/motor, in the
    order of the anchors. Validation raises ``ValueError`` naming the bad field.
    """

    #: Point mass of the end-effector (kg).
    mass: float = 2.94
    #: Anchor points A_i, where the cables leave the frame (m).
    anchors: tuple[Vec3, Vec3, Vec3] = PAPER_ANCHORS
    #: Magnitude of gravity, acting along -z (m/s²).
    gravity: float = 9.81
    #: Motor plus drum moment of inertia J_i (kg·m²).
    motor_inertia: Vec3 = (2.6e-5, 2.6e-5, 2.6e-5)
    #: Viscous friction f_v,i, rotor plus reflected drum and pulleys (N·m·s/rad).
    viscous_friction: Vec3 = (3e-5, 3e-5, 3e-5)
    #: Coulomb friction torque magnitude C_i^friction (N·m); the paper uses none.
    coulomb_friction: Vec3 = (0.0, 0.0, 0.0)
    #: Speed scale of the smooth Coulomb law C·tanh(ω/ω_s) (rad/s); 1 rad/s is 3.6 cm/s of cable.
    coulomb_velocity_scale: float = 1.0
    #: Drum radius r_i: cable length l_i = l_i0 - r_i·θ_i (m).
    drum_radius: Vec3 = (0.036, 0.036, 0.036)
    #: Lower tension bound T_min (N).
    tension_min: float = 5.0
    #: Upper tension bound T_max (N).
    tension_max: float = 200.0
    #: Control period T_s (s).
    control_period: float = 2e-3
    #: Motor torque limit |C_m,i| (N·m). ``None``: r·T_max plus 0.8 N·m for the drum's inertia.
    torque_limit: float | None = None
    #: Pose at which every encoder reads zero, θ = 0 (m).
    home_position: Vec3 = (0.0, 0.0, -0.5)
    #: Cable model: ``"rigid"`` (paper's assumption) or ``"elastic"`` (spring-damper that only pulls).
    cable_model: Literal["rigid", "elastic"] = "rigid"
    #: Elastic cables only: axial stiffness of each cable (N/m), at most :data:`MAX_CABLE_STIFFNESS`.
    cable_stiffness: float = 5e4
    #: Elastic cables only: axial damping of each cable (N·s/m).
    cable_damping: float = 50.0
    #: Lowest z of the workspace box (m); x and y span the anchors' bounding box.
    workspace_z_min: float = -2.5
    #: Highest z of the workspace box (m), below the anchors' plane.
    workspace_z_max: float = -0.05
    _anchor_array: NDArray[np.float64] = field(init=False, repr=False, compare=False)
    _workspace: Workspace = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        check_positive("mass", self.mass)
        check_positive("gravity", self.gravity)
        check_positive("control_period", self.control_period)
        check_positive("coulomb_velocity_scale", self.coulomb_velocity_scale)
        check_at_most(
            "cable_stiffness", self.cable_stiffness, MAX_CABLE_STIFFNESS, "N/m", "; stiffer: cable_model='rigid'"
        )
        check_non_negative("cable_damping", self.cable_damping)
        for name in ("motor_inertia", "drum_radius"):
            _per_motor(name, getattr(self, name))
            for i, v in enumerate(getattr(self, name)):
                check_positive(f"{name}[{i}]", v)
        for name in ("viscous_friction", "coulomb_friction"):
            _per_motor(name, getattr(self, name))
            for i, v in enumerate(getattr(self, name)):
                check_non_negative(f"{name}[{i}]", v)
        check_non_negative("tension_min", self.tension_min)
        check_positive("tension_max", self.tension_max)
        if self.tension_min >= self.tension_max:
            raise ValueError(f"tension_min ({self.tension_min}) must be < tension_max ({self.tension_max})")
        if self.torque_limit is not None:
            check_positive("torque_limit", self.torque_limit)
        if self.cable_model not in ("rigid", "elastic"):
            raise ValueError(f"cable_model must be 'rigid' or 'elastic', got {self.cable_model!r}")
        anchors = np.asarray(self.anchors, dtype=float)
        if anchors.shape != (3, 3):
            raise ValueError(f"anchors must be three 3-D points, shape (3, 3); got {anchors.shape}")
        if not np.all(np.isfinite(anchors)):
            raise ValueError("anchors must be finite numbers")
        for i in range(3):
            for j in range(i + 1, 3):
                if np.linalg.norm(anchors[i] - anchors[j]) < 1e-6:
                    raise ValueError(f"anchors A{i + 1} and A{j + 1} coincide")
        normal = np.cross(anchors[1] - anchors[0], anchors[2] - anchors[0])
        if np.linalg.norm(normal) < 1e-6:
            raise ValueError("anchors are collinear: the structure matrix would be singular")
        home = np.asarray(self.home_position, dtype=float)
        if home.shape != (3,) or not np.all(np.isfinite(home)):
            raise ValueError(f"home_position must be a finite 3-D point, got {self.home_position!r}")
        check_finite("workspace_z_min", self.workspace_z_min)
        check_finite("workspace_z_max", self.workspace_z_max)
        if self.workspace_z_max > float(anchors[:, 2].min()):
            raise ValueError("workspace_z_max must lie below the anchors (a suspended robot)")
        object.__setattr__(self, "_anchor_array", anchors)
        # Workspace's own validation (z_min < z_max) runs here, at construction.
        ws = Workspace(
            x_min=float(anchors[:, 0].min()),
            x_max=float(anchors[:, 0].max()),
            y_min=float(anchors[:, 1].min()),
            y_max=float(anchors[:, 1].max()),
            z_min=self.workspace_z_min,
            z_max=self.workspace_z_max,
        )
        object.__setattr__(self, "_workspace", ws)
        if not ws.contains(home):
            raise ValueError(f"home_position {self.home_position} lies outside the workspace {ws}")

    # --- derived values -------------------------------------------------------
    @property
    def anchor_array(self) -> NDArray[np.float64]:
        """Anchors as a (3, 3) array, row i is A_i (m)."""
        return self._anchor_array.copy()

    @property
    def gravity_vector(self) -> NDArray[np.float64]:
        """G = [0, 0, -gravity] (m/s²)."""
        return np.array([0.0, 0.0, -self.gravity])

    @property
    def motor_torque_limit(self) -> float:
        """|C_m| limit (N·m): r·T_max (7.2 N·m for Table 1) plus 0.8 N·m for J·θ̈ and friction."""
        if self.torque_limit is not None:
            return self.torque_limit
        return max(self.drum_radius) * self.tension_max + 0.8

    @property
    def cable_lengths_at_zero(self) -> NDArray[np.float64]:
        """Cable lengths l_i0 at θ = 0, i.e. at ``home_position`` (m)."""
        return np.linalg.norm(np.asarray(self.home_position) - self._anchor_array, axis=1)

    @property
    def workspace(self) -> Workspace:
        """The box the mass must stay in (m): x and y span the anchors, z from ``workspace_z_min`` to
        ``workspace_z_max``. Built once (a frozen value)."""
        return self._workspace

    def replace(self, **changes: object) -> RobotParams:
        """A copy with ``changes`` applied (validated again); unknown names are a TypeError."""
        return dataclasses.replace(self, **changes)  # type: ignore[arg-type]
