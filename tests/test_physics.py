"""The simulator checked against physics: statics, energy, an independent high-accuracy integrator,
Eq. 1 and Eq. 15, kinematics by finite differences, slack and re-tautening, elastic cables.

Geometry, energy and momentum are recomputed here from first principles (anchors, drum radii,
inertias) rather than through the helpers under test.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from cspr_gym import physics
from cspr_gym.params import RobotParams
from cspr_gym.references import make_reference, random_reference

PARAMS = RobotParams()
FRICTIONLESS = PARAMS.replace(viscous_friction=(0.0, 0.0, 0.0))
#: Statically feasible poses (all static tensions > 0) spread over the workspace (m).
POSES = [(0.0, 0.0, -0.5), (0.3, 0.2, -1.0), (-0.35, 0.3, -0.7), (0.1, -0.4, -1.6), (0.6, 0.6, -0.2)]


# --- first-principles helpers -------------------------------------------------------------


def _units(p: np.ndarray, params: RobotParams) -> tuple[np.ndarray, np.ndarray]:
    """Cable lengths (3,) and unit vectors (rows, anchor → mass) at p."""
    diff = np.asarray(p, dtype=float) - np.asarray(params.anchors, dtype=float)
    lengths = np.linalg.norm(diff, axis=1)
    return lengths, diff / lengths[:, None]


def _gap(state: np.ndarray, params: RobotParams) -> np.ndarray:
    """Free cable length minus anchor-to-mass distance (m): >= 0 for a rigid cable."""
    l0 = np.linalg.norm(np.asarray(params.home_position) - np.asarray(params.anchors), axis=1)
    lengths, _ = _units(state[:3], params)
    return l0 - np.asarray(params.drum_radius) * state[6:9] - lengths


def _gap_rate(state: np.ndarray, params: RobotParams) -> np.ndarray:
    """d(gap)/dt (m/s): > 0 separating, < 0 closing."""
    _, u = _units(state[:3], params)
    return -np.asarray(params.drum_radius) * state[9:12] - u @ state[3:6]


def _energy(state: np.ndarray, params: RobotParams) -> float:
    """Kinetic energy of mass and drums plus gravity's potential energy (J)."""
    kinetic = 0.5 * params.mass * state[3:6] @ state[3:6] + 0.5 * np.asarray(params.motor_inertia) @ state[9:12] ** 2
    return float(kinetic + params.mass * params.gravity * state[2])


def _moving_state(p: np.ndarray, v: np.ndarray, params: RobotParams) -> np.ndarray:
    """Taut-cable state at p with mass velocity v: θ̇ = -u·v / r."""
    state = physics.initial_state(p, params)
    _, u = _units(p, params)
    state[3:6] = v
    state[9:12] = -(u @ v) / np.asarray(params.drum_radius)
    return state


def _run(state: np.ndarray, torques: np.ndarray, params: RobotParams, substeps: int = 1) -> dict[str, np.ndarray]:
    """Step through a (K, 3) torque sequence; returns states (K+1, 12), tensions and slack (K, 3)."""
    states, tensions, slack = [state.copy()], [], []
    for tq in torques:
        state, t, s = physics.step(state, tq, params, substeps=substeps)
        states.append(state.copy())
        tensions.append(t.copy())
        slack.append(s.copy())
    return {"states": np.array(states), "tensions": np.array(tensions), "slack": np.array(slack)}


# --- statics ------------------------------------------------------------------------------


@pytest.mark.parametrize("pose", POSES)
def test_static_tensions_balance_gravity(pose: tuple[float, float, float]) -> None:
    p = np.array(pose)
    t = physics.static_tensions(p, PARAMS)
    _, u = _units(p, PARAMS)
    # the cables pull the mass with -Σ T_i·u_i; at rest that cancels gravity m·g (Eq. 1 with p̈ = 0)
    np.testing.assert_allclose(u.T @ t, PARAMS.mass * PARAMS.gravity_vector, atol=1e-12)
    assert t.min() > 0.0
    np.testing.assert_allclose(physics.holding_torques(p, PARAMS), np.asarray(PARAMS.drum_radius) * t, rtol=1e-15)


def test_static_tensions_broadcast_and_symmetry() -> None:
    pts = np.array(POSES)
    np.testing.assert_allclose(physics.static_tensions(pts, PARAMS), [physics.static_tensions(q, PARAMS) for q in pts])
    v = physics.structure_matrix(pts, PARAMS)
    assert v.shape == (len(POSES), 3, 3)
    np.testing.assert_allclose(v[1][:, 2], _units(pts[1], PARAMS)[1][2])  # column i is u_i
    t = physics.static_tensions((0.0, 0.0, -0.5), PARAMS)  # mirror symmetric about x = 0
    assert t[0] == pytest.approx(t[1], rel=1e-14)


@pytest.mark.parametrize("pose", POSES)
def test_holding_torques_keep_the_mass_still(pose: tuple[float, float, float]) -> None:
    p = np.array(pose)
    run = _run(physics.initial_state(p, PARAMS), np.tile(physics.holding_torques(p, PARAMS), (1000, 1)), PARAMS)
    drift = np.abs(run["states"][:, :3] - p).max()
    assert drift < 1e-9  # over 2 s (measured: below 1e-16 m)
    assert np.abs(run["states"][:, 3:6]).max() < 1e-9
    assert not run["slack"].any()
    np.testing.assert_allclose(run["tensions"], np.tile(physics.static_tensions(p, PARAMS), (1000, 1)), atol=1e-9)


