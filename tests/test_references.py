"""Reference paths: analytic derivatives, the paper's four tests as issue 2 fills them, workspace
checks at construction, seeded random paths, exact contour distance, pickling."""

from __future__ import annotations

import math
import pickle
from typing import Any

import numpy as np
import pytest

from cspr_gym import references as R
from cspr_gym.params import RobotParams
from cspr_gym.physics import inverse_dynamics_tensions

PARAMS = RobotParams()
ALL_NAMES = [*R.REFERENCES, "random-0", "random-11", "random-2024"]


def _finite_difference_errors(ref: R.Reference, h: float = 1e-5) -> tuple[float, float, float]:
    """Max |ṗ - Δp/Δt| everywhere, max |p̈ - Δṗ/Δt| everywhere and away from the timing law's
    jerk kinks (at the motion's start and end)."""
    t = np.linspace(-0.5, ref.duration + 0.5, 3001)
    _, v, a = ref.sample(t)
    p_plus, v_plus, _ = ref.sample(t + h)
    p_minus, v_minus, _ = ref.sample(t - h)
    err_v = np.abs((p_plus - p_minus) / (2 * h) - v).max(axis=-1)
    err_a = np.abs((v_plus - v_minus) / (2 * h) - a).max(axis=-1)
    smooth = (np.abs(t - ref.motion_start) > 2 * h) & (np.abs(t - ref.motion_end) > 2 * h)
    return float(err_v.max()), float(err_a.max()), float(err_a[smooth].max())


@pytest.mark.parametrize("name", ALL_NAMES)
def test_analytic_derivatives_match_finite_differences(name: str) -> None:
    ref = R.make_reference(name, PARAMS)
    err_v, err_a, err_a_smooth = _finite_difference_errors(ref)
    assert err_v < 1e-8
    assert err_a_smooth < 1e-7
    # Across a jerk discontinuity the central difference itself is only O(h·|Δjerk|).
    assert err_a < 2e-5


def test_wrong_derivative_would_be_caught() -> None:
    """The finite-difference check has teeth: drop the c'·s̈ term of the circle's acceleration."""
    circle = R.circle()

    class Broken(R.TimedPath):
        def sample(self, t: object) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            p, v, _ = super().sample(t)  # type: ignore[arg-type]
            tau = (np.asarray(t) - self.rest_before) / self.motion_time
            _, ds, _ = R.quintic_timing(tau)
            ddc = self.curve(R.quintic_timing(tau)[0])[2]
            return p, v, ddc * (ds / self.motion_time)[..., None] ** 2

    broken = Broken(circle.curve, 5.0, 1.0, 1.0, name="broken")
    assert _finite_difference_errors(broken)[2] > 1e-2


def test_quintic_timing_is_rest_to_rest() -> None:
    tau = np.array([-0.5, 0.0, 0.5, 1.0, 1.5])
    s, ds, dds = R.quintic_timing(tau)
    np.testing.assert_allclose(s, [0.0, 0.0, 0.5, 1.0, 1.0], atol=1e-15)
    np.testing.assert_allclose(ds[[0, 1, 3, 4]], 0.0, atol=1e-15)
    np.testing.assert_allclose(dds[[0, 1, 3, 4]], 0.0, atol=1e-15)
    assert ds[2] == pytest.approx(30.0 / 16.0)


@pytest.mark.parametrize("name", ["circle", "lemniscate", "line"])
def test_timed_paths_rest_before_and_after(name: str) -> None:
    ref = R.make_reference(name)
    assert (ref.motion_start, ref.duration - ref.motion_end) == (1.0, 1.0)
    rest = np.concatenate([np.linspace(-1.0, 1.0, 50), np.linspace(ref.motion_end, ref.duration + 1.0, 50)])
    p, v, a = ref.sample(rest)
    assert np.abs(v).max() == 0.0 and np.abs(a).max() == 0.0
    before = rest < ref.motion_start
    np.testing.assert_array_equal(p[before], np.broadcast_to(ref.initial_position, p[before].shape))
    # during the motion the mass moves
    _, v_mid, _ = ref.sample(0.5 * (ref.motion_start + ref.motion_end))
    assert np.linalg.norm(v_mid) > 0.1


def test_step() -> None:
    ref = R.make_reference("step")
    assert ref.duration == 3.0
    np.testing.assert_array_equal(ref.initial_position, [0.0, 0.0, -0.5])
    assert ref.step_from is not None and ref.step_to is not None
    np.testing.assert_array_equal(ref.step_from, [0.0, 0.0, -0.5])
    np.testing.assert_array_equal(ref.step_to, [0.0, 0.0, -1.5])
    assert np.linalg.norm(ref.step_to - ref.step_from) == pytest.approx(1.0)  # a 1 m descent
    p, v, a = ref.sample(np.array([0.0, 1e-3, 1.5, 3.0]))
    np.testing.assert_array_equal(p, np.tile([0.0, 0.0, -1.5], (4, 1)))
    assert not v.any() and not a.any()
    # the geometric path is the segment from start to target
    assert ref.path.distance(np.array([0.0, 0.0, -1.0]))[()] == 0.0
    assert ref.path.distance(np.array([0.3, 0.0, -2.0]))[()] == pytest.approx(math.hypot(0.3, 0.5))


