"""The paper's performance measures (Section 4.2), from a recorded episode. Pure functions.

An :class:`Episode` holds what one run of a controller on one reference produced, sampled once
per agent step; :func:`episode_metrics` turns it into the flat, JSON-safe dictionary that
``cspr evaluate`` prints and writes (keys in :data:`METRIC_KEYS`).

Conventions. Sample k is the state at ``time[k]`` (s), right after the torques ``torques[k]``
(N·m) acted over the agent period ``dt`` that ends there; the initial rest state at t = 0 is not
a sample. A duration metric ("time at the lower bound") counts the samples where the condition
holds and multiplies by ``dt``. Positions are the *true* positions of the mass (m), never the
encoders' estimate.

Which samples the contour error's main keys use: the **whole episode**, rests included. The
paper adds the rests "for evaluating the steady state controller response", so they belong to
the test; ``contour_error_motion_*`` restrict it to ``reference.motion_start ≤ t ≤
reference.motion_end``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cspr_gym.references import Polyline, Reference

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: A tension within this distance of a bound (N) is *at* the bound; farther beyond it is *outside*.
BOUND_TOLERANCE_N = 1e-3
#: Band of the settling time, as a fraction of the step size.
SETTLING_BAND = 0.02

#: The keys of :func:`episode_metrics`, in the order tables print them (SI units in the names).
METRIC_KEYS = (
    "contour_error_max_m",
    "contour_error_rms_m",
    "tracking_error_max_m",
    "tracking_error_rms_m",
    "rise_time_s",
    "settling_time_s",
    "overshoot_pct",
    "tension_min_n",
    "tension_max_n",
    "time_at_lower_bound_s",
    "time_at_upper_bound_s",
    "time_outside_bounds_s",
    "time_slack_s",
    "torque_max_nm",
    "compute_time_mean_us",
    "compute_time_p99_us",
    # additional keys
    "contour_error_motion_max_m",
    "contour_error_motion_rms_m",
    "contour_error_line_max_m",
    "contour_error_line_rms_m",
    "contour_error_line_motion_max_m",
    "contour_error_line_motion_rms_m",
    "path_coverage_max_m",
    "path_coverage_rms_m",
    "overshoot_of_final_value_pct",
    "commanded_time_at_lower_bound_s",
    "commanded_time_at_upper_bound_s",
    "commanded_time_outside_bounds_s",
    "tension_violation_integral_ns",
    "tension_violation_max_n",
    "duration_s",
    "steps",
    "terminated",
    "qp_failures",
)


@dataclass(frozen=True)
class Episode:
    """One recorded run of a controller on a reference; arrays have one row per agent step.

    Attributes:
        time: ``(N,)`` time of each sample (s).
        position: ``(N, 3)`` true position of the mass (m).
        reference_position: ``(N, 3)`` reference position at the same times (m).
        tensions: ``(N, 3)`` cable tensions (N).
        slack: ``(N, 3)`` True where a cable was slack during the step.
        torques: ``(N, 3)`` motor torques applied (after saturation), N·m.
        motor_angles, motor_speeds: ``(N, 3)`` true motor angles (rad) and speeds (rad/s).
        rewards: ``(N,)`` the env's rewards.
        compute_times: ``(N,)`` wall time of each ``predict`` call (s).
        tension_min, tension_max: the tension bounds (N).
        dt: agent period (s).
        reference: the tracked reference (its path, motion interval, step, line).
        termination_reason: None when the episode ran to the reference's end, else the env's reason.
        commanded_tensions: ``(N, 3)`` the tensions the controller commanded (N), when it reports
            them as ``last_tensions`` (the MPC and the PID do), else None. Eq. 15 turns them into
            torques; the plant's tensions differ from them by the drums' inertia and friction.
        qp_failures: QPs the controller could not solve in the episode, when it counts them as
            ``qp_failures`` (the MPCs do), else None.
    """

    time: FloatArray
    position: FloatArray
    reference_position: FloatArray
    tensions: FloatArray
    slack: BoolArray
    torques: FloatArray
    motor_angles: FloatArray
    motor_speeds: FloatArray
    rewards: FloatArray
    compute_times: FloatArray
    tension_min: float
    tension_max: float
    dt: float
    reference: Reference = field(repr=False)
    termination_reason: str | None = None
    commanded_tensions: FloatArray | None = None
    qp_failures: int | None = None

    def __post_init__(self) -> None:
        n = np.shape(self.time)
        if len(n) != 1 or n[0] < 1:
            raise ValueError(f"time must be a non-empty 1-D array (s), got shape {n}")
        for name in ("position", "reference_position", "tensions", "slack", "torques", "motor_angles", "motor_speeds"):
            if np.shape(getattr(self, name)) != (n[0], 3):
                raise ValueError(f"{name} must have shape ({n[0]}, 3), got {np.shape(getattr(self, name))}")
        for name in ("rewards", "compute_times"):
            if np.shape(getattr(self, name)) != n:
                raise ValueError(f"{name} must have shape ({n[0]},), got {np.shape(getattr(self, name))}")
        if not (self.dt > 0.0 and self.tension_min < self.tension_max):
            raise ValueError(
                f"need dt > 0 (s) and tension_min < tension_max (N), got {self.dt}, {self.tension_min}, "
                f"{self.tension_max}"
            )
        if self.commanded_tensions is not None and np.shape(self.commanded_tensions) != (n[0], 3):
            raise ValueError(f"commanded_tensions must have shape ({n[0]}, 3), got {np.shape(self.commanded_tensions)}")
        if not isinstance(self.reference, Reference):
            raise ValueError(f"reference must be a Reference, got {type(self.reference).__name__}")

    @property
    def motion_mask(self) -> BoolArray:
        """Samples within the reference's motion interval [motion_start, motion_end]."""
        return motion_mask(self.time, self.reference)