def test_holding_torques_with_coulomb_friction() -> None:
    """At rest the smooth Coulomb term is zero, so the same holding torques hold."""
    params = PARAMS.replace(coulomb_friction=(0.05, 0.05, 0.05))
    p = np.array(POSES[1])
    run = _run(physics.initial_state(p, params), np.tile(physics.holding_torques(p, params), (500, 1)), params)
    assert np.abs(run["states"][:, :3] - p).max() < 1e-9


def test_zero_torque_moves_the_mass() -> None:
    """The hold test has teeth: 1 % less torque and the mass drifts by far more than 1e-9 m."""
    p = np.array(POSES[0])
    run = _run(physics.initial_state(p, PARAMS), np.tile(0.99 * physics.holding_torques(p, PARAMS), (200, 1)), PARAMS)
    assert np.abs(run["states"][-1, :3] - p).max() > 1e-4


# --- energy -------------------------------------------------------------------------------


def test_mechanical_energy_matches_first_principles() -> None:
    rng = np.random.default_rng(0)
    for _ in range(10):
        s = rng.normal(size=12)
        assert physics.mechanical_energy(s, PARAMS) == pytest.approx(_energy(s, PARAMS), rel=1e-14)


def test_energy_conserved_without_friction_and_torque() -> None:
    """Table 1, no friction, no torque: the mass falls and spins the drums; cables stay taut."""
    state = physics.initial_state((0.1, 0.1, -0.8), FRICTIONLESS)
    run = _run(state, np.zeros((1000, 3)), FRICTIONLESS)
    energy = np.array([_energy(s, FRICTIONLESS) for s in run["states"]])
    rel = np.abs(energy - energy[0]).max() / abs(energy[0])
    assert rel < 1e-6  # over 2 s (measured: ~1e-12)
    assert not run["slack"].any() and run["tensions"].min() > 0.0
    assert np.abs(_gap(run["states"][-1], FRICTIONLESS)).max() < 1e-9
    final = run["states"][-1]
    drums = 0.5 * np.asarray(FRICTIONLESS.motor_inertia) @ final[9:12] ** 2
    assert final[2] < -10.0  # it really fell
    assert drums > 1e-3 * abs(energy[0])  # the drums' share is far above the tolerance


def test_energy_conserved_heavy_drums_swinging() -> None:
    """Heavy drums and a sideways start: a 3-D motion where the drums hold a large part of the energy."""
    params = FRICTIONLESS.replace(motor_inertia=(4e-3, 6e-3, 5e-3))
    state = _moving_state(np.array([0.2, -0.1, -0.9]), np.array([0.6, 0.4, 0.1]), params)
    run = _run(state, np.zeros((1000, 3)), params)
    energy = np.array([_energy(s, params) for s in run["states"]])
    assert np.abs(energy - energy[0]).max() / abs(energy[0]) < 1e-6
    assert not run["slack"].any()
    assert np.abs(_gap_rate(run["states"][-1], params)).max() < 1e-9


def test_work_of_held_torques_equals_energy_change() -> None:
    """No friction, piecewise-constant torques: ΔE over a step = Σ C_m,i·Δθ_i exactly (up to RK4 error)."""
    ref = make_reference("circle", FRICTIONLESS)
    t = np.arange(round(ref.duration / FRICTIONLESS.control_period)) * FRICTIONLESS.control_period
    tq = physics.feedforward_torques(*ref.sample(t), FRICTIONLESS)
    run = _run(physics.initial_state(ref.initial_position, FRICTIONLESS), tq, FRICTIONLESS)
    states = run["states"]
    energy = np.array([_energy(s, FRICTIONLESS) for s in states])
    work = np.sum(tq * np.diff(states[:, 6:9], axis=0), axis=1)
    np.testing.assert_allclose(np.diff(energy), work, atol=1e-9)
    assert np.abs(work).max() > 1e-3


def test_friction_dissipates() -> None:
    state = physics.initial_state((0.1, 0.1, -0.8), PARAMS.replace(viscous_friction=(1e-3, 1e-3, 1e-3)))
    params = PARAMS.replace(viscous_friction=(1e-3, 1e-3, 1e-3))
    run = _run(state, np.zeros((300, 3)), params)
    energy = np.array([_energy(s, params) for s in run["states"]])
    assert np.all(np.diff(energy) < 0.0)


# --- integrator accuracy ------------------------------------------------------------------


def test_rk4_agrees_with_solve_ivp() -> None:
    """RK4 at 2 ms vs DOP853 (rtol = atol = 1e-12) over 5 s of the circle's motion, same ZOH torques."""
    ref = make_reference("circle", PARAMS)
    dt = PARAMS.control_period
    t = ref.motion_start + np.arange(round(5.0 / dt)) * dt
    torques = physics.feedforward_torques(*ref.sample(t), PARAMS)
    rk4 = physics.initial_state(ref.initial_position, PARAMS)
    exact = rk4.copy()
    deviation = 0.0
    for tq in torques:
        rk4, _, slack = physics.step(rk4, tq, PARAMS)
        sol = solve_ivp(
            lambda _t, y, tq=tq: physics.derivative(y, tq, PARAMS),
            (0.0, dt),
            exact,
            method="DOP853",
            rtol=1e-12,
            atol=1e-12,
        )
        assert sol.success
        exact = sol.y[:, -1]
        deviation = max(deviation, float(np.abs(rk4[:3] - exact[:3]).max()))
        assert not slack.any()
    assert deviation < 1e-6  # measured: ~3e-11 m
    # both follow the reference (feed-forward of the exact inverse dynamics, open loop)
    assert np.linalg.norm(exact[:3] - ref.sample(t[-1] + dt)[0]) < 1e-3
    assert np.abs(_gap(exact, PARAMS)).max() < 1e-9  # the taut constraint holds without projection