def test_circle() -> None:
    ref = R.make_reference("circle")
    assert ref.duration == 7.0
    np.testing.assert_allclose(ref.initial_position, [0.0, 0.4, -0.5], atol=1e-15)
    t = np.linspace(0.0, ref.duration, 7001)
    p, v, _ = ref.sample(t)
    centre = np.array([0.0, 0.0, -0.5])
    np.testing.assert_allclose(np.linalg.norm(p - centre, axis=1), 0.4, rtol=1e-14)
    np.testing.assert_allclose(p[:, 2], -0.5, atol=1e-15)
    # counter-clockwise seen from above: angular momentum about +z is >= 0, one full turn
    rel = p - centre
    lz = rel[:, 0] * v[:, 1] - rel[:, 1] * v[:, 0]
    assert lz.min() >= 0.0 and lz.max() > 0.1
    angle = np.unwrap(np.arctan2(rel[:, 1], rel[:, 0]))
    assert angle[-1] - angle[0] == pytest.approx(2 * math.pi, abs=1e-12)
    assert np.all(np.diff(angle) >= -1e-15)
    np.testing.assert_allclose(p[-1], p[0], atol=1e-14)
    # first quarter of the way goes towards -x (CCW from (0, 0.4))
    assert p[np.searchsorted(t, 2.0), 0] < 0.0


def test_lemniscate() -> None:
    ref = R.make_reference("lemniscate")
    alpha = 0.35
    assert ref.duration == 7.0
    np.testing.assert_allclose(ref.initial_position, [0.0, 0.0, -0.5], atol=1e-15)  # the crossing
    p = ref.sample(np.linspace(0.0, ref.duration, 7001))[0]
    x, y = p[:, 0], p[:, 1]
    np.testing.assert_allclose(x**4, alpha**2 * (x**2 - y**2), atol=1e-15)
    np.testing.assert_allclose(p[:, 2], -0.5, atol=1e-15)
    verts = ref.path.vertices
    assert np.ptp(verts[:, 0]) == pytest.approx(2 * alpha, abs=1e-7)
    assert np.ptp(verts[:, 1]) == pytest.approx(alpha, abs=1e-7)
    np.testing.assert_allclose(p[-1], p[0], atol=1e-14)


def test_line() -> None:
    ref = R.make_reference("line")
    a, b = np.array([-0.1, -0.1, -1.0]), np.array([0.4, 0.4, -0.5])
    assert ref.duration == 5.0 and ref.motion_end - ref.motion_start == 3.0
    np.testing.assert_array_equal(ref.initial_position, a)
    np.testing.assert_allclose(ref.sample(0.0)[0], a, atol=1e-15)
    np.testing.assert_allclose(ref.sample(ref.motion_end)[0], b, atol=1e-15)
    np.testing.assert_allclose(ref.sample(ref.duration)[0], b, atol=1e-15)
    assert ref.line is not None
    point, direction = ref.line
    np.testing.assert_allclose(direction, (b - a) / np.linalg.norm(b - a), rtol=1e-15)
    p = ref.sample(np.linspace(0.0, ref.duration, 501))[0]
    off_line = (p - point) - np.outer((p - point) @ direction, direction)
    assert np.abs(off_line).max() < 1e-15


def test_hold() -> None:
    ref = R.Hold((0.1, -0.2, -0.9), duration=2.0)
    p, v, a = ref.sample(np.array([[0.0, 1.0], [2.0, 5.0]]))
    assert p.shape == (2, 2, 3)
    np.testing.assert_array_equal(p, np.broadcast_to([0.1, -0.2, -0.9], (2, 2, 3)))
    assert not v.any() and not a.any()
    assert ref.path.distance(np.array([0.1, -0.2, -0.5]))[()] == pytest.approx(0.4)


def test_paper_references_are_feasible() -> None:
    for name in R.PAPER_REFERENCES:
        ref = R.make_reference(name)
        if name != "step":  # a step is not a feasible motion; its reference has no acceleration
            assert R.is_feasible(ref, PARAMS)


def test_is_feasible_rejects_a_too_fast_circle() -> None:
    fast = R.TimedPath(R.CircleCurve((0.0, 0.0, -0.5), 0.4, math.pi / 2), 0.4, name="fast")
    assert not R.is_feasible(fast, PARAMS)