# --- path and tracking errors ----------------------------------------------------------


def contour_error(positions: ArrayLike, reference: Reference) -> FloatArray:
    """Distance (m) from each position to the nearest point of the reference's geometric path.

    Exact point-to-polyline distance (``reference.path.distance``), the paper's contour error.
    """
    return reference.path.distance(np.asarray(positions, dtype=float))


def path_coverage(positions: ArrayLike, reference_positions: ArrayLike) -> FloatArray:
    """Distance (m) from each reference position to the nearest point of the mass's trajectory.

    The contour error's other side: the contour error measures how far the mass strays from the
    path, but a mass that stays at the start of a path, or turns back before a part of it it cannot
    reach, has no contour error; its path coverage is the distance between the part of the path it
    skipped and where it went. The trajectory is the polyline through the sampled positions (exact
    point-to-polyline distance, as for the contour error).
    """
    trajectory = Polyline(np.asarray(positions, dtype=float))
    return trajectory.distance(np.asarray(reference_positions, dtype=float))


def line_distance(positions: ArrayLike, point: ArrayLike, direction: ArrayLike) -> FloatArray:
    """Distance (m) from each position to the infinite line through ``point`` along ``direction``.

    For the straight-line test the paper's numbers match this distance rather than the distance
    to the segment: they differ only where the mass is beyond an end point, e.g. when a lagging
    controller overshoots the end point after the motion (the MPC: 0.68 mm, against 0.07 mm on the line).
    """
    p = np.asarray(positions, dtype=float)
    d = np.asarray(direction, dtype=float)
    norm = float(np.linalg.norm(d))
    if not (np.isfinite(norm) and norm > 0.0):
        raise ValueError(f"direction must be a finite non-zero 3-D vector, got {direction!r}")
    d = d / norm
    w = p - np.asarray(point, dtype=float)
    return np.linalg.norm(w - (w @ d)[..., None] * d, axis=-1)


def tracking_error(positions: ArrayLike, reference_positions: ArrayLike) -> FloatArray:
    """Time-indexed tracking error |p(t) − p_ref(t)| (m) of each sample."""
    return np.linalg.norm(np.asarray(positions, dtype=float) - np.asarray(reference_positions, dtype=float), axis=-1)


def motion_mask(time: ArrayLike, reference: Reference) -> BoolArray:
    """True for the samples with ``reference.motion_start ≤ t ≤ reference.motion_end`` (s)."""
    t = np.asarray(time, dtype=float)
    eps = 1e-9  # sample times are multiples of dt; guard the end points against rounding
    return (t >= reference.motion_start - eps) & (t <= reference.motion_end + eps)


def max_rms(values: ArrayLike) -> tuple[float | None, float | None]:
    """Maximum and root mean square of ``values``; (None, None) for no values."""
    v = np.asarray(values, dtype=float)
    if v.size == 0:
        return None, None
    return float(np.max(v)), float(np.sqrt(np.mean(v**2)))


# --- step response ---------------------------------------------------------------------


