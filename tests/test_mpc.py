"""The paper's MPC: its algebra (Eq. 5–14), the QP's optimum, failure handling, and closed loop."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import qpsolvers
import scipy.optimize

import cspr_gym  # noqa: F401  (registers CSPR-v0)
from cspr_gym import physics
from cspr_gym.baselines.mpc import (
    MPC,
    augmented_model,
    continuous_model,
    prediction_matrices,
    zoh_discretize,
    zoh_double_integrator,
)
from cspr_gym.baselines.registry import make_controller
from cspr_gym.config import SimulationConfig
from cspr_gym.params import RobotParams
from cspr_gym.references import make_reference

PARAMS = RobotParams()
STRUCTURE = SimulationConfig().observation_structure
#: Poses inside the static workspace (static tensions within [T_min, T_max]).
POSES = [np.array(p) for p in ([0.0, 0.0, -0.5], [0.2, -0.1, -0.9], [-0.2, 0.3, -1.2], [0.1, 0.5, -0.3])]


def mpc(**kwargs: object) -> MPC:
    """The MPC on Table 1; N_c > 1 names daqp (the box solver takes N_c = 1 only)."""
    if int(kwargs.get("control_horizon", 1)) > 1:  # type: ignore[call-overload]
        kwargs.setdefault("solver", "daqp")
    return MPC(PARAMS, STRUCTURE, **kwargs)  # type: ignore[arg-type]


# --- the model ---------------------------------------------------------------------------


def test_closed_form_zoh_matches_matrix_exponential() -> None:
    a_c, g_c, b_gc, _ = continuous_model(PARAMS.mass)
    assert np.all(a_c @ a_c == 0.0)  # nilpotent: the closed form is exact
    a_d, g_d, b_gd = zoh_double_integrator(PARAMS.mass, PARAMS.control_period)
    a_e, g_e = zoh_discretize(a_c, g_c, PARAMS.control_period)
    _, gravity_e = zoh_discretize(a_c, b_gc, PARAMS.control_period)
    np.testing.assert_allclose(a_d, a_e, rtol=0, atol=1e-15)
    np.testing.assert_allclose(g_d, g_e, rtol=1e-12, atol=1e-18)
    np.testing.assert_allclose(b_gd, gravity_e, rtol=1e-12, atol=1e-18)


@pytest.mark.parametrize("control_horizon", [1, 3])
def test_prediction_matches_simulation_of_the_models(control_horizon: int) -> None:
    """Y = F·χ + Φ(p)·ΔT (Eq. 11) against Eq. 9 and against the plain model Eq. 5 with gravity."""
    rng = np.random.default_rng(control_horizon)
    n_p = 25
    ctrl = mpc(prediction_horizon=n_p, control_horizon=control_horizon)
    a_d, g_d, b_gd = zoh_double_integrator(PARAMS.mass, PARAMS.control_period)
    for pose in POSES:
        v = physics.structure_matrix(pose, PARAMS)
        b_d = g_d @ v  # B_d(p), held over the horizon
        a, b, c = augmented_model(a_d, b_d, ctrl.C_d)
        f, phi = prediction_matrices(a, b, c, n_p, control_horizon)
        np.testing.assert_allclose(f, ctrl.F, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(phi, ctrl.Phi_bar @ np.kron(np.eye(control_horizon), v), rtol=1e-10, atol=1e-15)
        for _ in range(3):
            moves = rng.normal(scale=20.0, size=(control_horizon, 3))
            # Eq. 9: the augmented model, ΔT = 0 beyond the control horizon.
            chi = np.concatenate([rng.normal(scale=[1e-3] * 3 + [1e-5] * 3), pose])
            x, y_aug = chi.copy(), []
            for k in range(n_p):
                x = a @ x + b @ (moves[k] if k < control_horizon else np.zeros(3))
                y_aug.append(c @ x)
            predicted = f @ chi + phi @ moves.ravel()
            np.testing.assert_allclose(predicted, np.ravel(y_aug), rtol=0, atol=1e-12)
            # Eq. 5 with gravity and absolute tensions T(k) = T(k-1) + ΣΔT: the integrator embeds it.
            state_prev = np.concatenate([rng.normal(size=3), pose + rng.normal(scale=0.01, size=3)])
            t_prev = rng.uniform(10, 50, size=3)
            gravity = PARAMS.gravity_vector
            state = a_d @ state_prev + b_d @ t_prev + b_gd @ gravity
            chi_aug = np.concatenate([state - state_prev, state[3:]])
            tensions, y_plain = t_prev.copy(), []
            for k in range(n_p):
                if k < control_horizon:
                    tensions = tensions + moves[k]
                state = a_d @ state + b_d @ tensions + b_gd @ gravity
                y_plain.append(state[3:])
            np.testing.assert_allclose(f @ chi_aug + phi @ moves.ravel(), np.ravel(y_plain), rtol=0, atol=1e-10)


def test_horizon_reference_equals_held_reference() -> None:
    """Eq. 14 as a special case of a reference per predicted sample (the door to a preview)."""
    ctrl = mpc(prediction_horizon=30, control_horizon=2)
    x = np.concatenate([np.zeros(6), POSES[1]])
    r = POSES[1] + [0.01, -0.02, 0.03]
    held = ctrl.qp(x, POSES[1], r, np.full(3, 20.0))
    per_sample = ctrl.qp(x, POSES[1], np.tile(r, (30, 1)), np.full(3, 20.0))
    np.testing.assert_allclose(held.q, per_sample.q, rtol=1e-12, atol=1e-14)
    with pytest.raises(ValueError, match="reference must have shape"):
        ctrl.qp(x, POSES[1], np.zeros((29, 3)), np.full(3, 20.0))


# --- the QP ------------------------------------------------------------------------------


def _kkt_residuals(problem: qpsolvers.Problem, x: np.ndarray) -> dict[str, float]:
    """Stationarity, primal/dual feasibility and complementarity, multipliers by NNLS on the
    active constraints (independent of any solver's duals)."""
    grad = problem.P @ x + problem.q
    if problem.G is not None:
        g_mat, h = np.asarray(problem.G.todense() if hasattr(problem.G, "todense") else problem.G), problem.h
    else:
        n = x.size
        g_mat = np.vstack([np.eye(n), -np.eye(n)])
        h = np.concatenate([problem.ub, -problem.lb])
    slack = h - g_mat @ x
    active = slack < 1e-7 * (1.0 + np.abs(h))
    z = np.zeros(h.size)
    if np.any(active):
        z[active], _ = scipy.optimize.nnls(g_mat[active].T, -grad)
    scale = 1.0 + float(np.abs(problem.q).max())
    return {
        "stationarity": float(np.abs(grad + g_mat.T @ z).max()) / scale,
        "primal": float(max(-slack.min(), 0.0)),
        "dual": float(max(-z.min(), 0.0)),
        "complementarity": float(np.abs(z * slack).max()) / scale,
        "active": float(active.sum()),
        "active_upper": float(active[: h.size // 2].sum()),
        "active_lower": float(active[h.size // 2 :].sum()),
    }


def _problems(ctrl: MPC) -> list[tuple[str, qpsolvers.Problem]]:
    """Interior optima, the step (lower bounds active) and a hard upward pull (upper bounds)."""
    out = []
    for i, pose in enumerate(POSES):
        x = np.concatenate([np.full(3, 1e-4 * (i + 1)), np.zeros(3), pose])
        static = physics.static_tensions(pose, PARAMS)
        out.append((f"interior-{i}", ctrl.qp(x, pose, pose + [0.002, -0.001, 0.003], static)))
        out.append((f"lower-{i}", ctrl.qp(x, pose, pose + [0.0, 0.0, -1.0], static)))
        out.append((f"upper-{i}", ctrl.qp(x, pose, pose + [0.0, 0.0, 0.5], np.full(3, 190.0))))
    return out


@pytest.mark.parametrize("control_horizon", [1, 3])
def test_qp_optimum_satisfies_kkt(control_horizon: int) -> None:
    ctrl = mpc(control_horizon=control_horizon)
    seen_lower = seen_upper = seen_interior = False
    for name, problem in _problems(ctrl):
        x = ctrl.solve(problem)
        assert x is not None, name
        res = _kkt_residuals(problem, x)
        assert res["stationarity"] < 1e-8, (name, res)
        assert res["primal"] < 1e-8, (name, res)
        assert res["dual"] < 1e-10, (name, res)
        assert res["complementarity"] < 1e-8, (name, res)
        seen_lower |= res["active_lower"] > 0
        seen_upper |= res["active_upper"] > 0
        seen_interior |= res["active"] == 0
    assert seen_lower and seen_upper and seen_interior


@pytest.mark.parametrize("control_horizon", [1, 3])
def test_every_installed_backend_gives_the_same_optimum(control_horizon: int) -> None:
    reference = mpc(control_horizon=control_horizon)
    problems = _problems(reference)[:6]
    expected = [reference.solve(p) for _, p in problems]
    for solver in qpsolvers.available_solvers:
        ctrl = mpc(control_horizon=control_horizon, solver=solver)  # sparse backends get CSC matrices
        for (name, problem), want in zip(_problems(ctrl)[:6], expected, strict=True):
            got = ctrl.solve(problem)
            assert got is not None and want is not None, (solver, name)
            # 0.05 N: osqp's ADMM with its default tolerances is off by ~0.02 N on the weakly
            # determined later moves of N_c = 3; the exact dense solvers agree to ~1e-6 N.
            np.testing.assert_allclose(got, want, atol=5e-2, err_msg=f"{solver} on {name}")
            if solver in qpsolvers.dense_solvers:
                np.testing.assert_allclose(got, want, atol=1e-4, err_msg=f"{solver} on {name}")


def test_qp_normalization_keeps_the_minimizer() -> None:
    """The QP is Eq. 13 up to a positive factor: compare with the raw cost minimized directly."""
    ctrl = mpc(prediction_horizon=40)
    pose = POSES[2]
    x = np.concatenate([np.full(3, 2e-4), np.zeros(3), pose])
    r = pose + [0.01, 0.0, -0.01]
    v = physics.structure_matrix(pose, PARAMS)
    phi = ctrl.Phi_bar @ v

    # Eq. 13 without bounds, minimized in closed form from the unnormalized matrices.
    direct = np.linalg.solve(phi.T @ phi + 1e-3 * np.eye(3), phi.T @ (np.tile(r, 40) - ctrl.F @ x))
    static = physics.static_tensions(pose, PARAMS)
    assert np.all(static + direct > PARAMS.tension_min + 1.0)  # the bounds are inactive here
    got = ctrl.solve(ctrl.qp(x, pose, r, static))
    assert got is not None
    np.testing.assert_allclose(got, direct, rtol=1e-7, atol=1e-9)


# --- arguments and failures --------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"prediction_horizon": 5, "control_horizon": 6}, "control_horizon .* must be <= prediction_horizon"),
        ({"control_horizon": 0}, "control_horizon must be an integer >= 1"),
        ({"control_horizon": 1.5}, "control_horizon must be an integer >= 1"),
        ({"prediction_horizon": True}, "prediction_horizon must be an integer >= 1"),
        ({"output_weight": -1.0}, "output_weight must be finite and > 0"),
        ({"output_weight": 0.0}, "output_weight must be finite and > 0"),
        ({"output_weight": [1.0, 2.0]}, "output_weight must be a number or 3 numbers"),
        ({"tension_change_weight": -1e-3}, "tension_change_weight must be finite and >= 0"),
        ({"tension_change_weight": float("nan")}, "tension_change_weight must be finite"),
        ({"solver": "gurobi-imaginary"}, "unknown QP solver 'gurobi-imaginary'; installed: .*daqp"),
    ],
)
def test_bad_arguments_raise(kwargs: dict[str, object], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        mpc(**kwargs)


def _failed_solution(problem: qpsolvers.Problem, solver: str, **_: object) -> qpsolvers.Solution:
    return qpsolvers.Solution(problem)  # found = None: nothing found


@pytest.mark.parametrize("failure", ["not_found", "raises", "nan"])
def test_failed_solve_falls_back_and_is_counted(monkeypatch: pytest.MonkeyPatch, failure: str) -> None:
    env = gym.make("CSPR-v0", reference="circle")
    ctrl = mpc(solver="daqp")
    obs, _ = env.reset(seed=0)
    for _ in range(300):  # into the motion, so the tensions are changing
        obs, *_ = env.step(ctrl.predict(obs)[0])
    assert ctrl.qp_failures == 0 and not ctrl.last_solve_failed
    before = ctrl.last_tensions.copy()  # type: ignore[union-attr]

    def broken(problem: qpsolvers.Problem, solver: str, **kwargs: object) -> qpsolvers.Solution:
        if failure == "raises":
            raise qpsolvers.SolverError("forced failure")
        solution = _failed_solution(problem, solver)
        if failure == "nan":
            solution.found = True
            solution.x = np.full(3, np.nan)
        return solution

    monkeypatch.setattr(qpsolvers, "solve_problem", broken)
    for k in range(5):
        action, _ = ctrl.predict(obs)
        assert np.all(np.isfinite(action))
        assert ctrl.last_solve_failed and ctrl.qp_failures == k + 1
        np.testing.assert_array_equal(ctrl.last_tensions, before)  # the last feasible tensions
        obs, *_ = env.step(action)
    assert ctrl.stats()["qp_failures"] == 5
    monkeypatch.undo()
    ctrl.predict(obs)
    assert not ctrl.last_solve_failed and ctrl.qp_failures == 5
    ctrl.reset()
    assert ctrl.stats() == {"steps": 0, "qp_failures": 0, "solver": "daqp"}


# --- closed loop through CSPR-v0 ------------------------------------------------------------


def _episode(ctrl: MPC, reference: str) -> dict[str, np.ndarray]:
    env = gym.make("CSPR-v0", reference=reference)
    obs, _ = env.reset(seed=0)
    ctrl.reset()
    rec: dict[str, list[np.ndarray]] = {"position": [], "contour": [], "tensions": [], "violation": []}
    done = False
    while not done:
        action, _ = ctrl.predict(obs)
        rec["tensions"].append(ctrl.last_tensions.copy())  # type: ignore[union-attr]
        rec["violation"].append(np.array(ctrl.last_bound_violation))
        obs, _, terminated, truncated, info = env.step(action)
        assert not terminated
        rec["position"].append(obs[:3].astype(float))
        rec["contour"].append(np.array(info["contour_error"]))
        done = terminated or truncated
    assert ctrl.qp_failures == 0
    return {k: np.asarray(v) for k, v in rec.items()}


def _step_metrics(z: np.ndarray, z0: float, z1: float, dt: float) -> tuple[float, float, float]:
    """Rise time 10–90 % (s), 2 % settling time (s), overshoot (% of the step)."""
    s = (z - z0) / (z1 - z0)
    t = np.arange(1, z.size + 1) * dt
    rise = t[np.argmax(s >= 0.9)] - t[np.argmax(s >= 0.1)]
    outside = np.nonzero(np.abs(s - 1.0) > 0.02)[0]
    settling = t[outside[-1] + 1] if outside.size else 0.0
    return float(rise), float(settling), float(100.0 * (s.max() - 1.0))


def test_step_closed_loop_bounds_and_response() -> None:
    ctrl = mpc()
    rec = _episode(ctrl, "step")
    tensions = rec["tensions"]
    # Commanded tensions: the solver's own solution within the bounds (daqp is exact), and the
    # step drives them to the lower bound (paper: held at 5 N for about 0.4 s).
    assert rec["violation"].max() < 1e-9
    assert tensions.min() >= PARAMS.tension_min and tensions.max() <= PARAMS.tension_max
    at_lower = np.any(tensions < PARAMS.tension_min + 1e-6, axis=1)
    assert 0.2 < at_lower.sum() * PARAMS.control_period < 0.6
    ref = make_reference("step")
    assert ref.step_from is not None and ref.step_to is not None
    rise, settling, overshoot = _step_metrics(
        rec["position"][:, 2], ref.step_from[2], ref.step_to[2], PARAMS.control_period
    )
    print(
        f"MPC step: rise {rise:.3f} s, settling {settling:.3f} s, overshoot {overshoot:.2f} % "
        f"(paper 0.35 s, 0.81 s, 1.95 %); at T_min {at_lower.sum() * PARAMS.control_period:.3f} s"
    )
    assert 0.2 <= rise <= 0.6
    assert 0.4 <= settling <= 1.5
    assert 0.0 <= overshoot <= 10.0


@pytest.mark.parametrize(
    ("reference", "max_bound", "rms_bound"),
    [("circle", 10e-3, 5e-3), ("lemniscate", 10e-3, 5e-3)],
)
def test_path_closed_loop_contour_error(reference: str, max_bound: float, rms_bound: float) -> None:
    rec = _episode(mpc(), reference)
    contour = rec["contour"]
    rms = float(np.sqrt(np.mean(contour**2)))
    print(f"MPC {reference}: contour max {contour.max() * 1e3:.2f} mm, RMS {rms * 1e3:.2f} mm")
    assert contour.max() < max_bound
    assert rms < rms_bound
    assert rec["tensions"].min() >= PARAMS.tension_min


def test_line_closed_loop_distance_to_the_line() -> None:
    """The paper's line numbers (7.0e-5 / 3.4e-5 m) are distances to the infinite line."""
    rec = _episode(mpc(), "line")
    ref = make_reference("line")
    assert ref.line is not None
    point, direction = ref.line
    w = rec["position"] - point
    distance = np.linalg.norm(w - np.outer(w @ direction, direction), axis=1)
    rms = float(np.sqrt(np.mean(distance**2)))
    print(f"MPC line: distance to the line max {distance.max():.2e} m, RMS {rms:.2e} m (paper 7.0e-5, 3.4e-5)")
    assert distance.max() < 2e-4
    assert rms < 1e-4


def test_registry_and_first_step() -> None:
    ctrl = make_controller("mpc-np80", PARAMS, STRUCTURE)
    assert isinstance(ctrl, MPC) and ctrl.prediction_horizon == 80 and ctrl.control_horizon == 1
    assert make_controller("mpc", PARAMS, STRUCTURE).prediction_horizon == 90
    env = gym.make("CSPR-v0", reference="hold")
    obs, _ = env.reset(seed=0)
    action, state = ctrl.predict(obs)
    assert state is None and action.dtype == np.float32 and action.shape == (3,)
    # At rest on the reference: Δχ = 0 and T(k-1) = static tensions, so ΔT = 0 and the motors hold.
    pose = obs[:3].astype(float)
    np.testing.assert_allclose(ctrl.last_tensions, physics.static_tensions(pose, PARAMS), rtol=1e-6)
    np.testing.assert_allclose(action, physics.holding_torques(pose, PARAMS), rtol=1e-5)
    assert len(ctrl.compute_times) == 1 and ctrl.compute_times[0] > 0.0


def test_preview_mpc_needs_the_preview_and_equals_eq14_on_a_fixed_reference() -> None:
    import gymnasium as gym

    from cspr_gym.baselines.mpc import MPC

    plain_env = gym.make("CSPR-v0", reference="hold")
    u = plain_env.unwrapped
    with pytest.raises(ValueError, match="preview=True needs an observation 'preview'"):
        MPC(u.nominal_params, u.observation_structure, preview=True)
    env = gym.make("CSPR-v0", reference="hold", **MPC.env_requirements(90))
    w = env.unwrapped
    held = MPC(w.nominal_params, w.observation_structure)
    previewed = MPC(w.nominal_params, w.observation_structure, preview=True)
    obs, _ = env.reset(seed=0)
    for _ in range(50):
        a, _ = held.predict(obs)
        b, _ = previewed.predict(obs)
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-6)
        obs, *_ = env.step(a)
    # on a moving reference the preview changes the move
    env = gym.make("CSPR-v0", reference="circle", **MPC.env_requirements(90))
    obs, _ = env.reset(seed=0)
    for _ in range(600):  # into the motion
        obs, *_ = env.step(held.predict(obs)[0])
    held.reset()
    previewed.reset()
    assert not np.allclose(held.predict(obs)[0], previewed.predict(obs)[0], atol=1e-4)
