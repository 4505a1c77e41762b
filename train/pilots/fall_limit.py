"""The fall limit's pilot (docs/controllers.md): the plant's tensions *inside* the control periods.

The env reports the tensions and the slack flags at the end of each 2 ms control period, and the
elastic cables' drum mode rings with a period of 1.99 ms: a cable can go slack or below T_min within a
period and be back at the period's end. Here every control period of a realistic episode is re-run
from the env's true state in the env's own 20 sub-steps of 0.1 ms (``physics.step``, the period's
applied torque and disturbance force), the period's end checked against the env's tensions bit for
bit, and the lowest tension inside each period kept. Tidied from the scripts that ran.

    python train/pilots/fall_limit.py step 0 0.2 0.3 0.4 0.5           # mpc-guarantee, ρ per column
    python train/pilots/fall_limit.py paths rl-supervisor 0 0.5          # every leaderboard path, seed 0
    python train/pilots/fall_limit.py paths rl-supervisor 0 0            # as trained (no limit)
"""

from __future__ import annotations

import math
import sys
from typing import Any

import numpy as np

from cspr_gym import physics
from cspr_gym.baselines.mpc import MPC
from cspr_gym.baselines.registry import ENV_REQUIREMENTS, MPC_LIFT_SCHEDULE
from cspr_gym.baselines.rl import SUPERVISOR_AGENT, RLController
from cspr_gym.references import FAMILIES
from cspr_gym.scenarios import make_env

SUBSTEPS = 20


def controller(name: str, ratio: float, params: Any, structure: dict[str, slice]) -> Any:
    """``mpc-guarantee`` or ``rl-supervisor`` with the fall ratio ``ratio`` (0: no limit)."""
    if name == "mpc-guarantee":
        return MPC(params, structure, tension_guarantee=True, lift_schedule=MPC_LIFT_SCHEDULE, fall_ratio=ratio)
    if name == "rl-supervisor":
        return RLController(params, structure, SUPERVISOR_AGENT, transform_options={"fall_ratio": ratio})
    raise ValueError(f"expected mpc-guarantee or rl-supervisor, got {name!r}")


def inside_periods(name: str, ratio: float, reference: str, seed: int, periods: int = 0) -> dict[str, Any]:
    """One realistic episode (the first ``periods`` periods; 0: all): the lowest plant tension (N) inside
    each period, and the time (s) some cable is slack or below T_min inside a period or at its end."""
    env = make_env(reference, scenario="realistic", **ENV_REQUIREMENTS.get(name, {}))
    u: Any = env.unwrapped
    ctrl = controller(name, ratio, u.nominal_params, u.observation_structure)
    obs, _ = env.reset(seed=seed)
    ctrl.reset()
    lows: list[float] = []
    slack_inside = slack_at_ends = 0
    while True:
        state = np.array(u.state, dtype=np.float64)
        action, _ = ctrl.predict(obs)
        obs, _, terminated, truncated, info = env.step(action)
        low, slack = math.inf, False
        for _ in range(SUBSTEPS):
            state, tensions, flags = physics.step(
                state,
                info["applied_torque"],
                u.params,
                dt=u.params.control_period / SUBSTEPS,
                force=info["disturbance_force"],
            )
            low = min(low, float(tensions.min()))
            slack = slack or bool(flags.any())
        if not np.array_equal(tensions, info["tensions"]):
            raise RuntimeError("the re-run period does not end at the env's tensions")
        lows.append(low)
        slack_inside += slack
        slack_at_ends += bool(np.any(info["slack"]))
        if terminated or truncated or len(lows) == periods:
            break
    dt = u.params.control_period
    below = sum(low < u.params.tension_min - 1e-3 for low in lows)
    return {
        "periods": len(lows),
        "ended_early": bool(terminated),
        "lowest_inside_n": min(lows),
        "below_t_min_inside_s": below * dt,
        "slack_inside_s": slack_inside * dt,
        "slack_at_period_ends_s": slack_at_ends * dt,
        "first_periods_lowest_n": [round(low, 2) for low in lows[:6]],
    }


def main(argv: list[str]) -> None:
    """``step SEED RHO...`` or ``paths CONTROLLER SEED RHO`` (see the module's docstring)."""
    if argv[0] == "step":
        for ratio in map(float, argv[2:]):
            print("mpc-guarantee", ratio, inside_periods("mpc-guarantee", ratio, "step", int(argv[1]), 50), flush=True)
        return
    name, seed, ratio = argv[1], int(argv[2]), float(argv[3])
    for family in ("paper", "held-out", "bounds", "shapes", "speed"):
        for reference in FAMILIES[family].paths:
            print(name, ratio, seed, reference, inside_periods(name, ratio, reference, seed), flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