def test_substeps_converge() -> None:
    """Error against a fine reference falls like h⁴ with more sub-steps (seen over 0.2 s of a fast motion)."""
    ref = random_reference(3, PARAMS)
    dt = PARAMS.control_period
    t = ref.motion_start + 0.5 + np.arange(100) * dt
    p, v, a = ref.sample(t)
    torques = physics.feedforward_torques(p, v, a, PARAMS) + 0.05 * np.sin(np.arange(100) / 7.0)[:, None]
    start = _moving_state(p[0], v[0], PARAMS)
    finals = {}
    for n in (1, 2, 16):
        finals[n] = _run(start, torques, PARAMS, substeps=n)["states"][-1]
    e1 = np.abs(finals[1][:3] - finals[16][:3]).max()
    e2 = np.abs(finals[2][:3] - finals[16][:3]).max()
    assert e2 < e1 / 8.0


# --- Eq. 1 and Eq. 15 ---------------------------------------------------------------------


def test_tensions_satisfy_eq1_and_eq15() -> None:
    """At random taut states under random torques: m·p̈ = m·g - V·T (Eq. 1) to 1e-9 N, the motor law
    J·θ̈ + f_v·θ̇ + C_friction + r·T = C_m (Eq. 15), and the complementarity of tension and slack."""
    params = PARAMS.replace(coulomb_friction=(0.02, 0.03, 0.01))
    rng = np.random.default_rng(1)
    ws = params.workspace
    j, r, fv = (np.asarray(x) for x in (params.motor_inertia, params.drum_radius, params.viscous_friction))
    n_slack = 0
    for _ in range(300):
        p = rng.uniform([-0.4, -0.4, -1.8], [0.4, 0.4, ws.z_max - 0.1])
        state = _moving_state(p, rng.normal(scale=0.5, size=3), params)
        tq = rng.uniform(-1.5, 1.5, size=3)
        tensions, slack = physics.outputs(state, tq, params)
        deriv = physics.derivative(state, tq, params)
        acc, theta_dd = deriv[3:6], deriv[9:12]
        np.testing.assert_array_equal(deriv[:3], state[3:6])
        np.testing.assert_array_equal(deriv[6:9], state[9:12])
        _, u = _units(p, params)
        np.testing.assert_allclose(params.mass * acc, params.mass * params.gravity_vector - u.T @ tensions, atol=1e-9)
        coulomb = np.asarray(params.coulomb_friction) * np.tanh(state[9:12] / params.coulomb_velocity_scale)
        np.testing.assert_allclose(j * theta_dd + fv * state[9:12] + coulomb + r * tensions, tq, atol=1e-12)
        # gap'' = r·(θ̈_taut - θ̈) where θ̈_taut keeps the cable at its length (inverse kinematics)
        _, _, theta_dd_taut = physics.inverse_kinematics(p, state[3:6], acc, params)
        gap_acc = r * (theta_dd_taut - theta_dd)
        assert tensions.min() >= 0.0 and gap_acc.min() > -1e-9
        np.testing.assert_allclose(tensions * gap_acc, 0.0, atol=1e-8)
        np.testing.assert_array_equal(slack, tensions <= 0.0)
        n_slack += int(slack.any())
    assert 0 < n_slack < 300  # both regimes were exercised


@pytest.mark.parametrize(
    ("mass", "inertia"),
    [(2.94, (2.6e-05, 2.6e-05, 2.6e-05)), (1.3, (1.1e-05, 4.7e-05, 9.3e-05)), (7.7, (3e-04, 2e-06, 6e-05))],
)
def test_packed_reciprocals_enter_eq1_and_eq15(mass: float, inertia: tuple[float, float, float]) -> None:
    """The packed 1/m and 1/J_i (the dynamics multiply by them) are the reciprocals of this robot's
    mass and of each motor's own inertia: on slack cables under torques, p̈ = g + F/m and
    J_i·θ̈_i = C_m,i - f_v,i·θ̇_i (Eq. 1 and Eq. 15 with T = 0) to 1e-15, motor by motor; on
    taut cables (where 1/m also enters the LCP's matrix), m·p̈ = m·g + F - V·T and Eq. 15 with
    the tensions."""
    params = PARAMS.replace(mass=mass, motor_inertia=inertia, viscous_friction=(3e-5, 5e-5, 7e-5))
    prm = physics.pack_params(params)
    assert prm[physics.P_INV_MASS] == 1.0 / mass
    assert prm[physics.P_INV_INERTIA_1 : physics.P_INV_INERTIA_1 + 3].tolist() == [1.0 / j for j in inertia]
    p = np.array([0.1, -0.2, -0.8])
    state = physics.initial_state(p, params)
    state[6:9] -= 0.05  # every cable paid out: slack
    state[9:12] = [2.0, -3.0, 1.0]
    torque, force = np.array([0.2, -0.1, 0.05]), np.array([1.5, -2.0, 0.5])
    tensions, _ = physics.outputs(state, torque, params, force=force)
    np.testing.assert_array_equal(tensions, 0.0)
    deriv = physics.derivative(state, torque, params, force=force)
    np.testing.assert_allclose(deriv[3:6], params.gravity_vector + force / mass, rtol=1e-15, atol=0.0)
    friction = np.array(params.viscous_friction) * state[9:12]
    np.testing.assert_allclose(deriv[9:12] * np.array(inertia), torque - friction, rtol=1e-15, atol=0.0)
    taut = physics.initial_state(p, params)
    torque = physics.holding_torques(p, params) + np.array([0.02, -0.01, 0.015])
    tensions, slack = physics.outputs(taut, torque, params, force=force)
    assert not slack.any()
    deriv = physics.derivative(taut, torque, params, force=force)
    _, u = _units(p, params)
    np.testing.assert_allclose(mass * deriv[3:6], mass * params.gravity_vector + force - u.T @ tensions, atol=1e-9)
    r = np.array(params.drum_radius)
    np.testing.assert_allclose(np.array(inertia) * deriv[9:12] + r * tensions, torque, atol=1e-12)


