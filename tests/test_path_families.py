"""Path families (issue 11): every family's paths built and checked the same way, seeded, and
the `bounds` paths really leaving [T_min, T_max] by inverse dynamics; the new geometries'
analytic derivatives; what a path needs."""

from __future__ import annotations

import math
import pickle

import cloudpickle
import numpy as np
import pytest

from cspr_gym import references as R
from cspr_gym.params import RobotParams

FAMILY_PATHS = [(f.name, n) for f in R.FAMILIES.values() for n in f.paths]


def _fd_errors(ref: R.Reference, h: float = 1e-5) -> tuple[float, float]:
    """Max |ṗ - Δp/Δt| and max |p̈ - Δṗ/Δt| over the reference and a little beyond it."""
    t = np.linspace(-0.3, ref.duration + 0.3, 2001)
    _, v, a = ref.sample(t)
    p_plus, v_plus, _ = ref.sample(t + h)
    p_minus, v_minus, _ = ref.sample(t - h)
    return float(np.abs((p_plus - p_minus) / (2 * h) - v).max()), float(np.abs((v_plus - v_minus) / (2 * h) - a).max())


@pytest.mark.parametrize(("family", "name"), FAMILY_PATHS)
def test_family_path_is_named_checked_seeded_and_leaves_the_bounds_only_if_stated(family: str, name: str) -> None:
    fam = R.FAMILIES[family]
    ref = fam.build(None, (name,))[0]
    assert ref.name == name and R.family_of(name) == family
    assert R.check_reference(ref) is ref
    again = R.make_reference(name)  # the same path by name, as a worker rebuilds it
    t = np.linspace(0.0, ref.duration, 97)
    for x, y in zip(ref.sample(t), again.sample(t), strict=True):
        np.testing.assert_array_equal(x, y)
    needs = R.tension_needs(ref)
    assert needs.leaves_bounds == (name in fam.leaving), needs
    err_v, err_a = _fd_errors(ref)
    assert err_v < 1e-7 and err_a < 5e-4  # across the jerk's jumps the central difference is O(h·Δjerk)
    clone = cloudpickle.loads(cloudpickle.dumps(ref))
    np.testing.assert_array_equal(clone.sample(t)[0], ref.sample(t)[0])


def test_every_family_has_a_quick_path_and_the_leaving_lists_name_real_paths() -> None:
    assert list(R.FAMILIES) == ["paper", "held-out", "bounds", "shapes", "speed"]
    for fam in R.FAMILIES.values():
        assert fam.quick and set(fam.quick) <= set(fam.paths) and set(fam.leaving) <= set(fam.paths)
    assert set(R.FAMILIES["bounds"].leaving) == set(R.FAMILIES["bounds"].paths)  # every bounds path leaves them
    assert len(R.FAMILIES["speed"].paths) >= 5


def test_bounds_family_needs_tensions_below_and_above_the_bounds() -> None:
    bounds = R.FAMILIES["bounds"].build()
    below = [r.name for r in bounds if R.tension_needs(r).time_below_min_s > 0.0]
    above = [r.name for r in bounds if R.tension_needs(r).time_above_max_s > 0.0]
    assert len(below) >= 4
    assert above == ["top-dwell"]  # T > T_max is reachable only near the anchors' plane
    top = R.tension_needs(R.make_reference("top-dwell"))
    assert top.tension_max_n > RobotParams().tension_max


def test_tension_needs_counts_time_outside_and_scales_with_the_mass() -> None:
    ref = R.make_reference("circle-1.5s")
    nominal = R.tension_needs(ref)
    heavy = R.tension_needs(ref, RobotParams().replace(mass=2 * 2.94))
    assert nominal.tension_min_n < 5.0 and 0.0 < nominal.time_below_min_s < ref.duration
    assert heavy.tension_max_n == pytest.approx(2 * nominal.tension_max_n)
    hold = R.tension_needs(R.make_reference("hold"))
    assert hold.time_below_min_s == hold.time_above_max_s == 0.0 and not hold.leaves_bounds


def test_fast_random_paths_are_seeded_and_leave_the_bounds() -> None:
    a, b = R.fast_random_reference(8001), R.fast_random_reference(8001)
    assert a.name == "fast-random-8001"
    np.testing.assert_array_equal(a.path.vertices, b.path.vertices)
    assert R.tension_needs(a).leaves_bounds


def test_waypoint_path_rests_at_every_waypoint() -> None:
    w = [(0.0, 0.0, -0.5), (0.2, 0.0, -0.6), (0.2, 0.2, -0.6)]
    ref = R.WaypointPath(w, [0.5, 1.0], [0.2, 0.3, 0.4], name="w")
    assert ref.duration == pytest.approx(0.2 + 0.5 + 0.3 + 1.0 + 0.4)
    assert (ref.motion_start, ref.motion_end) == pytest.approx((0.2, ref.duration - 0.4))
    p, v, _ = ref.sample(np.array([0.0, 0.2, 0.7, 0.85, 1.0, 2.0, ref.duration, ref.duration + 1]))
    np.testing.assert_allclose(p[[0, 1]], [w[0], w[0]])
    np.testing.assert_allclose(p[[2, 3, 4]], [w[1]] * 3, atol=1e-12)
    np.testing.assert_allclose(p[[5, 6, 7]], [w[2]] * 3, atol=1e-12)
    assert np.abs(v[[0, 2, 3, 5, 6, 7]]).max() < 1e-12
    np.testing.assert_allclose(ref.path.distance(np.array([0.1, 0.0, -0.55])), 0.0, atol=1e-12)