@pytest.mark.parametrize(
    ("build", "message"),
    [
        (lambda: R.Hold((0.0, 0.0, 0.5)), r"reference 'hold' leaves the workspace at \[0\.0, 0\.0, 0\.5\] m"),
        (lambda: R.Hold((1.5, 0.0, -1.0)), r"leaves the workspace"),
        (lambda: R.Step(target=(0.0, 0.0, -3.0)), r"reference 'step' leaves the workspace"),
        (
            lambda: R.TimedPath(R.CircleCurve((0.0, 0.0, -0.5), 1.2, 0.0), 5.0, name="big"),
            r"reference 'big' leaves the workspace .* the workspace is x in \[-0\.89, 0\.89\]",
        ),
        (
            lambda: R.TimedPath(R.LineCurve((0.0, 0.0, -1.0), (0.0, 0.0, -2.6)), 3.0, name="deep"),
            r"reference 'deep' leaves the workspace",
        ),
    ],
)
def test_path_outside_workspace_raises_at_construction(build: object, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        build()  # type: ignore[operator]


def _curves() -> list[object]:
    rng = np.random.default_rng(5)
    splines = [R.SplineCurve(rng.uniform([-0.35, -0.25, -1.3], [0.35, 0.45, -0.4], (k, 3))) for k in (2, 3, 4, 5, 5)]
    return [
        *splines,
        R.CircleCurve((0.1, 0.0, -0.8), 0.3, 1.0, turns=1.3),
        R.GeronoCurve((0.0, 0.1, -0.9), 0.4, 2.0),
        R.LineCurve((0.2, -0.1, -0.5), (-0.3, 0.2, -1.4)),
    ]


@pytest.mark.parametrize("curve", _curves())
def test_curve_bounds_hold_the_curve(curve: object) -> None:
    lo, hi = curve.bounds()  # type: ignore[attr-defined]
    points = (
        curve.position(np.linspace(0.0, 1.0, 20001))
        if hasattr(curve, "position")
        else curve(np.linspace(0, 1, 20001))[0]
    )  # type: ignore[operator, attr-defined]
    assert np.all(points >= lo - 1e-12) and np.all(points <= hi + 1e-12)
    assert np.all(lo > points.min(axis=0) - 0.3) and np.all(hi < points.max(axis=0) + 0.3)  # and not far off


def test_workspace_check_skips_the_positions_only_where_the_box_is_inside(monkeypatch: pytest.MonkeyPatch) -> None:
    def evaluated(self: R.TimedPath, t: object) -> object:
        raise AssertionError("the positions were evaluated")

    monkeypatch.setattr(R.TimedPath, "positions", evaluated)
    for curve in _curves():  # boxes well inside the workspace: nothing to evaluate
        R.TimedPath(curve, 2.0, name="inside")  # type: ignore[arg-type]
    # this quarter circle stays inside, the whole circle's box does not: its positions decide
    quarter = R.CircleCurve((0.7, 0.0, -0.8), 0.3, 0.75 * math.pi, turns=0.25)
    with pytest.raises(AssertionError, match="the positions were evaluated"):
        R.TimedPath(quarter, 2.0, name="quarter")
    monkeypatch.undo()
    R.TimedPath(quarter, 2.0, name="quarter")  # inside, as its positions say
    ws = PARAMS.workspace
    for offset in (-1e-6, -1e-9, -2e-16, 0.0, 2e-16, 1e-9, 1e-6):  # circles at the wall x_max = 0.89 m
        ref = R.TimedPath(R.CircleCurve((0.59 + offset, 0.0, -0.8), 0.3, 0.0), 2.0, name="wall", check_workspace=False)
        points = ref.positions(np.linspace(0.0, ref.duration, int(ref.duration / 1e-3)))
        inside = bool(np.all(ws.contains(points)) and np.all(ws.contains(ref.path.vertices)))
        try:
            ref.check_inside(ws)
            passed = True
        except ValueError:
            passed = False
        assert passed == inside, offset


def _feasible_over_all_times(ref: Any, margin: float) -> bool:
    """is_feasible as it decided before the strided first look: the compiled tensions at every time."""
    times = np.arange(0.0, ref.duration + 5e-3, 5e-3)
    low, high = PARAMS.tension_min + margin, PARAMS.tension_max - margin
    t = inverse_dynamics_tensions(*ref.motion_rows(times), PARAMS)
    least, most = float(t.min()), float(t.max())
    if least >= low + R.FEASIBILITY_MARGIN and most <= high - R.FEASIBILITY_MARGIN:
        return True
    if least < low - R.FEASIBILITY_MARGIN or most > high + R.FEASIBILITY_MARGIN:
        return False
    p, _, a = ref.sample(times)
    t = inverse_dynamics_tensions(p, a, PARAMS)
    return bool(np.all(t >= low) and np.all(t <= high))


def test_feasibility_looks_at_every_stride_th_time_first_and_decides_as_over_all() -> None:
    rng = np.random.default_rng(3)
    decided = []
    for k in range(150):  # training-like splines, most of them infeasible
        waypoints = rng.uniform([-0.35, -0.25, -1.3], [0.35, 0.45, -0.4], (3 + k % 3, 3))
        ref = R.TimedPath(R.SplineCurve(waypoints), float(rng.uniform(1.5, 6.0)), name="s", check_workspace=False)
        times = np.arange(0.0, ref.duration + 5e-3, 5e-3)
        every, strided = ref.motion_rows(times), ref.motion_rows(times[:: R.FEASIBILITY_STRIDE])
        for x, y in zip(every, strided, strict=True):  # each time's row is computed alone: the same bits
            assert x[:: R.FEASIBILITY_STRIDE].tobytes() == y.tobytes()
        t_every, t_strided = (inverse_dynamics_tensions(*m, PARAMS) for m in (every, strided))
        assert t_every[:: R.FEASIBILITY_STRIDE].tobytes() == t_strided.tobytes()
        for margin in (0.0, 2.0, 6.0):
            decided.append(R.is_feasible(ref, PARAMS, margin))
            assert decided[-1] == _feasible_over_all_times(ref, margin), (k, margin)
    assert 0.2 < np.mean(decided) < 0.8  # both decisions were compared


def test_feasibility_decides_as_numpys_tensions() -> None:
    rng = np.random.default_rng(8)
    for k in range(40):  # the compiled motion is numpy's up to rounding
        waypoints = rng.uniform([-0.35, -0.25, -1.3], [0.35, 0.45, -0.4], (2 + k % 4, 3))
        ref = R.TimedPath(R.SplineCurve(waypoints), float(rng.uniform(1.5, 6.0)), name="s", check_workspace=False)
        times = np.arange(0.0, ref.duration + 5e-3, 5e-3)
        p, _, a = ref.sample(times)
        motion = ref.motion_rows(times)
        assert motion is not None
        np.testing.assert_allclose(motion[0], p, rtol=0.0, atol=1e-12)
        np.testing.assert_allclose(motion[1], a, rtol=0.0, atol=1e-10)
        tensions = inverse_dynamics_tensions(*motion, PARAMS)
        np.testing.assert_allclose(tensions, inverse_dynamics_tensions(p, a, PARAMS), rtol=0.0, atol=1e-9)
    # at the bound itself the compiled motion cannot tell: numpy's tensions decide, as they always did
    least = float(inverse_dynamics_tensions(p, a, PARAMS).min())
    assert R.is_feasible(ref, PARAMS, least - PARAMS.tension_min)
    assert not R.is_feasible(ref, PARAMS, least - PARAMS.tension_min + 1e-12)
    assert R.is_feasible(ref, PARAMS, least - PARAMS.tension_min - 1e-3)  # clearly inside, compiled
    assert not R.is_feasible(ref, PARAMS, least - PARAMS.tension_min + 1e-3)  # clearly outside, compiled
    assert R.TimedPath(R.CircleCurve((0.0, 0.0, -0.8), 0.3, 0.0), 3.0).motion_rows(times) is None  # numpy's only


def test_make_reference_checks_the_robot_workspace() -> None:
    low = RobotParams(home_position=(0.0, 0.0, -1.0), workspace_z_max=-0.6)
    with pytest.raises(ValueError, match=r"reference 'circle' leaves the workspace"):
        R.make_reference("circle", low)
    with pytest.raises(ValueError, match=r"reference 'circle' leaves the workspace"):
        R.make_reference(R.circle(), low)
    line_outside = r"reference 'line' leaves the workspace at \[0\.3\d*, 0\.3\d*, -0\.5\d*\] m; .* z in \[-2\.5, -0\.6]"
    with pytest.raises(ValueError, match=line_outside):
        R.make_reference("line", low)
    deep = R.Hold((0.0, 0.0, -1.0))
    assert R.make_reference(deep, low) is deep


@pytest.mark.parametrize(
    ("build", "message"),
    [
        (lambda: R.make_reference("square"), r"^unknown reference 'square'; expected a Reference or one of"),
        (lambda: R.make_reference("random-x"), r"^random reference name must be 'random-<seed>', got 'random-x'"),
        (lambda: R.Hold((0.0, 0.0)), r"^point must be a finite 3-D point \(m\)"),
        (lambda: R.Hold((0.0, math.nan, -1.0)), r"^point must be a finite 3-D point"),
        (lambda: R.Hold(duration=0.0), r"^duration must be a positive time \(s\), got 0\.0"),
        (lambda: R.Step(duration=-1.0), r"^duration must be a positive time"),
        (lambda: R.Step(target=(0.0, 0.0, math.inf)), r"^target must be a finite 3-D point"),
        (lambda: R.CircleCurve((0.0, 0.0, -0.5), 0.0, 0.0), r"^radius must be > 0 \(m\), got 0\.0"),
        (lambda: R.GeronoCurve((0.0, 0.0, -0.5), -0.35), r"^alpha must be > 0 \(m\)"),
        (lambda: R.LineCurve((0.0, 0.0, -1.0), (0.0, 0.0, -1.0)), r"^start and end of a line must differ"),
        (lambda: R.SplineCurve([[0.0, 0.0, -1.0]]), r"^waypoints must be a finite \(K >= 2, 3\) array"),
        (lambda: R.SplineCurve([[0.0, 0.0, -1.0], [0.0, 0.0, -1.0]]), r"^consecutive waypoints must differ"),
        (lambda: R.Polyline(np.zeros((4, 2))), r"^vertices must be an \(M, 3\) array with M >= 1"),
        (
            lambda: R.TimedPath(R.LineCurve((0.0, 0.0, -1.0), (0.1, 0.0, -1.0)), 0.0),
            r"^motion_time must be a positive time",
        ),
        (
            lambda: R.TimedPath(R.LineCurve((0.0, 0.0, -1.0), (0.1, 0.0, -1.0)), 1.0, rest_before=-1.0),
            r"^rest_before must be a non-negative time",
        ),
    ],
)
def test_invalid_references_raise(build: object, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        build()  # type: ignore[operator]


# --- random references --------------------------------------------------------------------


def test_random_reference_is_seeded() -> None:
    t = np.linspace(0.0, 10.0, 1001)
    a, b, c = R.random_reference(5), R.random_reference(5), R.random_reference(6)
    assert a.duration == b.duration
    for x, y in zip(a.sample(t), b.sample(t), strict=True):
        np.testing.assert_array_equal(x, y)
    assert not np.allclose(a.sample(t)[0], c.sample(t)[0])
    named = R.make_reference("random-5")
    np.testing.assert_array_equal(named.sample(t)[0], a.sample(t)[0])
    assert named.name == "random-5"


def test_spline_curve_gives_scipys_numbers_bit_for_bit() -> None:
    # the compiled evaluation of the pieces replaces the calls of scipy's PPoly and its derivatives
    from scipy.interpolate import CubicSpline

    rng = np.random.default_rng(4)
    for k in (2, 3, 5):
        waypoints = rng.uniform(-0.4, 0.4, size=(k, 3))
        curve = R.SplineCurve(waypoints)
        chord = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(waypoints, axis=0), axis=1))])
        spline = CubicSpline(chord / chord[-1], waypoints, bc_type="natural")
        s = np.concatenate([np.linspace(0.0, 1.0, 501), spline.x, [-0.1, 1.1], rng.uniform(0.0, 1.0, 50)])
        for ours, theirs in zip(curve(s), (spline(s), spline.derivative(1)(s), spline.derivative(2)(s)), strict=True):
            np.testing.assert_array_equal(ours, theirs)
        np.testing.assert_array_equal(curve.position(s), spline(s))
        assert curve(s[:500].reshape(5, 100))[1].shape == (5, 100, 3)