def test_motor_torques_eq15() -> None:
    params = PARAMS.replace(coulomb_friction=(0.1, 0.2, 0.3), coulomb_velocity_scale=2.0)
    rng = np.random.default_rng(2)
    t, w, wd = rng.uniform(0, 200, (5, 3)), rng.normal(scale=50, size=(5, 3)), rng.normal(scale=1e3, size=(5, 3))
    expected = np.array([2.6e-5] * 3) * wd + 0.036 * t + 3e-5 * w + np.array([0.1, 0.2, 0.3]) * np.tanh(w / 2.0)
    np.testing.assert_allclose(physics.motor_torques(t, w, wd, params), expected, rtol=1e-14)


@pytest.mark.parametrize("name", ["circle", "lemniscate", "line", "random-4"])
def test_feedforward_reproduces_the_reference_acceleration(name: str) -> None:
    """Inverse dynamics (Eq. 1 then Eq. 15) fed to the forward dynamics gives back p̈ and θ̈."""
    params = PARAMS.replace(coulomb_friction=(0.02, 0.02, 0.02))
    ref = make_reference(name, params)
    for time in np.linspace(ref.motion_start, ref.motion_end, 23):
        p, v, a = ref.sample(time)
        tq = physics.feedforward_torques(p, v, a, params)
        deriv = physics.derivative(_moving_state(p, v, params), tq, params)
        np.testing.assert_allclose(deriv[3:6], a, atol=1e-9)
        np.testing.assert_allclose(deriv[9:12], physics.inverse_kinematics(p, v, a, params)[2], atol=1e-6)


# --- kinematics ---------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["circle", "lemniscate", "line", "random-9"])
def test_inverse_kinematics_finite_differences(name: str) -> None:
    ref = make_reference(name, PARAMS)
    h = 1e-5
    t = np.linspace(ref.motion_start + 0.01, ref.motion_end - 0.01, 400)
    theta, theta_d, theta_dd = physics.inverse_kinematics(*ref.sample(t), PARAMS)
    plus = physics.inverse_kinematics(*ref.sample(t + h), PARAMS)
    minus = physics.inverse_kinematics(*ref.sample(t - h), PARAMS)
    np.testing.assert_allclose((plus[0] - minus[0]) / (2 * h), theta_d, atol=1e-6)
    np.testing.assert_allclose((plus[1] - minus[1]) / (2 * h), theta_dd, atol=1e-4)
    assert np.abs(theta_dd).max() > 1.0
    # θ = (l0 - l)/r, independently
    l0 = np.linalg.norm(np.asarray(PARAMS.home_position) - np.asarray(PARAMS.anchors), axis=1)
    lengths = np.linalg.norm(ref.sample(t)[0][:, None, :] - np.asarray(PARAMS.anchors), axis=-1)
    np.testing.assert_allclose(theta, (l0 - lengths) / 0.036, atol=1e-12)


def test_forward_kinematics_inverts_inverse_kinematics() -> None:
    rng = np.random.default_rng(4)
    ws = PARAMS.workspace
    pts = rng.uniform(ws.low + [0.0, 0.0, 0.0], ws.high, size=(500, 3))
    zeros = np.zeros(3)
    for p in pts:
        theta = physics.inverse_kinematics(p, zeros, zeros, PARAMS)[0]
        np.testing.assert_allclose(physics.forward_kinematics(theta, PARAMS), p, atol=1e-12)
    np.testing.assert_allclose(physics.forward_kinematics(np.zeros(3), PARAMS), PARAMS.home_position, atol=1e-14)


def test_forward_kinematics_with_tilted_anchors() -> None:
    """The anchors' frame packed once (pack_params) serves any anchor layout, not only the paper's."""
    params = RobotParams(anchors=((-0.9, 0.8, 0.1), (0.85, 0.9, -0.05), (0.1, -0.8, 0.02)))
    rng = np.random.default_rng(6)
    zeros = np.zeros(3)
    for p in rng.uniform([-0.4, -0.4, -1.5], [0.4, 0.4, -0.3], size=(100, 3)):
        theta = physics.inverse_kinematics(p, zeros, zeros, params)[0]
        np.testing.assert_allclose(physics.forward_kinematics(theta, params), p, atol=1e-12)
    packed = physics.pack_params(params)
    r, inertia = np.asarray(params.drum_radius), np.asarray(params.motor_inertia)
    np.testing.assert_array_equal(packed[physics.P_REFLECTED_1 : physics.P_REFLECTED_1 + 3], r * r / inertia)