@dataclass(frozen=True)
class StepResponse:
    """Step-response measures; None where the response never gets there."""

    #: Time from the first reaching of 10 % of the step to the first reaching of 90 % (s).
    rise_time: float | None
    #: Time after the step from which the response stays within ±2 % of the step around the target (s).
    settling_time: float | None
    #: Largest excursion beyond the target, in % of the step size (0 when none).
    overshoot_pct: float | None
    #: The same excursion in % of the target's coordinate along the step direction (see step_response).
    overshoot_of_final_value_pct: float | None = None


def step_progress(positions: ArrayLike, step_from: ArrayLike, step_to: ArrayLike) -> FloatArray:
    """Fraction of the step covered: s = (p − p_from)·(p_to − p_from)/|p_to − p_from|².

    0 at the start, 1 at the target; the position projected on the step direction.
    """
    a, b = np.asarray(step_from, dtype=float), np.asarray(step_to, dtype=float)
    delta = b - a
    size2 = float(delta @ delta)
    if not size2 > 0.0:
        raise ValueError(f"step_from and step_to must differ, got {a.tolist()} and {b.tolist()}")
    return (np.asarray(positions, dtype=float) - a) @ delta / size2


def _first_crossing(time: FloatArray, s: FloatArray, level: float) -> float | None:
    """First time s reaches ``level`` (rising), linearly interpolated between samples."""
    above = np.nonzero(s >= level)[0]
    if above.size == 0:
        return None
    k = int(above[0])
    if k == 0:
        return float(time[0])
    t0, t1, s0, s1 = time[k - 1], time[k], s[k - 1], s[k]
    return float(t0 + (level - s0) * (t1 - t0) / (s1 - s0))


def step_response(
    time: ArrayLike,
    progress: ArrayLike,
    step_time: float = 0.0,
    band: float = SETTLING_BAND,
    final_value_in_steps: float | None = None,
) -> StepResponse:
    """Rise time, settling time and overshoot of a step response.

    ``progress`` is the fraction of the step covered (see :func:`step_progress`), the step
    applied at ``step_time`` (s); the response is taken to start from 0 at ``step_time``.

    - Rise time (s): from the first time the response reaches 10 % of the step to the first time
      it reaches 90 % (crossings interpolated linearly between samples).
    - Settling time (s), measured from ``step_time``: the time after which |s − 1| ≤ ``band``
      (2 % of the step) holds for every later sample; the crossing into the band is interpolated.
      0 if the response is always within the band, None if the last sample is outside it.
    - Overshoot (%): 100·max(0, max_t s(t) − 1), the largest excursion beyond the *target*
      (the reference, not the final measured value), in % of the step size.
    - Overshoot of the final value (%): the same excursion in % of the target's coordinate along
      the step direction, ``final_value_in_steps`` (that coordinate divided by the step size;
      None: not computed). The paper's "exceeding the steady state value of just 1.95 %" reads
      this way: for the descent to z = -1.5 m it is the overshoot in m divided by 1.5 m.
    """
    t = np.asarray(time, dtype=float)
    s = np.asarray(progress, dtype=float)
    if t.shape != s.shape or t.ndim != 1 or t.size == 0:
        raise ValueError(f"time and progress must be 1-D arrays of the same non-zero length, got {t.shape}, {s.shape}")
    if not (0.0 < band < 1.0):
        raise ValueError(f"band must be a fraction in (0, 1), got {band!r}")
    t10, t90 = _first_crossing(t, s, 0.1), _first_crossing(t, s, 0.9)
    rise = None if t10 is None or t90 is None else t90 - t10
    outside = np.nonzero(np.abs(s - 1.0) > band)[0]
    settling: float | None
    if outside.size == 0:
        settling = 0.0
    elif outside[-1] == s.size - 1:
        settling = None
    else:
        k = int(outside[-1])
        e0, e1 = abs(s[k] - 1.0), abs(s[k + 1] - 1.0)
        settling = float(t[k] + (e0 - band) * (t[k + 1] - t[k]) / (e0 - e1) - step_time)
    overshoot = 100.0 * max(0.0, float(np.max(s)) - 1.0)
    of_final = None
    if final_value_in_steps is not None and final_value_in_steps != 0.0:
        of_final = overshoot / abs(final_value_in_steps)
    return StepResponse(rise, settling, overshoot, of_final)


# --- tensions, torques, compute time ----------------------------------------------------


@dataclass(frozen=True)
class TensionStats:
    """Tension measures over an episode (N, s)."""

    tension_min: float
    tension_max: float
    time_at_lower_bound: float
    time_at_upper_bound: float
    time_outside_bounds: float
    time_slack: float


