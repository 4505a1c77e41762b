"""The controllers beyond the paper: the exact box QP solver, the plant-tension guarantee,
``mpc-ff`` and ``pid-bounded`` (docs/controllers.md), on fast paths built from the public
``Reference`` classes: the paper's circle in 1.5 s (its inverse dynamics needs T < T_min) and
fast vertical moves with dwells (0.4 s moves between z = -0.5 and -1.3 m)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import qpsolvers
from numpy.typing import ArrayLike, NDArray

from cspr_gym import physics
from cspr_gym.baselines import CONTROLLERS
from cspr_gym.baselines.boxqp import solve_box_qp3
from cspr_gym.baselines.mpc import MPC, _ceiling_map
from cspr_gym.baselines.pid import BoundedPID
from cspr_gym.baselines.registry import (
    MPC_FF_CEILING_DEPTH,
    controller_env_kwargs,
    evaluate,
    make_controller,
    mpc_ff_options,
)
from cspr_gym.config import SimulationConfig
from cspr_gym.metrics import Episode, contour_error
from cspr_gym.params import RobotParams
from cspr_gym.references import CircleCurve, Hold, Polyline, Reference, TimedPath, quintic_timing
from cspr_gym.scenarios import make_env

PARAMS = RobotParams()
FloatArray = NDArray[np.float64]
#: How far the nominal plant's tensions may leave [T_min, T_max] under the guarantee (N): the
#: drift of the tensions within one control period of held torques (docs/controllers.md).
GUARANTEE_TOLERANCE = 0.01


class VerticalMoves(Reference):
    """Rest-to-rest quintic moves along z between ``levels`` (m), each ``move_time`` s, then a dwell."""

    def __init__(self, levels: ArrayLike, move_time: float, dwell: float) -> None:
        self.name = "vertical-moves"
        self.points = np.array([[0.0, 0.0, z] for z in np.asarray(levels, dtype=float)])
        self.move_time, self.dwell, self.rest = move_time, dwell, 0.5
        moves = len(self.points) - 1
        self.duration = 2 * self.rest + moves * (move_time + dwell)
        self.motion_start, self.motion_end = self.rest, self.rest + moves * (move_time + dwell)
        self.initial_position = self.points[0].copy()
        self.path = Polyline(self.points)

    def sample(self, t: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        tt = np.asarray(t, dtype=float)
        span = self.move_time + self.dwell
        k = np.clip(((tt - self.rest) // span).astype(int), 0, len(self.points) - 2)
        s, ds, dds = quintic_timing((tt - self.rest - k * span) / self.move_time)
        a, d = self.points[k], self.points[k + 1] - self.points[k]
        started = (tt >= self.rest)[..., None]
        position = np.where(started, a + s[..., None] * d, self.points[0])
        velocity = np.where(started, ds[..., None] / self.move_time * d, 0.0)
        acceleration = np.where(started, dds[..., None] / self.move_time**2 * d, 0.0)
        return position, velocity, acceleration


def vertical_moves() -> VerticalMoves:
    return VerticalMoves([-0.5, -1.3, -0.5, -1.3, -0.5], move_time=0.4, dwell=0.4)


def fast_circle() -> TimedPath:
    """The paper's circle (Test 2) in 1.5 s instead of 5 s: it needs T < T_min."""
    return TimedPath(CircleCurve((0.0, 0.0, -0.5), 0.4, math.pi / 2), 1.5, 1.0, 1.0, name="circle-1.5s")


