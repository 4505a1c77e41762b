"""RobotParams and Workspace: the paper's Table 1 as defaults, and every documented ValueError."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from cspr_gym.params import PAPER_ANCHORS, RobotParams, Workspace


def test_defaults_are_table_1() -> None:
    p = RobotParams()
    assert p.mass == 2.94
    assert p.anchors == ((-0.89, 0.85, 0.0), (0.89, 0.85, 0.0), (0.0, -0.85, 0.0)) == PAPER_ANCHORS
    assert p.gravity == 9.81
    np.testing.assert_array_equal(p.gravity_vector, [0.0, 0.0, -9.81])
    assert p.motor_inertia == (2.6e-5,) * 3
    assert p.viscous_friction == (3e-5,) * 3
    assert p.drum_radius == (0.036,) * 3
    assert p.coulomb_friction == (0.0,) * 3
    assert (p.tension_min, p.tension_max) == (5.0, 200.0)
    assert p.control_period == 2e-3
    assert p.cable_model == "rigid"


def test_derived_values() -> None:
    p = RobotParams()
    # r·T_max = 7.2 N·m plus 0.8 N·m of headroom for the drums' inertia and friction.
    assert p.motor_torque_limit == pytest.approx(8.0)
    assert RobotParams(torque_limit=3.0).motor_torque_limit == 3.0
    home = np.array(p.home_position)
    expected = [math.dist(home, a) for a in PAPER_ANCHORS]
    np.testing.assert_allclose(p.cable_lengths_at_zero, expected, rtol=1e-15)
    ws = p.workspace
    assert (ws.x_min, ws.x_max, ws.y_min, ws.y_max) == (-0.89, 0.89, -0.85, 0.85)
    assert (ws.z_min, ws.z_max) == (p.workspace_z_min, p.workspace_z_max)
    # anchor_array is a copy: mutating it cannot change the robot.
    a = p.anchor_array
    a[0, 0] = 123.0
    assert p.anchor_array[0, 0] == -0.89


def test_frozen_and_replace_validates() -> None:
    p = RobotParams()
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.mass = 3.0  # type: ignore[misc]
    q = p.replace(mass=3.5)
    assert q.mass == 3.5 and p.mass == 2.94
    with pytest.raises(ValueError, match=r"^mass must be > 0"):
        p.replace(mass=-1.0)
    with pytest.raises(TypeError):
        p.replace(not_a_field=1.0)


NAN = float("nan")
INF = float("inf")


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"mass": 0.0}, r"^mass must be > 0, got 0\.0"),
        ({"mass": -2.94}, r"^mass must be > 0"),
        ({"mass": NAN}, r"^mass must be a finite number, got nan"),
        ({"mass": INF}, r"^mass must be a finite number, got inf"),
        ({"gravity": 0.0}, r"^gravity must be > 0"),
        ({"control_period": 0.0}, r"^control_period must be > 0"),
        ({"control_period": -2e-3}, r"^control_period must be > 0"),
        ({"control_period": NAN}, r"^control_period must be a finite number"),
        ({"drum_radius": (0.036, 0.0, 0.036)}, r"^drum_radius\[1\] must be > 0"),
        ({"drum_radius": (0.036, 0.036, -0.036)}, r"^drum_radius\[2\] must be > 0"),
        ({"drum_radius": (INF, 0.036, 0.036)}, r"^drum_radius\[0\] must be a finite number"),
        ({"drum_radius": (0.036, 0.036)}, r"^drum_radius must have one value per motor \(3\)"),
        ({"motor_inertia": (0.0, 2.6e-5, 2.6e-5)}, r"^motor_inertia\[0\] must be > 0"),
        ({"motor_inertia": (2.6e-5, -1.0, 2.6e-5)}, r"^motor_inertia\[1\] must be > 0"),
        ({"motor_inertia": (2.6e-5,) * 4}, r"^motor_inertia must have one value per motor \(3\)"),
        ({"motor_inertia": 2.6e-5}, r"^motor_inertia must have one value per motor \(3\)"),
        ({"viscous_friction": (3e-5, -3e-5, 3e-5)}, r"^viscous_friction\[1\] must be >= 0"),
        ({"viscous_friction": (3e-5, 3e-5, NAN)}, r"^viscous_friction\[2\] must be a finite number"),
        ({"coulomb_friction": (-0.1, 0.0, 0.0)}, r"^coulomb_friction\[0\] must be >= 0"),
        ({"coulomb_velocity_scale": 0.0}, r"^coulomb_velocity_scale must be > 0"),
        ({"tension_min": -1.0}, r"^tension_min must be >= 0, got -1\.0"),
        ({"tension_min": NAN}, r"^tension_min must be a finite number"),
        ({"tension_max": INF}, r"^tension_max must be a finite number"),
        ({"tension_max": 0.0}, r"^tension_max must be > 0"),
        ({"tension_min": 200.0}, r"^tension_min \(200\.0\) must be < tension_max \(200\.0\)"),
        ({"tension_min": 250.0}, r"^tension_min \(250\.0\) must be < tension_max \(200\.0\)"),
        ({"torque_limit": 0.0}, r"^torque_limit must be > 0"),
        ({"torque_limit": NAN}, r"^torque_limit must be a finite number"),
        ({"cable_model": "rubber"}, r"^cable_model must be 'rigid' or 'elastic', got 'rubber'"),
        ({"cable_stiffness": 0.0}, r"^cable_stiffness must be > 0"),
        # a huge stiffness overflowed the tensions inside a step (a reward of -inf, a non-finite state)
        ({"cable_stiffness": 1e300}, r"^cable_stiffness must be <= 1e\+09 \(N/m\); stiffer: cable_model='rigid'"),
        ({"cable_damping": -1.0}, r"^cable_damping must be >= 0"),
        ({"anchors": ((0.0, 0.0, 0.0), (1.0, 0.0, 0.0))}, r"^anchors must be three 3-D points, shape \(3, 3\)"),
        ({"anchors": ((0.0, 0.0), (1.0, 0.0), (0.0, 1.0))}, r"^anchors must be three 3-D points, shape \(3, 3\)"),
        ({"anchors": ((NAN, 0.85, 0.0), PAPER_ANCHORS[1], PAPER_ANCHORS[2])}, r"^anchors must be finite numbers"),
        ({"anchors": (PAPER_ANCHORS[0], PAPER_ANCHORS[1], (0.0, INF, 0.0))}, r"^anchors must be finite numbers"),
        ({"anchors": (PAPER_ANCHORS[0], PAPER_ANCHORS[0], PAPER_ANCHORS[2])}, r"^anchors A1 and A2 coincide"),
        ({"anchors": (PAPER_ANCHORS[0], PAPER_ANCHORS[1], PAPER_ANCHORS[1])}, r"^anchors A2 and A3 coincide"),
        ({"anchors": ((-0.9, 0.0, 0.0), (0.9, 0.0, 0.0), (0.1, 0.0, 0.0))}, r"^anchors are collinear"),
        ({"anchors": ((-0.9, 0.0, 0.0), (0.0, 0.0, 0.0), (0.9, 0.0, 0.0))}, r"^anchors are collinear"),
        ({"home_position": (0.0, 0.0)}, r"^home_position must be a finite 3-D point"),
        ({"home_position": (0.0, NAN, -0.5)}, r"^home_position must be a finite 3-D point"),
        ({"home_position": (0.0, 0.0, -3.0)}, r"^home_position \(0\.0, 0\.0, -3\.0\) lies outside the workspace"),
        ({"home_position": (2.0, 0.0, -0.5)}, r"^home_position .* lies outside the workspace"),
        ({"workspace_z_min": NAN}, r"^workspace_z_min must be a finite number"),
        ({"workspace_z_max": INF}, r"^workspace_z_max must be a finite number"),
        ({"workspace_z_max": 0.1}, r"^workspace_z_max must lie below the anchors"),
        ({"workspace_z_min": -0.01}, r"^workspace\.z_min \(-0\.01\) must be < workspace\.z_max \(-0\.05\)"),
    ],
)
def test_invalid_params_raise(changes: dict[str, object], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        RobotParams(**changes)  # type: ignore[arg-type]


def test_valid_non_default_params() -> None:
    p = RobotParams(
        mass=1.0,
        tension_min=0.0,
        viscous_friction=(0.0, 0.0, 0.0),
        coulomb_friction=(0.1, 0.2, 0.3),
        cable_model="elastic",
        cable_damping=0.0,
    )
    assert p.tension_min == 0.0 and p.cable_model == "elastic"


@pytest.mark.parametrize(
    ("bounds", "message"),
    [
        ((0.0, 0.0, -1.0, 1.0, -2.0, -0.1), r"^workspace\.x_min \(0\.0\) must be < workspace\.x_max \(0\.0\)"),
        ((-1.0, 1.0, 1.0, -1.0, -2.0, -0.1), r"^workspace\.y_min \(1\.0\) must be < workspace\.y_max \(-1\.0\)"),
        ((-1.0, 1.0, -1.0, 1.0, -0.1, -2.0), r"^workspace\.z_min \(-0\.1\) must be < workspace\.z_max \(-2\.0\)"),
        ((NAN, 1.0, -1.0, 1.0, -2.0, -0.1), r"^workspace\.x_min must be a finite number"),
        ((-1.0, 1.0, -1.0, 1.0, -INF, -0.1), r"^workspace\.z_min must be a finite number"),
    ],
)
def test_invalid_workspace_raises(bounds: tuple[float, ...], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        Workspace(*bounds)


def test_workspace_contains() -> None:
    ws = Workspace(-1.0, 1.0, -2.0, 2.0, -3.0, -0.5)
    np.testing.assert_array_equal(ws.low, [-1.0, -2.0, -3.0])
    np.testing.assert_array_equal(ws.high, [1.0, 2.0, -0.5])
    pts = np.array([[0.0, 0.0, -1.0], [1.0, 2.0, -0.5], [1.01, 0.0, -1.0], [0.0, 0.0, -0.4], [0.0, -2.1, -1.0]])
    np.testing.assert_array_equal(ws.contains(pts), [True, True, False, False, False])
    assert ws.contains(pts.reshape(5, 1, 3)).shape == (5, 1)