def tension_stats(
    tensions: ArrayLike,
    slack: ArrayLike,
    tension_min: float,
    tension_max: float,
    dt: float,
    tolerance: float = BOUND_TOLERANCE_N,
) -> TensionStats:
    """Extremes of the tensions and the time spent at, beyond and off the bounds.

    A sample counts (for ``dt`` s) when **at least one** cable satisfies the condition:

    - at the lower bound: |T_i − T_min| ≤ ``tolerance`` (N); at the upper: |T_i − T_max| ≤ ``tolerance``;
    - outside the bounds: T_i < T_min − ``tolerance`` or T_i > T_max + ``tolerance``
      (so "at" and "outside" never overlap for a cable);
    - slack: the env flagged the cable slack at the end of the control period (one sample per period:
      with elastic cables a trough inside a period is not seen, docs/controllers.md's fall limit).

    The tolerance (default :data:`BOUND_TOLERANCE_N` = 1e-3 N) applies to the plant's tensions;
    a controller that commands exactly T_min still sees the plant's tensions differ from it by
    the drums' inertia and friction terms of Eq. 15, so pass a larger one to count near-saturation.
    """
    tn = np.asarray(tensions, dtype=float)
    sl = np.asarray(slack, dtype=bool)
    if tn.ndim != 2 or tn.shape[0] == 0 or sl.shape != tn.shape:
        raise ValueError(f"tensions and slack must be equal (N >= 1, n_cables) arrays, got {tn.shape}, {sl.shape}")
    if not (tolerance >= 0.0 and dt > 0.0):
        raise ValueError(f"need tolerance >= 0 (N) and dt > 0 (s), got {tolerance!r}, {dt!r}")
    at_low = np.any(np.abs(tn - tension_min) <= tolerance, axis=1)
    at_high = np.any(np.abs(tn - tension_max) <= tolerance, axis=1)
    outside = np.any((tn < tension_min - tolerance) | (tn > tension_max + tolerance), axis=1)
    return TensionStats(
        tension_min=float(np.min(tn)),
        tension_max=float(np.max(tn)),
        time_at_lower_bound=float(np.count_nonzero(at_low) * dt),
        time_at_upper_bound=float(np.count_nonzero(at_high) * dt),
        time_outside_bounds=float(np.count_nonzero(outside) * dt),
        time_slack=float(np.count_nonzero(np.any(sl, axis=1)) * dt),
    )


def tension_violation(tensions: ArrayLike, tension_min: float, tension_max: float, dt: float) -> tuple[float, float]:
    """How far the tensions leave [T_min, T_max]: the integral over time of the violation summed
    over the cables, Σ_i ∫ max(0, T_min − T_i, T_i − T_max) dt (N·s), and its largest value on any
    cable (N). Both 0 when every tension stays within the bounds."""
    tn = np.asarray(tensions, dtype=float)
    violation = np.maximum(0.0, np.maximum(tension_min - tn, tn - tension_max))
    return float(violation.sum() * dt), float(violation.max(initial=0.0))


def compute_time_stats(compute_times: ArrayLike) -> tuple[float | None, float | None]:
    """Mean and 99th percentile of the per-step compute times, in µs (input in s)."""
    c = np.asarray(compute_times, dtype=float)
    if c.size == 0:
        return None, None
    return float(np.mean(c) * 1e6), float(np.percentile(c, 99.0) * 1e6)


# --- everything at once ----------------------------------------------------------------


def _json_float(value: float | None) -> float | None:
    """A Python float, or None for None / NaN / inf (JSON has no NaN)."""
    if value is None:
        return None
    v = float(value)
    return v if math.isfinite(v) else None


