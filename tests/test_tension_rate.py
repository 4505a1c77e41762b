"""The fall limit of the commanded tensions (cspr_gym.baselines.tension_rate): the formula, the MPC's
input-rate bound, the supervisor's deployment option, and the realistic step without slack."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

import cspr_gym  # noqa: F401
from cspr_gym import physics
from cspr_gym.baselines.mpc import MPC
from cspr_gym.baselines.pid import guaranteed_torques
from cspr_gym.baselines.registry import ENV_REQUIREMENTS, FALL_RATIO, MPC_LIFT_SCHEDULE, make_controller
from cspr_gym.baselines.rl import DEFAULT_AGENT, SUPERVISOR_AGENT, RLController
from cspr_gym.baselines.supervisor import MPCSupervisor
from cspr_gym.baselines.tension_rate import (
    TensionFallLimit,
    check_fall_ratio,
    fall_limited_tensions,
    fall_ratio,
)
from cspr_gym.params import RobotParams
from cspr_gym.scenarios import make_env

PARAMS = RobotParams()
T_MIN = PARAMS.tension_min


def test_fall_ratio_of_the_realistic_cable_and_its_overshoot() -> None:
    """ρ = M/(1 + M) with M the cable–drum oscillator's step overshoot; no overshoot, no limit."""
    rho = fall_ratio(2e5, 50.0, 2.6e-5, 0.036)
    zeta = 50.0 * 0.036 / (2.0 * math.sqrt(2e5 * 2.6e-5))
    overshoot = math.exp(-math.pi * zeta / math.sqrt(1.0 - zeta**2))
    assert zeta == pytest.approx(0.395, abs=1e-3) and overshoot == pytest.approx(0.259, abs=1e-3)
    assert rho == pytest.approx(overshoot / (1.0 + overshoot))
    # the trough of a fall to the floor is T_min for ρ = M/(1 + M)
    previous = 30.0
    floor = T_MIN + rho * (previous - T_MIN)
    assert floor - overshoot * (previous - floor) == pytest.approx(T_MIN)
    assert fall_ratio(2e5, 1e4, 2.6e-5, 0.036) == 0.0  # over-damped
    assert fall_ratio(5e5, 50.0, 2.6e-5, 0.036) > rho  # stiffer, less damped: more ringing
    with pytest.raises(ValueError, match="stiffness must be a finite number > 0"):
        fall_ratio(0.0, 50.0, 2.6e-5, 0.036)
    with pytest.raises(ValueError, match="radius must be a finite number > 0"):
        fall_ratio(2e5, 50.0, 2.6e-5, float("nan"))


@pytest.mark.parametrize("bad", [-0.1, 1.0, 1.5, float("nan"), float("inf"), True, "0.5", None])
def test_bad_fall_ratios_are_errors(bad: Any) -> None:
    with pytest.raises(ValueError, match="fall_ratio must be"):
        check_fall_ratio(bad)
    with pytest.raises(ValueError, match="fall_ratio must be"):
        TensionFallLimit(PARAMS, bad)
    structure = make_env("step").unwrapped.observation_structure
    with pytest.raises(ValueError, match="fall_ratio must be"):
        MPC(PARAMS, structure, fall_ratio=bad)
    with pytest.raises(ValueError, match="fall_ratio must be"):
        MPCSupervisor(
            PARAMS, dict(make_env("step", **ENV_REQUIREMENTS["mpc-ff"]).unwrapped.observation_structure), fall_ratio=bad
        )


def test_the_limit_raises_a_falling_command_to_its_floor_and_nothing_else() -> None:
    rng = np.random.default_rng(0)
    for _ in range(200):
        previous = rng.uniform(T_MIN, 80.0, 3)
        command = rng.uniform(0.0, 80.0, 3)
        rho = float(rng.uniform(0.0, 0.99))
        limited = fall_limited_tensions(command, previous, T_MIN, rho)
        floor = T_MIN + rho * (previous - T_MIN)
        assert np.all(limited >= floor) and np.all(limited >= command)
        np.testing.assert_array_equal(limited, np.maximum(command, floor))
        assert np.all(previous - limited <= (1.0 - rho) * (previous - T_MIN) + 1e-12)  # at most that fall
    # ρ = 0: the command as it is, bit for bit, even below T_min
    command = np.array([3.0, 5.0 + 1e-15, 7.123456789])
    np.testing.assert_array_equal(fall_limited_tensions(command, [40.0, 40.0, 40.0], T_MIN, 0.0), command)
    with pytest.raises(ValueError, match="3 numbers each"):
        fall_limited_tensions([1.0, 2.0], [3.0, 4.0, 5.0], T_MIN, 0.5)
    with pytest.raises(ValueError, match="previous finite"):
        fall_limited_tensions([1.0, 2.0, 3.0], [3.0, np.nan, 5.0], T_MIN, 0.5)