def test_sampled_path_interpolates_and_rests_at_its_ends() -> None:
    t = np.linspace(0.0, 2.0, 21)
    pts = np.stack([0.2 * np.sin(t), 0.1 * t, -0.6 - 0.05 * t], axis=-1)
    ref = R.SampledPath(t, pts, name="s")
    p, v, _ = ref.sample(t)
    np.testing.assert_allclose(p, pts, atol=1e-12)
    assert np.abs(v[[0, -1]]).max() < 1e-12  # clamped: starts and ends at rest
    err_v, _ = _fd_errors(ref)
    assert err_v < 1e-7


@pytest.mark.parametrize(
    "curve",
    [
        R.HelixCurve((0.0, 0.1), 0.2, -0.5, -0.9, 1.5),
        R.RoundedPolygonCurve((0.0, 0.1, -0.7), 0.3, 5, 0.5),
        R.SpiralCurve((0.0, 0.1, -0.6), 0.05, 0.3, 1.5),
        R.SaddleCurve((0.0, 0.1, -0.8), 0.3, 0.1),
    ],
)
def test_curves_have_exact_derivatives(curve: R.CurveFn) -> None:
    s, h = np.linspace(0.0, 1.0, 501), 1e-6
    _, d1, d2 = curve(s)
    np.testing.assert_allclose((curve(s + h)[0] - curve(s - h)[0]) / (2 * h), d1, atol=1e-6 * max(1, np.abs(d1).max()))
    np.testing.assert_allclose((curve(s + h)[1] - curve(s - h)[1]) / (2 * h), d2, atol=1e-5 * max(1, np.abs(d2).max()))


def test_rounded_polygon_is_closed_and_convex() -> None:
    c = R.RoundedPolygonCurve((0.0, 0.0, -0.7), 0.3, 4)
    p, d1, d2 = c(np.linspace(0.0, 1.0, 2001))
    np.testing.assert_allclose(p[0], p[-1], atol=1e-12)
    assert np.all(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0] > 0.0)  # curvature never changes sign
    with pytest.raises(ValueError, match="roundness"):
        R.RoundedPolygonCurve((0.0, 0.0, -0.7), 0.3, 4, roundness=1.5)


@pytest.mark.parametrize(
    ("build", "message"),
    [
        (lambda: R.WaypointPath([(0, 0, -0.5)], 1.0, name="p1"), r"path 'p1': waypoints must be"),
        (lambda: R.WaypointPath([(0, 0, -0.5), (0, 0, -0.5)], 1.0, name="p2"), "consecutive waypoints must differ"),
        (lambda: R.WaypointPath([(0, 0, -0.5), (0, 0, -0.6)], -1.0, name="p3"), "move_times must be positive"),
        (lambda: R.WaypointPath([(0, 0, -0.5), (0, 0, -3.6)], 1.0, name="p4"), "'p4' leaves the workspace"),
        (lambda: R.SampledPath([0, 1], [[0, 0, -0.5]], name="s1"), r"path 's1': need times \(N >= 2,\)"),
        (lambda: R.SampledPath([0, 0], [[0, 0, -0.5]] * 2, name="s2"), "increase strictly"),
        (lambda: R.SampledPath([0, 1], [[0, 0, -0.5], [0, math.nan, -0.5]], name="s3"), "must be finite"),
    ],
)
def test_bad_waypoint_and_sampled_paths(build, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        build()


class _NoPath(R.Reference):
    name = "nopath"
    duration = 1.0
    initial_position = np.zeros(3)

    def sample(self, t):
        return np.zeros((np.size(t), 3)), np.zeros((np.size(t), 3)), np.zeros((np.size(t), 3))


class _NaNs(R.Hold):
    def sample(self, t):
        p, v, a = super().sample(t)
        return p, v * np.nan, a


def test_check_reference_names_what_breaks_the_contract() -> None:
    with pytest.raises(ValueError, match=r"path 'x' must be a cspr_gym.references.Reference, got int"):
        R.check_reference(3, source="x")
    with pytest.raises(ValueError, match=r"path 'nopath': path must be a cspr_gym\.references\.Polyline"):
        R.check_reference(_NoPath())
    with pytest.raises(ValueError, match=r"path 'hold': sample\(t\) velocity is not finite"):
        R.check_reference(_NaNs())
    deep = R.Hold((0.0, 0.0, -2.0))
    with pytest.raises(ValueError, match="path 'hold': reference 'hold' leaves the workspace"):
        R.check_reference(deep, RobotParams(workspace_z_min=-1.5))
    assert pickle.loads(pickle.dumps(R.make_reference("vertical-fast"))).name == "vertical-fast"