def test_encoder_pose_matches_the_true_pose() -> None:
    rng = np.random.default_rng(5)
    n = 50
    pos = rng.uniform([-0.5, -0.5, -2.0], [0.5, 0.5, -0.2], size=(n, 3))
    states = np.array([_moving_state(p, rng.normal(size=3), PARAMS) for p in pos])
    out_p, out_v = np.empty((n, 3)), np.empty((n, 3))
    packed = np.tile(physics.pack_params(PARAMS), (n, 1))
    physics.encoder_pose_batch(states[:, 6:9].copy(), states[:, 9:12].copy(), packed, out_p, out_v)
    np.testing.assert_allclose(out_p, pos, atol=1e-12)
    np.testing.assert_allclose(out_v, states[:, 3:6], atol=1e-10)


def test_kinematics_errors() -> None:
    with pytest.raises(ValueError, match=r"^angles must be 3 finite motor angles \(rad\)"):
        physics.forward_kinematics([0.0, 0.0], PARAMS)
    with pytest.raises(ValueError, match=r"^angles must be 3 finite motor angles"):
        physics.forward_kinematics([0.0, np.nan, 0.0], PARAMS)
    with pytest.raises(ValueError, match=r"give cable lengths that cannot meet at one point"):
        physics.forward_kinematics([30.0, 30.0, 30.0], PARAMS)
    with pytest.raises(ValueError, match=r"^p must have a last dimension of 3 \(x, y, z\), got shape \(2,\)"):
        physics.static_tensions([0.0, -1.0], PARAMS)
    with pytest.raises(ValueError, match=r"^p must be finite"):
        physics.cable_geometry([0.0, np.inf, -1.0], PARAMS)
    with pytest.raises(ValueError, match=r"^velocity must have a last dimension of 3"):
        physics.inverse_kinematics([0.0, 0.0, -1.0], [0.0, 0.0], [0.0, 0.0, 0.0], PARAMS)
    with pytest.raises(ValueError, match=r"^acceleration must be finite"):
        physics.inverse_dynamics_tensions([0.0, 0.0, -1.0], [0.0, np.nan, 0.0], PARAMS)


# --- slack and re-tautening -----------------------------------------------------------------


def test_slack_event_with_holding_torques() -> None:
    """Unwinding torques pay the cables out faster than the mass can fall; then the holding torques
    wind them back in: slack is reported, the state stays finite and physical, the cables re-tauten
    and stay taut (no chattering between taut sets)."""
    p = np.array([0.1, 0.05, -0.8])
    hold = physics.holding_torques(p, PARAMS)
    unwind = 5
    torques = np.vstack([np.full((unwind, 3), -0.5), np.tile(hold, (1000, 1))])
    run = _run(physics.initial_state(p, PARAMS), torques, PARAMS)
    states, tensions, slack = run["states"], run["tensions"], run["slack"]
    assert np.all(np.isfinite(states))
    assert slack[:unwind].all() and np.all(tensions[:unwind] == 0.0)  # reported, not clipped
    assert tensions.min() >= 0.0
    gaps = np.array([_gap(s, PARAMS) for s in states])
    assert gaps.min() >= -1e-9  # a rigid cable is never longer than its free length
    assert gaps[1 : unwind + 1].min() > 0.0  # really slack
    taut = np.flatnonzero(~slack.any(axis=1))
    assert taut.size > 0, "the cables never re-tautened"
    first = taut[0]
    assert first < 100
    assert not slack[first:].any(), "cables chatter between slack and taut after re-tautening"
    # once taut, the cables hold: near-static tensions, no closing or separating speed
    rates = np.array([_gap_rate(s, PARAMS) for s in states[first + 1 :]])
    assert np.abs(rates).max() < 1e-8
    assert np.abs(tensions[-1] - physics.static_tensions(states[-1, :3], PARAMS)).max() < 1.0
    assert np.abs(states[:, :3] - p).max() < 0.2


def test_retautening_is_inelastic_and_conserves_momentum() -> None:
    """No friction: pay out briefly, then zero torque. The mass free-falls until it catches the cables;
    each re-tautening loses energy (never gains), and the impulse transfers momentum between the mass
    and the drums: m·Δv - m·g·h = Σ_i (J_i·Δθ̇_i / r_i)·u_i when no cable pulled before the catch."""
    params = FRICTIONLESS
    torques = np.vstack([np.full((10, 3), -0.05), np.zeros((500, 3))])
    run = _run(physics.initial_state((0.1, 0.05, -0.8), params), torques, params)
    states, slack = run["states"], run["slack"]
    energy = np.array([_energy(s, params) for s in states])
    d_energy = np.diff(energy)[10:]  # zero-torque phase: nothing does work
    assert d_energy.max() < 1e-9 * abs(energy).max()
    catches = 10 + np.flatnonzero(d_energy < -1e-6)
    assert catches.size >= 1
    assert slack[:10].all() and not slack[-1].any()
    # the first catch: every cable slack before it, so only gravity and the impulse act in that step
    k = int(catches[0])
    assert slack[k - 1].all() and not slack[k].all()
    before, after = states[k], states[k + 1]
    j, r = np.asarray(params.motor_inertia), np.asarray(params.drum_radius)
    _, u = _units(after[:3], params)
    lhs = params.mass * (after[3:6] - before[3:6] - params.gravity_vector * params.control_period)
    np.testing.assert_allclose(lhs, (j * (after[9:12] - before[9:12]) / r) @ u, atol=1e-9)
    assert np.linalg.norm(lhs) > 1e-4
    caught = ~slack[k]
    assert np.all(_gap_rate(after, params)[caught] >= -1e-9)  # no closing speed left: inelastic
    assert np.all(np.array([_gap(s, params) for s in states]) >= -1e-9)
    first_taut = int(np.flatnonzero(~slack.any(axis=1))[0])
    assert not slack[first_taut:].any(), "cables chatter between slack and taut after re-tautening"