def test_spline_curve_builds_scipys_pieces_bit_for_bit() -> None:
    # the compiled construction (the tridiagonal solve as LAPACK's dgtsv does it) against scipy's
    # CubicSpline, also where the elimination swaps rows (a short segment before a long one)
    from scipy.interpolate import CubicSpline

    rng = np.random.default_rng(7)
    cases = [rng.uniform(-1.0, 1.0, (int(rng.integers(2, 9)), 3)) * rng.choice([1e-3, 1.0, 1e3]) for _ in range(300)]
    cases.append(np.array([[0.0, 0.0, -1.0], [0.001, 0.0, -1.0], [0.5, 0.3, -0.8], [0.6, 0.3, -0.8]]))
    for waypoints in cases:
        curve = R.SplineCurve(waypoints)
        chord = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(waypoints, axis=0), axis=1))])
        spline = CubicSpline(chord / chord[-1], waypoints, bc_type="natural")
        np.testing.assert_array_equal(curve._breaks, spline.x)
        for ours, theirs in zip(
            curve._coefficients, (spline.c, spline.derivative(1).c, spline.derivative(2).c), strict=True
        ):
            np.testing.assert_array_equal(ours, theirs)


@pytest.mark.parametrize("seed", range(8))
def test_random_reference_inside_and_feasible(seed: int) -> None:
    ref = R.random_reference(seed, PARAMS)
    ws = PARAMS.workspace
    t = np.arange(0.0, ref.duration + 1e-3, 1e-3)
    p, v, a = ref.sample(t)
    assert np.all(ws.contains(p)) and np.all(ws.contains(ref.path.vertices))
    # independent of is_feasible: the inverse-dynamics tensions along the whole path
    tensions = inverse_dynamics_tensions(p, a, PARAMS)
    assert tensions.min() >= PARAMS.tension_min and tensions.max() <= PARAMS.tension_max
    assert R.is_feasible(ref, PARAMS, margin=R.RandomPathConfig().tension_margin)
    # starts and ends at rest, starts where the episode starts
    np.testing.assert_array_equal(p[0], ref.initial_position)
    assert np.abs(v[[0, -1]]).max() == 0.0 and np.abs(a[[0, -1]]).max() == 0.0
    assert np.linalg.norm(p[-1] - p[0]) > 0.05  # it goes somewhere