def test_the_episode_limit_starts_from_the_static_tensions_of_the_pose() -> None:
    limit = TensionFallLimit(PARAMS, 0.5)
    start = np.array([0.0, 0.0, -0.5])
    static = physics.static_tensions(start, PARAMS)
    first = limit.apply(np.full(3, T_MIN), start)
    np.testing.assert_allclose(first, T_MIN + 0.5 * (static - T_MIN))
    second = limit.apply(np.full(3, T_MIN), start)
    np.testing.assert_allclose(second, T_MIN + 0.5 * (first - T_MIN))
    limit.reset()
    np.testing.assert_array_equal(limit.apply(np.full(3, T_MIN), start), first)


def _mpc_run(fall: float | None, periods: int = 150) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """mpc-guarantee's MPC on the nominal 1 m step: (commanded tensions, torques, start position)."""
    env = make_env("step")
    u = env.unwrapped
    options: dict[str, Any] = {"tension_guarantee": True, "lift_schedule": MPC_LIFT_SCHEDULE}
    if fall is not None:
        options["fall_ratio"] = fall
    mpc = MPC(u.nominal_params, u.observation_structure, **options)
    obs, _ = env.reset(seed=0)
    start = np.asarray(obs[u.observation_structure["position"]], dtype=np.float64).copy()
    tensions, torques = [], []
    for _ in range(periods):
        torque = mpc.control_observation(obs.astype(np.float64)).copy()
        tensions.append(mpc.last_tensions)
        torques.append(torque)
        obs, *_ = env.step(torque.astype(np.float32))
    return np.array(tensions), np.array(torques), start


def test_the_mpc_keeps_its_fall_bound_and_zero_is_the_unlimited_mpc() -> None:
    """The QP's box holds T(k) >= T_min + ρ·(T(k-1) - T_min), T(-1) the start pose's static tensions
    (the unlimited MPC drops to T_min at once); ρ = 0 is the MPC without the option, bit for bit."""
    free, free_torques, start = _mpc_run(None)
    zero, zero_torques, _ = _mpc_run(0.0)
    np.testing.assert_array_equal(zero, free)
    np.testing.assert_array_equal(zero_torques, free_torques)
    limited, _, _ = _mpc_run(0.5)
    previous = np.vstack([physics.static_tensions(start, PARAMS), limited[:-1]])
    floor = T_MIN + 0.5 * (previous - T_MIN)
    assert np.all(limited >= floor - 1e-9)
    assert np.any(np.abs(limited - floor) < 1e-9)  # the bound binds
    assert free[0].min() == pytest.approx(T_MIN) and limited[0].min() > 10.0
    assert np.abs(limited[-50:] - free[-50:]).max() < 0.5  # and lets go once the fall is over


def test_a_supervisor_limits_its_blend_and_its_mpc_bases_plan_within_it() -> None:
    env = make_env("step", scenario="realistic", **ENV_REQUIREMENTS["mpc-ff"])
    u = env.unwrapped
    sup = MPCSupervisor(u.nominal_params, u.observation_structure, fall_ratio=0.5)
    assert all(getattr(c, "fall_ratio", 0.5) == 0.5 for c in sup.controllers)
    assert MPCSupervisor(u.nominal_params, u.observation_structure).controllers[1].fall_ratio == 0.0
    obs, _ = env.reset(seed=0)
    sup.reset()
    previous = None
    s = u.observation_structure
    for k in range(60):
        command, _ = sup.torques(obs, np.array([0.5, 0.5]) if k % 3 else np.zeros(2))
        applied = sup.fall_limit.previous
        assert applied is not None
        if previous is not None:
            assert np.all(applied >= T_MIN + 0.5 * (previous - T_MIN) - 1e-9)
        if k % 3:  # a blend: Eq. 15 of the limited tensions is what the plant gets
            p, v = (np.asarray(obs[s[name]], dtype=np.float64) for name in ("position", "velocity"))
            np.testing.assert_array_equal(command, guaranteed_torques(applied, p, v, u.nominal_params, sup._tau))
        for mpc in (c for c in sup.controllers if isinstance(c, MPC)):  # bumpless from the limited tensions
            np.testing.assert_array_equal(mpc.last_tensions, applied)
        previous = applied.copy()
        obs, *_ = env.step(command.astype(np.float32))


def test_transform_options_need_an_agent_with_a_controller_transform() -> None:
    structure = make_env("step").unwrapped.observation_structure
    with pytest.raises(ValueError, match="transform_options \\['fall_ratio'\\] need an agent"):
        RLController(PARAMS, structure, DEFAULT_AGENT, transform_options={"fall_ratio": 0.5})
    supervisor = make_env("step", **ENV_REQUIREMENTS["mpc-ff"]).unwrapped.observation_structure
    with pytest.raises(ValueError, match=r"transform_options \['fall_rate'\] do not fit .*fall_rate"):
        RLController(PARAMS, supervisor, SUPERVISOR_AGENT, transform_options={"fall_rate": 0.5})
    with pytest.raises(ValueError, match="transform_options must be a dict"):
        RLController(PARAMS, supervisor, SUPERVISOR_AGENT, transform_options=0.5)  # type: ignore[arg-type]