# --- elastic cables -------------------------------------------------------------------------


ELASTIC = PARAMS.replace(cable_model="elastic", cable_stiffness=2e4, cable_damping=30.0)


@pytest.mark.parametrize("pose", POSES[:3])
def test_elastic_static_hold_with_prestretch(pose: tuple[float, float, float]) -> None:
    p = np.array(pose)
    state = physics.initial_state(p, ELASTIC)
    lengths, _ = _units(p, ELASTIC)
    stretch = -_gap(state, ELASTIC)  # free length shorter than the distance by T/k
    np.testing.assert_allclose(stretch, physics.static_tensions(p, ELASTIC) / 2e4, rtol=1e-9)
    run = _run(state, np.tile(physics.holding_torques(p, ELASTIC), (1000, 1)), ELASTIC, substeps=20)
    assert np.abs(run["states"][:, :3] - p).max() < 1e-9
    np.testing.assert_allclose(run["tensions"][-1], physics.static_tensions(p, ELASTIC), atol=1e-6)
    assert lengths.min() > 0.0


def test_elastic_tensions_never_negative_through_slack() -> None:
    p = np.array([0.1, 0.05, -0.8])
    torques = np.vstack([np.full((5, 3), -0.5), np.tile(physics.holding_torques(p, ELASTIC), (500, 1))])
    run = _run(physics.initial_state(p, ELASTIC), torques, ELASTIC, substeps=20)
    assert np.all(np.isfinite(run["states"]))
    assert run["tensions"].min() >= 0.0
    assert run["slack"][:5].any() and not run["slack"][-1].any()
    np.testing.assert_array_equal(run["slack"], run["tensions"] <= 0.0)


# --- batch kernel -------------------------------------------------------------------------


def test_step_batch_equals_single_steps() -> None:
    params = [PARAMS, FRICTIONLESS, PARAMS.replace(mass=4.0, drum_radius=(0.03, 0.04, 0.05))]
    rng = np.random.default_rng(6)
    states = np.array([physics.initial_state(q, prm) for q, prm in zip(POSES[:3], params, strict=True)])
    torques = rng.uniform(-0.2, 1.0, size=(3, 3))
    forces = rng.normal(size=(3, 3))
    singles = [physics.step(states[i], torques[i], params[i], force=forces[i]) for i in range(3)]
    tens, slack = np.empty((3, 3)), np.empty((3, 3), dtype=bool)
    batch = states.copy()
    packed = np.array([physics.pack_params(prm) for prm in params])
    physics.step_batch(batch, torques, forces, packed, PARAMS.control_period, 1, tens, slack)
    for i in range(3):
        np.testing.assert_array_equal(batch[i], singles[i][0])
        np.testing.assert_array_equal(tens[i], singles[i][1])
        np.testing.assert_array_equal(slack[i], singles[i][2])


#: Robots of the block tests: rigid cables, elastic cables, Coulomb friction.
BLOCK_KINDS = [PARAMS, PARAMS.replace(cable_model="elastic"), PARAMS.replace(coulomb_friction=(0.02, 0.0, 0.01))]


def _robots_at_rest(
    starts: np.ndarray, params: list[RobotParams]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[np.ndarray, ...]]:
    """Robot k of ``params`` at rest at ``starts[k]``: the holding torques, the state for
    step_robot and a copy for the blocks' lanes, and step_robot's outputs and scratch
    (tensions, slack, w, s)."""
    n = len(params)
    hold = np.array([physics.holding_torques(q, prm) for q, prm in zip(starts, params, strict=True)])
    scalar = np.array([physics.initial_state(q, prm) for q, prm in zip(starts, params, strict=True)])
    scratch = (
        np.empty((n, 3)), np.empty((n, 3), dtype=bool),
        np.empty((physics.WORK_ROWS, 3)), np.empty((physics.N_STAGES, physics.N_STATE)),
    )  # fmt: skip
    return hold, scalar, scalar.copy(), scratch