class HelixCurve:
    """Descending helix: radius 0.25 m about (0, 0.05), from z = -0.6 m down 0.5 m in 2 turns."""

    def __call__(self, s: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        s = np.asarray(s, dtype=float)
        span, radius, drop = 4.0 * math.pi, 0.25, 0.5
        cos, sin, one = np.cos(span * s), np.sin(span * s), np.ones_like(s)
        p = np.stack([radius * cos, 0.05 + radius * sin, -0.6 - drop * s], axis=-1)
        dp = np.stack([-radius * span * sin, radius * span * cos, -drop * one], axis=-1)
        ddp = np.stack([-radius * span**2 * cos, -radius * span**2 * sin, 0.0 * one], axis=-1)
        return p, dp, ddp


def circle(motion_time: float) -> TimedPath:
    """The paper's circle (Test 2) in ``motion_time`` s instead of 5 s."""
    return TimedPath(
        CircleCurve((0.0, 0.0, -0.5), 0.4, math.pi / 2), motion_time, 1.0, 1.0, name=f"circle-{motion_time}s"
    )


#: The fast paths of docs/controllers.md's table (``python tests/test_controllers.py`` prints it).
FAST_PATHS = {
    "circle 5 s": lambda: circle(5.0),
    "circle 2 s": lambda: circle(2.0),
    "circle 1.5 s": lambda: circle(1.5),
    "vertical moves": vertical_moves,
    "helix 4 s": lambda: TimedPath(HelixCurve(), 4.0, 1.0, 1.0, name="helix"),
}


def run(name: str, reference: Reference | str) -> Episode:
    episode, _ = evaluate(name, reference, seed=0)
    return episode


# --- the exact box QP ------------------------------------------------------------------------


def _recorded_problems() -> list[tuple[FloatArray, ...]]:
    """The QPs the paper's MPC and ``mpc-ff`` solve on the step and the fast paths (nominal)."""
    problems: list[tuple[FloatArray, ...]] = []
    for name, reference in (("mpc", "step"), ("mpc", fast_circle()), ("mpc-ff", vertical_moves())):
        env = make_env(reference, **controller_env_kwargs(name))
        u = env.unwrapped
        ctrl = make_controller(name, u.nominal_params, u.observation_structure)
        obs, _ = env.reset(seed=0)
        done = False
        while not done:
            action, _ = ctrl.predict(obs)
            problems.append(tuple(a.copy() for a in ctrl._step_arrays))
            obs, _, terminated, truncated, _ = env.step(action)
            done = terminated or truncated
    return problems


@pytest.mark.slow
def test_box_solver_matches_daqp_on_recorded_problems() -> None:
    problems = _recorded_problems()
    assert len(problems) > 5000
    active = 0
    for hessian, linear, lower, upper in problems:
        exact = solve_box_qp3(hessian, linear, lower, upper)
        reference = qpsolvers.solve_qp(hessian, linear, lb=lower, ub=upper, solver="daqp")
        assert exact is not None and reference is not None
        np.testing.assert_allclose(exact, reference, rtol=0, atol=1e-9 * (1.0 + np.abs(reference).max()))
        active += bool(np.any(np.isclose(exact, lower, atol=1e-12) | np.isclose(exact, upper, atol=1e-12)))
    assert active > 100  # the recorded problems include bound-active ones


def test_box_solver_random_problems_and_errors() -> None:
    rng = np.random.default_rng(0)
    for _ in range(500):
        a = rng.normal(size=(3, 3))
        hessian = a @ a.T + 0.01 * np.eye(3)
        linear = rng.normal(scale=3.0, size=3)
        lower = rng.normal(size=3) - 0.5
        upper = lower + rng.uniform(0.0, 2.0, size=3)
        exact = solve_box_qp3(hessian, linear, lower, upper)
        reference = qpsolvers.solve_qp(hessian, linear, lb=lower, ub=upper, solver="daqp")
        assert exact is not None and reference is not None
        np.testing.assert_allclose(exact, reference, rtol=0, atol=1e-9 * (1.0 + np.abs(reference).max()))
    assert solve_box_qp3(np.eye(3), np.zeros(3), np.ones(3), np.zeros(3)) is None  # empty box
    with pytest.raises(ValueError, match="3 variables"):
        solve_box_qp3(np.eye(2), np.zeros(2), np.zeros(2), np.ones(2))


def test_box_solver_is_named_and_needs_one_move() -> None:
    structure = SimulationConfig().observation_structure
    assert MPC(PARAMS, structure).solver == "box3"
    with pytest.raises(ValueError, match="name a qpsolvers backend"):
        MPC(PARAMS, structure, control_horizon=3)
    assert MPC(PARAMS, structure, control_horizon=3, solver="daqp").solver == "daqp"


# --- the plant-tension guarantee (nominal robot) ------------------------------------------------


@pytest.mark.parametrize("reference", [fast_circle, vertical_moves], ids=["fast-circle", "vertical-moves"])
def test_plant_tension_guarantee(reference: type) -> None:
    """With the guarantee the plant's tensions stay in the bounds (tolerance above) while the
    commanded ones sit at T_min; without it (the paper's Eq. 15) they leave the bounds."""
    paper = run("mpc", reference())
    guaranteed = run("mpc-guarantee", reference())
    for episode in (paper, guaranteed):
        assert episode.commanded_tensions is not None
        assert np.mean(np.any(episode.commanded_tensions <= PARAMS.tension_min + 1e-9, axis=1)) > 0.02
    assert paper.tensions.min() < PARAMS.tension_min - 0.1
    assert guaranteed.tensions.min() >= PARAMS.tension_min - GUARANTEE_TOLERANCE
    assert guaranteed.tensions.max() <= PARAMS.tension_max + GUARANTEE_TOLERANCE
    assert guaranteed.commanded_tensions is not None
    assert np.abs(guaranteed.tensions - guaranteed.commanded_tensions).max() < GUARANTEE_TOLERANCE


@pytest.mark.parametrize("name", ["mpc-ff", "pid-bounded"])
def test_bounded_controllers_keep_the_bounds_and_the_workspace(name: str) -> None:
    """Fast vertical moves: no early end (the PIDs of the paper leave the workspace), commanded
    tensions within the bounds in every step, plant tensions within the guarantee's tolerance."""
    episode = run(name, vertical_moves())
    assert episode.termination_reason is None
    assert run("pid-antiwindup", vertical_moves()).termination_reason == "left_workspace"
    commanded = episode.commanded_tensions
    assert commanded is not None and commanded.shape == episode.tensions.shape
    assert commanded.min() >= PARAMS.tension_min and commanded.max() <= PARAMS.tension_max
    assert episode.tensions.min() >= PARAMS.tension_min - GUARANTEE_TOLERANCE


# --- mpc-ff ---------------------------------------------------------------------------------


def _rms(episode: Episode) -> float:
    return float(np.sqrt(np.mean(contour_error(episode.position, episode.reference) ** 2)))


@pytest.mark.parametrize(("reference", "margin"), [("circle", 0.0), ("lemniscate", None), ("line", None)])
def test_mpc_ff_is_at_the_feedforward_floor(reference: str, margin: float | None) -> None:
    """On the nominal robot the feed-forward alone tracks the paper's paths to micrometres; the
    MPC's correction costs at most a micrometre on top (the paper's MPC: 0.1-1 mm). ``mpc-ff``
    keeps its tensions 1 N inside the bounds, and the circle needs 5.43 N, so on the circle the
    same controller without the margin is checked."""
    floor = _rms(run("feedforward", reference))
    if margin is None:
        ff = run("mpc-ff", reference)
    else:

        def factory(params: RobotParams, structure: dict[str, slice]) -> MPC:
            return MPC(params, structure, feedforward=True, preview=True, tension_guarantee=True, tension_margin=margin)

        ff, _ = evaluate(factory, reference, seed=0, **MPC.env_requirements(90))
    assert _rms(ff) <= floor + 1e-6
    assert _rms(ff) < 0.01 * _rms(run("mpc", reference))


def test_lift_schedule_keeps_the_mpc_stable_where_the_cables_flatten() -> None:
    """Realistic robot (elastic cables, pose from the drums), the mass held at z = -0.40 m: with
    a constant R_ΔT the vertical loop through the cables' stretch is unstable and ``mpc-ff`` leaves
    the workspace within 0.7 s; with the lift schedule (registered) it holds."""
    hold = Hold((0.0, 0.0, -0.40), 1.0)

    def constant_weight(params: RobotParams, structure: dict[str, slice]) -> MPC:
        return MPC(params, structure, **{**mpc_ff_options(params), "lift_schedule": None, "reference_ceiling": None})

    unstable, _ = evaluate(constant_weight, hold, seed=0, scenario="realistic", **MPC.env_requirements(90))
    assert unstable.termination_reason == "left_workspace"
    scheduled, _ = evaluate("mpc-ff", hold, seed=0, scenario="realistic")
    assert scheduled.termination_reason is None
    assert np.abs(scheduled.position - scheduled.reference_position).max() < 2e-3


def test_ceiling_map_is_a_c2_saturation() -> None:
    """The governor's height map: identity below z_c - w, z_c above z_c + w, and its first and
    second derivatives match finite differences of the map (so ż_g and z̈_g are consistent)."""
    ceiling = np.array([-0.3, 0.05])
    assert _ceiling_map(-0.5, ceiling) == (-0.5, 1.0, 0.0)
    assert _ceiling_map(-0.1, ceiling) == (-0.3, 0.0, 0.0)
    zs = np.linspace(-0.37, -0.23, 141)
    values = np.array([_ceiling_map(z, ceiling) for z in zs])
    assert np.all(np.diff(values[:, 0]) >= 0.0) and values[:, 0].max() <= -0.3 + 1e-15
    h = 1e-6
    for z, (_, slope, curvature) in zip(zs, values, strict=True):
        ahead, behind = _ceiling_map(z + h, ceiling), _ceiling_map(z - h, ceiling)
        assert abs((ahead[0] - behind[0]) / (2 * h) - slope) < 1e-6
        assert abs((ahead[1] - behind[1]) / (2 * h) - curvature) < 1e-3  # |z_g''| <= 15 /m here


def test_mpc_ff_governs_a_reference_above_what_it_can_hold() -> None:
    """``top-dwell`` dwells 1 cm below the workspace's top, where the realistic robot needs
    ~246 N > T_max: without the reference governor ``mpc-ff`` leaves the workspace; with it
    (registered) it finishes, stays below the ceiling and keeps its plant inside the bounds."""

    def ungoverned(params: RobotParams, structure: dict[str, slice]) -> MPC:
        return MPC(params, structure, **{**mpc_ff_options(params), "reference_ceiling": None})

    left, _ = evaluate(ungoverned, "top-dwell", seed=0, scenario="realistic", **MPC.env_requirements(90))
    assert left.termination_reason == "left_workspace"
    episode, metrics = evaluate("mpc-ff", "top-dwell", seed=0, scenario="realistic")
    assert episode.termination_reason is None
    assert episode.position[:, 2].max() < PARAMS.workspace.z_max - MPC_FF_CEILING_DEPTH + 0.01
    assert metrics["time_outside_bounds_s"] == 0.0


def test_mpc_ff_first_step_holds_and_integrates_a_payload() -> None:
    """At rest on the reference the feed-forward is the static tensions and the torques hold; an
    unknown 20 % payload is integrated out (the embedded integrator on the correction δ)."""
    env = make_env("hold", **controller_env_kwargs("mpc-ff"))
    u = env.unwrapped
    ctrl = make_controller("mpc-ff", u.nominal_params, u.observation_structure)
    obs, _ = env.reset(seed=0)
    action, _ = ctrl.predict(obs)
    pose = obs[:3].astype(float)
    np.testing.assert_allclose(ctrl.last_tensions, physics.static_tensions(pose, PARAMS), rtol=1e-6)
    np.testing.assert_allclose(action, physics.holding_torques(pose, PARAMS), rtol=1e-5)
    heavy = PARAMS.replace(mass=1.2 * PARAMS.mass)
    episode, metrics = evaluate("mpc-ff", "hold", seed=0, params=heavy, nominal_params=PARAMS)
    assert np.linalg.norm(episode.position[-1] - episode.reference_position[-1]) < 1e-4
    assert metrics["terminated"] == 0


def test_mpc_options_are_checked() -> None:
    structure = SimulationConfig().observation_structure
    with pytest.raises(ValueError, match="tension_margin must be in"):
        MPC(PARAMS, structure, tension_margin=-1.0)
    with pytest.raises(ValueError, match="guarantee_lookahead must be in"):
        MPC(PARAMS, structure, guarantee_lookahead=5.0)
    with pytest.raises(ValueError, match="feedforward must be True or False"):
        MPC(PARAMS, structure, feedforward=1)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="needs an observation 'preview'"):
        MPC(PARAMS, structure, feedforward=True, preview=True)
    with pytest.raises(ValueError, match="friction_margin must be in"):
        MPC(PARAMS, structure, friction_margin=float("nan"))
    without_speeds = {k: v for k, v in structure.items() if k != "motor_speeds"}
    with pytest.raises(ValueError, match="friction_margin needs the observation's 'motor_speeds'"):
        MPC(PARAMS, without_speeds, friction_margin=1.0)
    with pytest.raises(ValueError, match="reference_ceiling must be"):
        MPC(PARAMS, structure, reference_ceiling=(-0.3, 0.0))
    for schedule in ((0.0, 4.0), (0.7, 0.0), (0.7, float("inf")), (2.0, 4.0)):
        with pytest.raises(ValueError, match="lift_schedule must be"):
            MPC(PARAMS, structure, lift_schedule=schedule)
    with pytest.raises(ValueError, match="top_margin must be"):
        BoundedPID(PARAMS, structure, top_margin=0.0)