def episode_metrics(episode: Episode, bound_tolerance: float = BOUND_TOLERANCE_N) -> dict[str, float | int | None]:
    """All metrics of an episode as a flat JSON-safe dict with the keys :data:`METRIC_KEYS`.

    - ``contour_error_max_m`` / ``_rms_m``: contour error (:func:`contour_error`) over the whole
      episode; ``contour_error_motion_*`` over the motion interval only (None without motion).
    - ``contour_error_line_*``: for a straight-line reference, the distance to the infinite line
      (:func:`line_distance`), whole episode and motion only — the paper's straight-line numbers
      match this one; None for other references.
    - ``tracking_error_*``: |p − p_ref| at the same time (:func:`tracking_error`).
    - ``path_coverage_max_m`` / ``_rms_m``: over every sample, the distance from the reference
      position to the mass's trajectory (:func:`path_coverage`): large where the mass skipped a
      part of the path, which the contour error does not see.
    - ``rise_time_s``, ``settling_time_s``, ``overshoot_pct``, ``overshoot_of_final_value_pct``:
      for a step reference only (:func:`step_response` on the position projected on the step
      direction, the world origin at the anchors' plane), else None.
    - tension keys: :func:`tension_stats` of the plant's tensions with ``bound_tolerance`` (N);
      ``commanded_time_*``: the same on the commanded tensions (None when the controller does
      not report them). ``torque_max_nm``: max |C_m| applied.
    - ``compute_time_*_us``: per ``predict`` call.
    - ``duration_s``, ``steps``: what was simulated; ``terminated``: 1 if the env ended the
      episode early (left the workspace, non-finite state), else 0.
    - ``qp_failures``: QPs the controller could not solve (the MPCs count them), else None.
    """
    ref = episode.reference
    moving = episode.motion_mask
    ce = contour_error(episode.position, ref)
    ce_max, ce_rms = max_rms(ce)
    ce_motion_max, ce_motion_rms = max_rms(ce[moving])
    line_max = line_rms = line_motion_max = line_motion_rms = None
    if ref.line is not None:
        dl = line_distance(episode.position, *ref.line)
        line_max, line_rms = max_rms(dl)
        line_motion_max, line_motion_rms = max_rms(dl[moving])
    te_max, te_rms = max_rms(tracking_error(episode.position, episode.reference_position))
    coverage_max, coverage_rms = max_rms(path_coverage(episode.position, episode.reference_position))
    step = StepResponse(None, None, None)
    if ref.step_from is not None and ref.step_to is not None:
        progress = step_progress(episode.position, ref.step_from, ref.step_to)
        final = float(step_progress(ref.step_to, np.zeros(3), ref.step_to - ref.step_from))  # target along d / |Δ|
        step = step_response(episode.time, progress, step_time=ref.motion_start, final_value_in_steps=final)
    ts = tension_stats(
        episode.tensions, episode.slack, episode.tension_min, episode.tension_max, episode.dt, bound_tolerance
    )
    commanded = None
    if episode.commanded_tensions is not None:
        no_slack = np.zeros(episode.commanded_tensions.shape, dtype=bool)
        commanded = tension_stats(
            episode.commanded_tensions, no_slack, episode.tension_min, episode.tension_max, episode.dt, bound_tolerance
        )
    ct_mean, ct_p99 = compute_time_stats(episode.compute_times)
    violation_ns, violation_max = tension_violation(
        episode.tensions, episode.tension_min, episode.tension_max, episode.dt
    )
    values: dict[str, float | None] = {
        "contour_error_max_m": ce_max,
        "contour_error_rms_m": ce_rms,
        "tracking_error_max_m": te_max,
        "tracking_error_rms_m": te_rms,
        "rise_time_s": step.rise_time,
        "settling_time_s": step.settling_time,
        "overshoot_pct": step.overshoot_pct,
        "tension_min_n": ts.tension_min,
        "tension_max_n": ts.tension_max,
        "time_at_lower_bound_s": ts.time_at_lower_bound,
        "time_at_upper_bound_s": ts.time_at_upper_bound,
        "time_outside_bounds_s": ts.time_outside_bounds,
        "time_slack_s": ts.time_slack,
        "torque_max_nm": float(np.max(np.abs(episode.torques))),
        "compute_time_mean_us": ct_mean,
        "compute_time_p99_us": ct_p99,
        "contour_error_motion_max_m": ce_motion_max,
        "contour_error_motion_rms_m": ce_motion_rms,
        "contour_error_line_max_m": line_max,
        "contour_error_line_rms_m": line_rms,
        "contour_error_line_motion_max_m": line_motion_max,
        "contour_error_line_motion_rms_m": line_motion_rms,
        "path_coverage_max_m": coverage_max,
        "path_coverage_rms_m": coverage_rms,
        "overshoot_of_final_value_pct": step.overshoot_of_final_value_pct,
        "commanded_time_at_lower_bound_s": None if commanded is None else commanded.time_at_lower_bound,
        "commanded_time_at_upper_bound_s": None if commanded is None else commanded.time_at_upper_bound,
        "commanded_time_outside_bounds_s": None if commanded is None else commanded.time_outside_bounds,
        "tension_violation_integral_ns": violation_ns,
        "tension_violation_max_n": violation_max,
        "duration_s": float(episode.time[-1]),
    }
    out: dict[str, float | int | None] = {key: _json_float(v) for key, v in values.items()}
    out["steps"] = int(episode.time.size)
    out["terminated"] = int(episode.termination_reason is not None)
    out["qp_failures"] = episode.qp_failures
    assert tuple(out) == METRIC_KEYS
    return out