def _lowest_tensions_inside_periods(name: str, periods: int, fall: float | None = None) -> list[float]:
    """The realistic 1 m step (seed 0): each control period re-run from the env's true state in its 20
    sub-steps of 0.1 ms (the env's own integration, the period's torque and disturbance), so that the
    cables' ringing inside a period shows (the env's tensions and slack flags are the periods' ends);
    the lowest plant tension (N) inside each of the first ``periods`` periods."""
    env = make_env("step", scenario="realistic", **ENV_REQUIREMENTS.get(name, {}))
    u = env.unwrapped
    if fall is None:
        controller = make_controller(name, u.nominal_params, u.observation_structure)
    else:
        controller = MPC(
            u.nominal_params,
            u.observation_structure,
            tension_guarantee=True,
            lift_schedule=MPC_LIFT_SCHEDULE,
            fall_ratio=fall,
        )
    obs, _ = env.reset(seed=0)
    controller.reset()
    lows = []
    for _ in range(periods):
        state = np.array(u.state, dtype=np.float64)
        action, _ = controller.predict(obs)
        obs, _, _, _, info = env.step(action)
        low = math.inf
        for _ in range(20):
            state, tensions, _ = physics.step(
                state,
                info["applied_torque"],
                u.params,
                dt=u.params.control_period / 20,
                force=info["disturbance_force"],
            )
            low = min(low, float(tensions.min()))
        np.testing.assert_array_equal(tensions, info["tensions"])  # the env's period end, bit for bit
        lows.append(low)
    return lows


@pytest.mark.slow
def test_the_realistic_step_keeps_every_cable_taut_and_above_t_min_inside_its_first_periods() -> None:
    """rl-supervisor (its deployment fall limit) and mpc-guarantee: no slack and no tension below T_min
    inside any of the first 30 periods; without the limit the step's first period goes slack."""
    unlimited = _lowest_tensions_inside_periods("mpc-guarantee", 3, fall=0.0)
    assert unlimited[0] <= 0.0  # slack in the first period
    for name in ("mpc-guarantee", "rl-supervisor"):
        assert min(_lowest_tensions_inside_periods(name, 30)) >= T_MIN, name
    assert FALL_RATIO == 0.5


def test_a_failed_solve_falls_no_faster_than_the_fall_limit() -> None:
    """A failed QP applies the previous tensions projected on the bounds; with ``fall_ratio`` they are
    raised to the floor too. On the nominal step, ``mpc-ff``'s previous tensions T_ff(k) + δ(k-1) at
    one period lie below the floor of T(k-1): break the solver there and the fallback must hold it."""
    import qpsolvers

    from cspr_gym.baselines.mpc import R_FALL, R_PREVIOUS

    def run(broken_at: int | None) -> tuple[MPC, list[np.ndarray], list[float]]:
        env = make_env("step", **ENV_REQUIREMENTS["mpc-ff"])
        u = env.unwrapped
        mpc = MPC(
            u.nominal_params,
            u.observation_structure,
            feedforward=True,
            tension_guarantee=True,
            fall_ratio=0.5,
            solver="daqp",
            prediction_horizon=90,
        )
        obs, _ = env.reset(seed=0)
        applied, margins = [], []
        original = qpsolvers.solve_problem
        try:
            for k in range(250):
                if k == broken_at:
                    qpsolvers.solve_problem = _raise_solver_error
                torque = mpc.control_observation(obs.astype(np.float64)).copy()
                qpsolvers.solve_problem = original
                previous = np.clip(mpc._rows[R_PREVIOUS], mpc._bounds[0], mpc._bounds[1])
                margins.append(float(np.min(previous - (T_MIN + 0.5 * (mpc._rows[R_FALL] - T_MIN)))))
                applied.append(np.asarray(mpc.last_tensions, dtype=np.float64).copy())
                if k == broken_at:
                    return mpc, applied, margins
                obs, *_ = env.step(torque.astype(np.float32))
        finally:
            qpsolvers.solve_problem = original
        return mpc, applied, margins

    _, _, margins = run(None)
    k = int(np.argmin(margins))
    assert margins[k] < -1e-4, "the step no longer has a period whose fallback would fall through the floor"
    mpc, applied, _ = run(k)
    assert mpc.last_solve_failed
    floor = T_MIN + 0.5 * (applied[k - 1] - T_MIN)
    assert np.all(applied[k] >= floor - 1e-12)


def _raise_solver_error(*_: object, **__: object) -> None:
    import qpsolvers

    raise qpsolvers.SolverError("forced failure")