def test_new_controllers_are_registered_with_their_equations() -> None:
    for name in ("mpc-guarantee", "mpc-ff", "pid-bounded"):
        assert name in CONTROLLERS
    assert controller_env_kwargs("mpc-ff") == MPC.env_requirements(90)
    assert "Eq. 1" in (MPC.__doc__ or "") and "T_ff" in (MPC.__doc__ or "")
    assert "Eq. 1" in (BoundedPID.__doc__ or "") and "box QP" in (BoundedPID.__doc__ or "")


def print_table(controllers: tuple[str, ...] = ("mpc", "mpc-ff", "pid-antiwindup", "pid-bounded")) -> None:
    """docs/controllers.md's table: contour RMS (mm), plant time outside the bounds (s), early end."""
    for scenario in ("nominal", "realistic"):
        for label, build in FAST_PATHS.items():
            cells = []
            for name in controllers:
                episode, m = evaluate(name, build(), seed=0, scenario=scenario)
                rms, outside = 1e3 * float(m["contour_error_rms_m"] or 0.0), m["time_outside_bounds_s"]
                end = f", ends at {episode.time[-1]:.2f} s" if episode.termination_reason else ""
                cells.append(f"{rms:.3g} mm, {outside:.3f} s{end}")
            print(f"| {scenario} | {label} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    print_table()


def test_friction_margin_follows_the_drum_direction() -> None:
    """Cable i's lower bound rises by μ_f·tanh(θ̇_i/ω_s) while its drum winds in, the upper one
    falls while it pays out (docs/controllers.md, Margins)."""
    env = make_env("circle", **controller_env_kwargs("mpc-ff"))
    u = env.unwrapped
    ctrl = make_controller("mpc-ff", u.nominal_params, u.observation_structure)
    obs, _ = env.reset(seed=0)
    speeds = np.array([3.0, -3.0, 0.0])
    obs = obs.copy()
    obs[u.observation_structure["motor_speeds"]] = speeds
    ctrl.predict(obs)
    lower, upper = ctrl._bounds[0], ctrl._bounds[1]
    winding = np.tanh(speeds / PARAMS.coulomb_velocity_scale)
    np.testing.assert_allclose(lower, PARAMS.tension_min + 0.01 + np.maximum(winding, 0.0), rtol=0, atol=1e-12)
    np.testing.assert_allclose(upper, PARAMS.tension_max - 0.01 - np.maximum(-winding, 0.0), rtol=0, atol=1e-12)
    assert ctrl.last_tensions is not None and np.all(ctrl.last_tensions >= lower - 1e-12)


@pytest.mark.slow
def test_pid_bounded_holds_below_the_ceiling_on_the_realistic_robot() -> None:
    """A dwell 1 cm below the workspace's top needs more than T_max (cables almost horizontal);
    the ceiling keeps ``pid-bounded`` 0.3 m below the top there, and it finishes."""
    top = VerticalMoves([-0.5, -0.06, -0.5], move_time=1.5, dwell=0.5)
    episode, metrics = evaluate("pid-bounded", top, seed=0, scenario="realistic")
    assert episode.termination_reason is None
    assert episode.position[:, 2].max() < PARAMS.workspace.z_max - 0.25
    assert metrics["tension_max_n"] is not None and metrics["tension_max_n"] < PARAMS.tension_max