# --- contour distance ---------------------------------------------------------------------


def _brute_force_distance(points: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    a, b = vertices[:-1], vertices[1:]
    ab = b - a
    w = points[:, None, :] - a[None]
    tt = np.clip(np.sum(w * ab, axis=-1) / np.sum(ab * ab, axis=-1), 0.0, 1.0)
    closest = a[None] + tt[..., None] * ab[None]
    return np.linalg.norm(points[:, None, :] - closest, axis=-1).min(axis=1)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_polyline_distance_equals_brute_force(seed: int) -> None:
    rng = np.random.default_rng(seed)
    vertices = np.cumsum(rng.normal(scale=0.05, size=(700, 3)), axis=0)
    points = np.concatenate([rng.uniform(-1.5, 1.5, size=(300, 3)), vertices[::7] + 1e-3 * rng.normal(size=(100, 3))])
    poly = R.Polyline(vertices)
    np.testing.assert_allclose(poly.distance(points), _brute_force_distance(points, vertices), rtol=0, atol=1e-14)
    assert poly.distance(points[0]).shape == ()
    assert poly.distance(points.reshape(20, 20, 3)).shape == (20, 20)
    np.testing.assert_allclose(poly.distance(vertices[::50]), 0.0, atol=1e-15)


def _scalar_distance(point: np.ndarray, vertices: np.ndarray) -> float:
    """The smallest distance to the segments, each computed with the search's arithmetic in
    Python floats (IEEE doubles, as the compiled search without fastmath): the same bits."""
    px, py, pz = (float(x) for x in point)
    best = math.inf
    for (ax, ay, az), (cx, cy, cz) in zip(vertices[:-1].tolist(), vertices[1:].tolist(), strict=True):
        bx, by, bz = cx - ax, cy - ay, cz - az
        wx, wy, wz = px - ax, py - ay, pz - az
        bb = bx * bx + by * by + bz * bz
        tt = (wx * bx + wy * by + wz * bz) / bb if bb > 0.0 else 0.0
        tt = min(max(tt, 0.0), 1.0)
        ex, ey, ez = wx - tt * bx, wy - tt * by, wz - tt * bz
        best = min(best, ex * ex + ey * ey + ez * ez)
    if len(vertices) == 1:
        best = sum((p - v) ** 2 for p, v in zip((px, py, pz), vertices[0].tolist(), strict=True))
    return math.sqrt(best)


# vertex counts around the search's groups: 16 segments a chunk, 8 chunks a middle node, 8
# middle nodes a top node, 8 capsules tested at once (9,001: two groups of top nodes)
@pytest.mark.parametrize("n_vertices", [1, 2, 16, 17, 18, 130, 1025, 1042, 9001])
def test_polyline_distance_is_the_brute_force_bit_for_bit(n_vertices: int) -> None:
    rng = np.random.default_rng(n_vertices)
    turn = np.linspace(0.0, 3.0 * np.pi, n_vertices)
    vertices = np.stack([0.4 * np.cos(turn), 0.4 * np.sin(turn), -0.5 + 0.01 * turn], axis=1)
    vertices[n_vertices // 2 :: 5] += 1e-4 * rng.normal(size=vertices[n_vertices // 2 :: 5].shape)
    if n_vertices > 2:
        vertices[2] = vertices[1]  # a segment of zero length
    near = vertices[rng.integers(0, n_vertices, 12)] + 1e-3 * rng.normal(size=(12, 3))
    points = np.concatenate([near, rng.uniform(-1.0, 1.0, (12, 3)) + [0.0, 0.0, -1.0], [[0.0, 0.0, -0.45]]])
    poly = R.Polyline(vertices)
    expected = np.array([_scalar_distance(p, vertices) for p in points])
    np.testing.assert_array_equal(poly.distance(points), expected)
    # any seed chunk (the env's hint from the previous step, or none) gives the same bits
    # (and so does the packed path passed flat, ``packed.reshape(-1)``: the same chunk too)
    packed, n_chunks = poly.packed, -(-max(n_vertices - 1, 1) // 16)
    for k, p in enumerate(points):
        for hint in (-1, 0, n_chunks - 1, int(rng.integers(0, n_chunks)), n_chunks):
            d, nearest = R.polyline_distance(p[0], p[1], p[2], packed, 0, n_vertices, hint)
            assert d == expected[k] and 0 <= nearest < n_chunks
            assert R.polyline_distance(p[0], p[1], p[2], packed.reshape(-1), 0, n_vertices, hint) == (d, nearest)
    # a polyline packed after others (as the env's shared rows hold them) reads the same, in
    # rows or flat (``start`` counted in rows either way)
    rows = np.concatenate([np.full((7, 4), 9.0), packed])
    for k in range(len(points)):
        assert R.polyline_distance(*points[k], rows, 7, n_vertices, -1)[0] == expected[k]
        assert R.polyline_distance(*points[k], rows.reshape(-1), 7, n_vertices, -1)[0] == expected[k]


def _segment_distances2(point: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    """Squared distance to each segment with the search's arithmetic (numpy's elementwise IEEE
    operations in the scalar code's order: the same bits)."""
    a, b = vertices[:-1], vertices[1:] - vertices[:-1]
    w = point[None, :] - a
    bb = b[:, 0] * b[:, 0] + b[:, 1] * b[:, 1] + b[:, 2] * b[:, 2]
    dot = w[:, 0] * b[:, 0] + w[:, 1] * b[:, 1] + w[:, 2] * b[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        tt = np.where(bb > 0.0, dot / np.where(bb > 0.0, bb, 1.0), 0.0)
    tt = np.minimum(np.maximum(tt, 0.0), 1.0)
    e = w - tt[:, None] * b
    return e[:, 0] * e[:, 0] + e[:, 1] * e[:, 1] + e[:, 2] * e[:, 2]


def _retraced_circle(n_vertices: int) -> np.ndarray:
    """A circle gone round twice, vertex for vertex (n_vertices // 2 a multiple of 16): every
    chunk has a twin with the same vertices, so every distance is a tie of two chunks."""
    turn = np.linspace(0.0, 2.0 * np.pi, n_vertices // 2, endpoint=False)
    loop = np.stack([0.4 * np.cos(turn), 0.4 * np.sin(turn), np.full_like(turn, -0.5)], axis=1)
    return np.concatenate([loop, loop, loop[:1]])


# the nearest chunk the search returns (the env's hint for the next step) is the seed if it is
# among the nearest, else the first of the nearest: checked with ties (a retraced path, 9 top
# nodes), degenerate capsules (a path that stays at one point; zero-length segments; a
# straight run, whose capsules have radius 0) and points on the path
@pytest.mark.parametrize("case", ["retraced", "one point", "straight with repeats"])
def test_polyline_distance_nearest_chunk_is_the_first_nearest(case: str) -> None:
    rng = np.random.default_rng(7)
    if case == "retraced":
        vertices = _retraced_circle(2 * 4608)
    elif case == "one point":
        vertices = np.tile([[0.1, -0.2, -0.6]], (300, 1))
    else:
        vertices = np.repeat(np.linspace([-0.5, 0.0, -0.5], [0.5, 0.0, -0.5], 150), 3, axis=0)
    n_vertices = vertices.shape[0]
    n_chunks = -(-(n_vertices - 1) // 16)
    packed = R.Polyline(vertices).packed
    points = np.concatenate(
        [vertices[rng.integers(0, n_vertices, 6)], rng.uniform(-0.6, 0.6, (10, 3)) + [0.0, 0.0, -0.5], [[0, 0, -0.5]]]
    )
    for p in points:
        d2 = _segment_distances2(p, vertices)
        per_chunk = np.array([d2[16 * c : 16 * c + 16].min() for c in range(n_chunks)])
        smallest = per_chunk.min()
        nearest = np.flatnonzero(per_chunk == smallest)
        for hint in (-1, 0, n_chunks - 1, int(nearest[-1]), *rng.integers(0, n_chunks, 4).tolist()):
            d, got = R.polyline_distance(p[0], p[1], p[2], packed, 0, n_vertices, hint)
            assert d == math.sqrt(smallest)
            if hint >= 0:
                assert got == (hint if per_chunk[hint] == smallest else nearest[0])
            else:
                assert got in nearest
        if case == "retraced":
            assert len(nearest) >= 2  # the ties this case is for


def test_contour_distance_of_the_circle_is_radial() -> None:
    ref = R.make_reference("circle")
    rng = np.random.default_rng(3)
    angle = rng.uniform(0, 2 * np.pi, 200)
    rad = rng.uniform(0.0, 0.8, 200)
    dz = rng.uniform(-0.2, 0.2, 200)
    pts = np.stack([rad * np.cos(angle), rad * np.sin(angle), -0.5 + dz], axis=1)
    exact = np.hypot(rad - 0.4, dz)
    # the polyline's chord error on this circle is below 4e-8 m
    np.testing.assert_allclose(ref.path.distance(pts), exact, atol=4e-8)


# --- pickling -----------------------------------------------------------------------------


@pytest.mark.parametrize("name", ALL_NAMES)
def test_references_pickle(name: str) -> None:
    ref = R.make_reference(name)
    clone = pickle.loads(pickle.dumps(ref))
    assert type(clone) is type(ref) and clone.name == ref.name and clone.duration == ref.duration
    t = np.linspace(-1.0, ref.duration + 1.0, 333)
    for x, y in zip(ref.sample(t), clone.sample(t), strict=True):
        np.testing.assert_array_equal(x, y)
    pts = np.random.default_rng(0).uniform(-0.5, 0.5, size=(50, 3)) + [0.0, 0.0, -1.0]
    np.testing.assert_array_equal(ref.path.distance(pts), clone.path.distance(pts))


def _numpy_curve(curve: R.CircleCurve | R.GeronoCurve, s: np.ndarray) -> tuple[np.ndarray, ...]:
    """The curves' and TimedPath's numpy expressions before they were compiled (the reference bits)."""
    zero = np.zeros_like(s)
    centre = np.asarray(curve.centre)
    if isinstance(curve, R.CircleCurve):
        span = 2.0 * math.pi * curve.turns
        phi = curve.start_angle + span * s
        cos, sin = np.cos(phi), np.sin(phi)
        p = centre + curve.radius * np.stack([cos, sin, zero], axis=-1)
        dp = curve.radius * span * np.stack([-sin, cos, zero], axis=-1)
        ddp = -curve.radius * span**2 * np.stack([cos, sin, zero], axis=-1)
        alone = np.stack([np.cos(curve.start_angle + 2.0 * math.pi * curve.turns * s), np.sin(phi), zero], axis=-1)
        return p, dp, ddp, centre + curve.radius * alone
    span, a = 2.0 * math.pi, curve.alpha
    phi = curve.start_angle + span * s
    cos, sin, cos2, sin2 = np.cos(phi), np.sin(phi), np.cos(2 * phi), np.sin(2 * phi)
    p = centre + a * np.stack([cos, 0.5 * sin2, zero], axis=-1)
    dp = a * span * np.stack([-sin, cos2, zero], axis=-1)
    ddp = a * span**2 * np.stack([-cos, -2.0 * sin2, zero], axis=-1)
    return p, dp, ddp, centre + a * np.stack([cos, 0.5 * np.sin(2 * phi), zero], axis=-1)


def test_compiled_curves_and_timing_give_numpys_bits() -> None:
    rng = np.random.default_rng(7)
    for k in range(200):
        centre = (float(rng.uniform(-0.3, 0.3)), float(rng.uniform(-0.3, 0.3)), float(rng.choice([-0.5, -0.0, 0.0])))
        size, phase = float(rng.uniform(0.05, 0.5)), float(rng.uniform(-7.0, 7.0))
        curve: R.CircleCurve | R.GeronoCurve
        if k % 2:
            curve = R.CircleCurve(centre, size, phase, turns=float(rng.uniform(0.2, 2.0)))
        else:
            curve = R.GeronoCurve(centre, size, phase)
        shape = [(), (int(rng.integers(1, 500)),), (3, 7)][k % 3]
        s = rng.uniform(-0.2, 1.2, size=shape)
        expected = _numpy_curve(curve, np.asarray(s, dtype=float))
        for got, want in zip((*curve(s), curve.position(s)), expected, strict=True):
            assert got.shape == want.shape and got.tobytes() == want.tobytes(), (k, type(curve).__name__)
        ref = R.TimedPath(curve, float(rng.uniform(1.0, 6.0)), 0.5, 1.0, check_workspace=False)
        t = rng.uniform(-1.0, 8.0, size=shape)
        tau = (np.asarray(t) - ref.rest_before) / ref.motion_time
        q, dq, ddq = R.quintic_timing(tau)
        c, dc, ddc = curve(q)
        sdot, sddot = (dq / ref.motion_time)[..., None], (dds := ddq / ref.motion_time**2)[..., None]
        assert dds.shape == sddot.shape[:-1]
        for got, want in zip(ref.sample(t), (c, dc * sdot, ddc * sdot**2 + dc * sddot), strict=True):
            assert got.tobytes() == want.tobytes(), k