@pytest.mark.parametrize(("substeps", "periods"), [(1, 1), (3, 2)])
def test_blocks_of_robots_in_lanes_equal_step_robot(substeps: int, periods: int) -> None:
    # the env steps robots physics.BLOCK at a time in SIMD lanes: the bits of step_robot, lane by
    # lane, for a last block that is not full, rigid and elastic cables and Coulomb friction mixed
    # in one block, external forces, and torques that slacken and re-tauten the cables; each lane
    # reads its robot's row of a parameter table (rows shared and in another order than the robots)
    n = 2 * physics.BLOCK + 3
    params = [BLOCK_KINDS[k % 3] for k in range(n)]
    table = np.array([physics.pack_params(prm) for prm in (PARAMS.replace(mass=9.0), *BLOCK_KINDS[::-1])])
    rows = np.array([3 - k % 3 for k in range(n)], dtype=np.int64)  # BLOCK_KINDS[k % 3] is table row 3 - k % 3
    packed = table[rows]
    rng = np.random.default_rng(15)
    starts = rng.uniform(-0.1, 0.1, (n, 3)) + np.array(POSES[0])
    hold, scalar, lanes, (tensions, slack, w, s) = _robots_at_rest(starts, params)
    z = np.full((physics.BLOCK_ROWS, physics.BLOCK), np.nan)
    slackened = 0
    for _ in range(60):
        torques = hold * (1.0 + rng.normal(0.0, 1.5, (n, 3)))
        forces = rng.normal(0.0, 2.0, (n, 3))
        expected = np.empty((n, periods, 3))
        for k in range(n):
            known = -1
            for j in range(periods):
                known = physics.step_robot(
                    scalar, k, torques[k], forces[k], packed[k], 2e-3, substeps, tensions, slack, w, s, known
                )
                expected[k, j] = tensions[k]
        slackened += int(slack.sum())
        for lo in range(0, n, physics.BLOCK):
            nb = min(physics.BLOCK, n - lo)
            rigid, coulomb = physics.load_block(z, lanes, torques, forces, table, rows, lo, nb)
            for j in range(periods):
                physics.step_block(z, nb, rigid, coulomb, 2e-3, substeps, table, rows, lo, w, j > 0)
                np.testing.assert_array_equal(
                    z[physics.Z_TENSION : physics.Z_TENSION + 3, :nb].T, expected[lo : lo + nb, j]
                )
            lanes[lo : lo + nb] = z[physics.Z_X : physics.Z_X + physics.N_STATE, :nb].T
        np.testing.assert_array_equal(lanes, scalar)
    assert slackened > 0 and np.isfinite(scalar).all()


@pytest.mark.parametrize("mixed", [False, True], ids=["rigid", "rigid-elastic-coulomb"])
def test_blocks_whose_cables_are_all_slack_equal_step_robot(mixed: bool) -> None:
    # a block in which no rigid lane has a candidate cable skips the derivative's LCP and its
    # matrix, and the cable enforcement with no taut cable its LCP (physics._any_rigid_cable):
    # the bits of step_robot all the same (+0.0 tensions, not -0.0), through a fall with every
    # cable slack and back; the scratch is NaN before every block (a row that a skipped path left
    # and a later one read would show); rigid robots alone, or mixed with elastic cables and
    # Coulomb friction
    n = physics.BLOCK + 5
    rows = np.array([k % 3 if mixed else 0 for k in range(n)], dtype=np.int64)
    table = np.array([physics.pack_params(prm) for prm in (BLOCK_KINDS if mixed else BLOCK_KINDS[:1])])
    params = [BLOCK_KINDS[r] for r in rows]
    rng = np.random.default_rng(21)
    starts = rng.uniform(-0.05, 0.05, (n, 3)) + np.array(POSES[0])
    hold, scalar, lanes, (tensions, slack, w, s) = _robots_at_rest(starts, params)
    z = np.empty((physics.BLOCK_ROWS, physics.BLOCK))
    forces = np.zeros((n, 3))
    no_candidate, none_taut, some_tension = 0, 0, 0
    for step in range(40):
        # unwinding drums let the mass fall on slack cables, then winding drums take it up again
        torques = -2.0 * np.abs(hold) if 5 <= step < 15 else 3.0 * hold * (1.0 + rng.normal(0.0, 0.2, (n, 3)))
        for k in range(n):
            physics.step_robot(scalar, k, torques[k], forces[k], table[rows[k]], 2e-3, 2, tensions, slack, w, s, -1)
        for lo in range(0, n, physics.BLOCK):
            nb = min(physics.BLOCK, n - lo)
            z[:] = np.nan
            rigid, coulomb = physics.load_block(z, lanes, torques, forces, table, rows, lo, nb)
            physics.step_block(z, nb, rigid, coulomb, 2e-3, 2, table, rows, lo, w, False)
            block = z[physics.Z_TENSION : physics.Z_TENSION + 3, :nb].T
            np.testing.assert_array_equal(block.view(np.uint64), tensions[lo : lo + nb].view(np.uint64))
            rigid_lanes = z[physics.Z_RIGID, :nb] != 0.0
            no_candidate += int(not z[physics.Z_CANDIDATE, :nb][rigid_lanes].any())
            none_taut += int(not z[physics.Z_BITS : physics.Z_BITS + 3, :nb].any())
            some_tension += int(block.any())
            lanes[lo : lo + nb] = z[physics.Z_X : physics.Z_X + physics.N_STATE, :nb].T
        np.testing.assert_array_equal(lanes.view(np.uint64), scalar.view(np.uint64))
    assert no_candidate > 0 and none_taut > 0 and some_tension > 0
    assert not slack.all() and np.isfinite(scalar).all()


