"""Metrics on synthetic episodes whose answers are known in closed form."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from cspr_gym.metrics import (
    BOUND_TOLERANCE_N,
    METRIC_KEYS,
    Episode,
    compute_time_stats,
    contour_error,
    episode_metrics,
    line_distance,
    step_progress,
    step_response,
    tension_stats,
    tracking_error,
)
from cspr_gym.references import Reference, circle, hold, line, step

# The keys issue 3 requires, written out independently of METRIC_KEYS.
REQUIRED_KEYS = set(
    """
    contour_error_max_m contour_error_rms_m tracking_error_max_m tracking_error_rms_m rise_time_s
    settling_time_s overshoot_pct tension_min_n tension_max_n time_at_lower_bound_s
    time_at_upper_bound_s time_outside_bounds_s time_slack_s torque_max_nm compute_time_mean_us
    compute_time_p99_us
    """.split()
)


def synthetic_episode(
    reference: Reference,
    time: np.ndarray,
    position: np.ndarray,
    tensions: np.ndarray | None = None,
    slack: np.ndarray | None = None,
    compute_times: np.ndarray | None = None,
    commanded_tensions: np.ndarray | None = None,
) -> Episode:
    n = time.size
    return Episode(
        time=time,
        position=position,
        reference_position=reference.sample(time)[0],
        tensions=np.full((n, 3), 20.0) if tensions is None else tensions,
        slack=np.zeros((n, 3), bool) if slack is None else slack,
        torques=np.tile([0.5, -1.5, 1.0], (n, 1)),
        motor_angles=np.zeros((n, 3)),
        motor_speeds=np.zeros((n, 3)),
        rewards=np.zeros(n),
        compute_times=np.full(n, 1e-5) if compute_times is None else compute_times,
        tension_min=5.0,
        tension_max=200.0,
        dt=float(time[1] - time[0]),
        reference=reference,
        commanded_tensions=commanded_tensions,
    )


def along_step(reference: Reference, progress: np.ndarray) -> np.ndarray:
    assert reference.step_from is not None and reference.step_to is not None
    return reference.step_from + progress[:, None] * (reference.step_to - reference.step_from)


# --- step response ----------------------------------------------------------------------


def test_first_order_step_rise_and_settling_time() -> None:
    tau, dt = 0.1, 1e-4
    t = np.arange(1, 20001) * dt
    s = 1.0 - np.exp(-t / tau)
    r = step_response(t, s)
    assert r.rise_time == pytest.approx(tau * math.log(9.0), abs=1e-6)  # 2.197 τ
    assert r.settling_time == pytest.approx(tau * math.log(50.0), abs=1e-6)  # 3.912 τ
    assert r.overshoot_pct == 0.0


def test_second_order_overshoot_and_settling_definition() -> None:
    zeta, wn, dt = 0.5, 10.0, 1e-4
    wd = wn * math.sqrt(1 - zeta**2)
    t = np.arange(1, 30001) * dt
    s = 1.0 - np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta / math.sqrt(1 - zeta**2) * np.sin(wd * t))
    r = step_response(t, s)
    expected = 100.0 * math.exp(-zeta * math.pi / math.sqrt(1 - zeta**2))  # 16.3 %
    assert r.overshoot_pct == pytest.approx(expected, rel=1e-6)
    assert r.settling_time is not None
    after = t >= r.settling_time
    assert np.all(np.abs(s[after] - 1.0) <= 0.02)
    assert np.abs(s[np.nonzero(after)[0][0] - 1] - 1.0) > 0.02


def test_step_metrics_from_an_episode_project_on_the_step_direction() -> None:
    ref = step()
    tau, dt = 0.15, 2e-3
    t = np.arange(1, 1501) * dt
    pos = along_step(ref, 1.0 - np.exp(-t / tau))
    pos[:, 0] += 0.01 * np.sin(t)  # lateral motion does not change the step measures
    m = episode_metrics(synthetic_episode(ref, t, pos))
    assert m["rise_time_s"] == pytest.approx(tau * math.log(9.0), abs=1e-4)
    assert m["settling_time_s"] == pytest.approx(tau * math.log(50.0), abs=1e-4)
    assert m["overshoot_pct"] == 0.0


def test_overshoot_in_percent_of_the_step_and_of_the_final_value() -> None:
    ref = step()  # (0, 0, -0.5) -> (0, 0, -1.5): 1 m step, final value 1.5 m along the step direction
    t = np.arange(1, 1501) * 2e-3
    progress = np.minimum(t / 0.5, 1.0) + 0.03 * np.exp(-((t - 0.8) ** 2) / 0.01)  # peaks 3 cm beyond
    m = episode_metrics(synthetic_episode(ref, t, along_step(ref, progress)))
    assert m["overshoot_pct"] == pytest.approx(3.0, abs=1e-6)
    assert m["overshoot_of_final_value_pct"] == pytest.approx(2.0, abs=1e-6)
    assert m["rise_time_s"] == pytest.approx(0.4, abs=1e-6)  # the bump barely touches the ramp


def test_step_that_never_settles_has_no_settling_time() -> None:
    t = np.arange(1, 101) * 1e-2
    r = step_response(t, 0.5 * t)  # reaches 10 % but never 90 %
    assert r.rise_time is None and r.settling_time is None
    assert step_response(t, np.ones_like(t)).settling_time == 0.0


def test_step_progress_and_bad_steps() -> None:
    s = step_progress(np.array([[0.0, 0.0, -1.0], [1.0, 0.0, -1.5]]), (0, 0, -0.5), (0, 0, -1.5))
    np.testing.assert_allclose(s, [0.5, 1.0])
    with pytest.raises(ValueError, match="must differ"):
        step_progress(np.zeros((1, 3)), (0, 0, 1), (0, 0, 1))
    with pytest.raises(ValueError, match="band"):
        step_response(np.arange(3.0), np.ones(3), band=0.0)


# --- contour and tracking errors ----------------------------------------------------------


def test_contour_error_of_points_offset_from_the_circle() -> None:
    ref = circle()
    phi = np.linspace(0.0, 2.0 * np.pi, 50)
    dr, dz = 0.003, -0.004
    pts = np.stack([(0.4 + dr) * np.cos(phi), (0.4 + dr) * np.sin(phi), np.full_like(phi, -0.5 + dz)], axis=1)
    np.testing.assert_allclose(contour_error(pts, ref), math.hypot(dr, dz), atol=1e-7)
    centre = np.array([[0.0, 0.0, -0.5]])
    np.testing.assert_allclose(contour_error(centre, ref), 0.4, atol=1e-7)


def test_line_distance_versus_segment_distance() -> None:
    ref = line()
    assert ref.line is not None
    a, d = ref.line
    normal = np.cross(d, [0.0, 0.0, 1.0])
    normal /= np.linalg.norm(normal)
    inside = a + 0.3 * d + 0.002 * normal
    beyond = a - 0.1 * d + 0.002 * normal  # before the start point
    np.testing.assert_allclose(line_distance(np.stack([inside, beyond]), a, d), 0.002, atol=1e-12)
    seg = contour_error(np.stack([inside, beyond]), ref)
    assert seg[0] == pytest.approx(0.002, abs=1e-9)
    assert seg[1] == pytest.approx(math.hypot(0.1, 0.002), abs=1e-9)
    with pytest.raises(ValueError, match="direction"):
        line_distance(inside, a, np.zeros(3))


def test_tracking_error_is_time_indexed() -> None:
    p = np.array([[0.0, 0.0, 0.0], [1.0, 2.0, 2.0]])
    np.testing.assert_allclose(tracking_error(p, np.zeros((2, 3))), [0.0, 3.0])


def test_whole_episode_and_motion_only_contour_error() -> None:
    ref = circle()  # motion 1 s .. 6 s of 7 s
    t = np.arange(1, 3501) * 2e-3
    pos = ref.sample(t)[0]
    rest = t < 1.0
    pos[rest, 2] += 0.01  # an error during the first rest only
    m = episode_metrics(synthetic_episode(ref, t, pos))
    assert m["contour_error_max_m"] == pytest.approx(0.01, abs=1e-7)
    assert m["contour_error_rms_m"] == pytest.approx(0.01 * math.sqrt(rest.mean()), abs=1e-6)
    assert m["contour_error_motion_max_m"] == pytest.approx(0.0, abs=1e-7)
    assert m["tracking_error_max_m"] == pytest.approx(0.01, abs=1e-12)
    assert m["contour_error_line_max_m"] is None


def test_line_keys_only_for_a_line() -> None:
    ref = line()
    t = np.arange(1, 2501) * 2e-3
    pos = ref.sample(t)[0]
    assert ref.line is not None
    normal = np.cross(ref.line[1], [0.0, 0.0, 1.0])
    pos += 1e-4 * normal / np.linalg.norm(normal)
    m = episode_metrics(synthetic_episode(ref, t, pos))
    assert m["contour_error_line_max_m"] == pytest.approx(1e-4, rel=1e-9)
    assert m["contour_error_line_rms_m"] == pytest.approx(1e-4, rel=1e-9)
    assert m["contour_error_line_motion_max_m"] == pytest.approx(1e-4, rel=1e-9)
    assert m["contour_error_max_m"] == pytest.approx(1e-4, rel=1e-6)


# --- tensions, torques, compute time -------------------------------------------------------


def test_time_at_and_beyond_the_bounds_is_counted() -> None:
    dt = 2e-3
    tn = np.full((100, 3), 20.0)
    tn[0:10, 0] = 5.0  # at the lower bound
    tn[10:15, 1] = 5.0 + 0.5 * BOUND_TOLERANCE_N  # within the tolerance: still at it
    tn[15:18, 2] = 4.9  # below: outside
    tn[20:22, 0] = 200.0  # at the upper bound
    tn[22:26, 1] = 201.0  # above: outside
    tn[30:35, :] = 5.0  # three cables at once count once
    slack = np.zeros((100, 3), bool)
    slack[40:47, 2] = True
    slack[45:50, 0] = True
    ts = tension_stats(tn, slack, 5.0, 200.0, dt)
    assert ts.time_at_lower_bound == pytest.approx(20 * dt)
    assert ts.time_at_upper_bound == pytest.approx(2 * dt)
    assert ts.time_outside_bounds == pytest.approx(7 * dt)
    assert ts.time_slack == pytest.approx(10 * dt)
    assert ts.tension_min == 4.9 and ts.tension_max == 201.0
    loose = tension_stats(tn, slack, 5.0, 200.0, dt, tolerance=0.2)
    assert loose.time_at_lower_bound == pytest.approx(23 * dt)
    with pytest.raises(ValueError, match="tolerance"):
        tension_stats(tn, slack, 5.0, 200.0, dt, tolerance=-1.0)


def test_commanded_tensions_are_measured_separately() -> None:
    ref = hold()
    t = np.arange(1, 51) * 2e-3
    commanded = np.full((50, 3), 12.0)
    commanded[:20, 1] = 5.0  # 20 samples commanded at T_min while the plant stays at 20 N
    m = episode_metrics(synthetic_episode(ref, t, ref.sample(t)[0], commanded_tensions=commanded))
    assert m["commanded_time_at_lower_bound_s"] == pytest.approx(20 * 2e-3)
    assert m["commanded_time_at_upper_bound_s"] == 0.0 and m["commanded_time_outside_bounds_s"] == 0.0
    assert m["time_at_lower_bound_s"] == 0.0
    with pytest.raises(ValueError, match="commanded_tensions"):
        synthetic_episode(ref, t, ref.sample(t)[0], commanded_tensions=np.zeros((3, 3)))


def test_compute_time_stats_in_microseconds() -> None:
    c = np.linspace(1e-6, 100e-6, 100)
    mean, p99 = compute_time_stats(c)
    assert mean == pytest.approx(50.5)
    assert p99 == pytest.approx(99.01)
    assert compute_time_stats(np.array([])) == (None, None)


def test_episode_metrics_keys_and_json_safety() -> None:
    ref = hold()
    t = np.arange(1, 101) * 2e-3
    pos = ref.sample(t)[0]
    m = episode_metrics(synthetic_episode(ref, t, pos))
    assert tuple(m) == METRIC_KEYS
    assert REQUIRED_KEYS <= set(m)
    json.dumps(m, allow_nan=False)
    assert m["rise_time_s"] is None and m["overshoot_pct"] is None and m["settling_time_s"] is None
    assert m["contour_error_motion_max_m"] is None  # hold has no motion
    assert m["torque_max_nm"] == 1.5
    assert m["steps"] == 100 and m["terminated"] == 0
    assert m["commanded_time_at_lower_bound_s"] is None  # no commanded tensions recorded
    assert m["duration_s"] == pytest.approx(0.2)


def test_episode_rejects_inconsistent_arrays() -> None:
    ref = hold()
    t = np.arange(1, 11) * 2e-3
    with pytest.raises(ValueError, match="position must have shape"):
        synthetic_episode(ref, t, np.zeros((9, 3)))
    with pytest.raises(ValueError, match="compute_times"):
        synthetic_episode(ref, t, np.zeros((10, 3)), compute_times=np.zeros(3))


def test_path_coverage_sees_the_part_of_the_path_a_parked_mass_skipped() -> None:
    """A mass that stays at the start of a line has no contour error but a coverage error of up
    to the line's length; a mass on the reference has neither."""
    from cspr_gym.metrics import path_coverage

    reference = np.linspace([0.0, 0.0, -0.5], [0.0, 0.0, -0.9], 201)
    parked = np.repeat(reference[:1], 201, axis=0)
    assert np.max(path_coverage(parked, reference)) == pytest.approx(0.4)
    assert np.max(path_coverage(reference, reference)) == pytest.approx(0.0, abs=1e-12)
    lagging = np.concatenate([np.repeat(reference[:1], 20, axis=0), reference])  # 20 samples late, then all of it
    assert np.max(path_coverage(lagging, reference)) == pytest.approx(0.0, abs=1e-12)
    assert np.max(path_coverage(lagging[:-20], reference)) == pytest.approx(0.04)  # stopped 20 samples short