def test_encoder_pose_in_lanes_equals_encoder_pose() -> None:
    # the observation's forward kinematics over a block's lanes (physics.encoder_pose_block)
    # gives encoder_pose's bits: two robots, a last block that is not full, angles of slack
    # cables whose lengths cannot meet (z^2 < 0), NaN; each lane reads its robot's row of a table
    robots = [PARAMS, PARAMS.replace(drum_radius=(0.03, 0.04, 0.05))]
    n = physics.BLOCK + 5
    table = np.array([physics.pack_params(prm) for prm in (PARAMS.replace(mass=9.0), robots[1], robots[0])])
    rows = np.array([2 - k % 2 for k in range(n)], dtype=np.int64)  # robots[k % 2] is table row 2 - k % 2
    packed = table[rows]
    rng = np.random.default_rng(9)
    starts = rng.uniform(-0.3, 0.3, (n, 3)) + np.array(POSES[1])
    states = np.array([physics.initial_state(q, robots[k % 2]) for k, q in enumerate(starts)])
    angles = states[:, 6:9] + rng.normal(0.0, 0.5, (n, 3)) * (np.arange(n) % 3 == 0)[:, None]
    speeds = rng.normal(0.0, 2.0, (n, 3))
    angles[7, 1], speeds[8, 2] = np.nan, np.nan
    expected_p, expected_v = np.empty((n, 3)), np.empty((n, 3))
    w = np.empty((physics.WORK_ROWS, 3))
    for k in range(n):
        physics.encoder_pose(angles, speeds, packed[k], k, expected_p, expected_v, w)
    pos, vel = np.full((n, 3), np.inf), np.full((n, 3), np.inf)
    z = np.full((physics.BLOCK_ROWS, physics.BLOCK), np.nan)
    for lo in range(0, n, physics.BLOCK):
        physics.encoder_pose_block(z, angles, speeds, table, rows, lo, min(physics.BLOCK, n - lo), pos, vel)
    np.testing.assert_array_equal(pos.view(np.int64), expected_p.view(np.int64))
    np.testing.assert_array_equal(vel.view(np.int64), expected_v.view(np.int64))
    no_meeting = [k for k in range(n) if not physics._forward_kinematics(angles[k], packed[k], np.empty(3))]
    assert no_meeting and np.isnan(pos).any() and np.isfinite(pos[:5]).all()


def test_lcp_in_lanes_equals_lcp3() -> None:
    # the LCP of a block's lanes (physics._lcp_block: none, one or all three cables in lanes, the
    # rest by _lcp3) gives _lcp3's bits: every index set, tensions of either sign, pivots of
    # every order (non-symmetric matrices too), ties, zeros, -0.0 and NaN
    rng = np.random.default_rng(3)
    n = 8 * physics.BLOCK
    k = rng.normal(size=(n, 3, 3))
    k[: n // 2] = k[: n // 2] @ k[: n // 2].transpose(0, 2, 1) + 0.1 * np.eye(3)  # symmetric positive definite
    rhs = rng.normal(size=(n, 3))
    masks = np.arange(n) % 8
    k[:8] = 1.0  # ties of the pivots, of equal rows and of different rows
    k[32:64, 1, 0], k[32:64, 2, 0] = -k[32:64, 0, 0], k[32:64, 0, 0]
    k[64:96, :, 0], k[64:96, 2, 1] = [1.0, 0.0, 0.0], -k[64:96, 1, 1]
    masks[32:96] = 7
    rhs[8:16] = -0.0
    k[16, 1, 1] = 0.0
    rhs[17, 2] = np.nan
    k[18, 0, 0] = np.nan
    rhs[24:32] = np.abs(rhs[24:32]) + 10.0 * k[24:32].sum(axis=2)
    z = np.full((physics.BLOCK_ROWS, physics.BLOCK), np.nan)
    w = np.empty((physics.WORK_ROWS, 3))
    out = physics.Z_TENSION
    paths = set()
    for lo in range(0, n, physics.BLOCK):
        lanes = slice(lo, lo + physics.BLOCK)
        z[physics.Z_K : physics.Z_K + 9] = k[lanes].reshape(-1, 9).T
        z[physics.Z_B : physics.Z_B + 3] = rhs[lanes].T
        z[physics.Z_MASK] = masks[lanes]
        z[physics.Z_RIGID] = 1.0
        physics._lcp_block(z, physics.BLOCK, physics.Z_MASK, out, w)
        paths.update(z[physics.Z_SCALAR].tolist())
        for b in range(physics.BLOCK):
            expected = np.empty((physics.WORK_ROWS, 3))
            expected[:3], expected[3] = k[lo + b], rhs[lo + b]
            physics._lcp3(expected, 0, int(masks[lo + b]), expected, physics.LCP_ROWS)
            got = z[out : out + 3, b].copy()
            np.testing.assert_array_equal(got.view(np.int64), expected[physics.LCP_ROWS].view(np.int64))
    assert paths == {0.0, 1.0}  # lanes solved in lanes and by _lcp3


def test_external_force_enters_eq1() -> None:
    p = np.array(POSES[1])
    state = physics.initial_state(p, PARAMS)
    force = np.array([1.0, -2.0, 3.0])
    tq = physics.holding_torques(p, PARAMS)
    tensions, _ = physics.outputs(state, tq, PARAMS, force=force)
    acc = physics.derivative(state, tq, PARAMS, force=force)[3:6]
    _, u = _units(p, PARAMS)
    expected = PARAMS.mass * PARAMS.gravity_vector + force - u.T @ tensions
    np.testing.assert_allclose(PARAMS.mass * acc, expected, atol=1e-9)
    assert np.linalg.norm(acc) > 0.1
