"""rl-supervisor's first pilot (docs/rl.md): the three bases and two fixed supervisors (a hand rule, a constant
half blend of mpc-guarantee into mpc-ff) on paths of one training family drawn with the seeds 3,000,000 + k
(never a leaderboard path), realistic, episode seed 0; prints each path error (the larger of contour and coverage
RMS) and the geometric mean per controller. ``moves`` keeps its vertical sequences only.

    python train/pilots/supervisor_fixed_blends.py top 3
    python train/pilots/supervisor_fixed_blends.py moves 8
"""

from __future__ import annotations

import sys
from typing import Any

import numpy as np

from cspr_gym.baselines.base import Controller
from cspr_gym.baselines.registry import ENV_REQUIREMENTS, evaluate
from cspr_gym.baselines.supervisor import MPCSupervisor
from cspr_gym.training_paths import FAMILIES, TrainingPathConfig, sample_training_path


class FixedSupervisor(Controller):
    """The supervisor with a constant action, or an action from ``rule(observation, structure)``."""

    require_finite = False

    def __init__(self, params: Any, structure: dict[str, slice], action: Any, rule: Any = None) -> None:
        super().__init__(params, structure)
        self.supervisor = MPCSupervisor(params, structure)
        self.action = np.asarray(action, dtype=float)
        self.rule = rule

    def reset(self) -> None:
        """Start an episode."""
        super().reset()
        self.supervisor.reset()

    def control_observation(self, observation: Any) -> Any:
        """The supervisor's command for the action."""
        action = self.action if self.rule is None else self.rule(observation, self.observation_structure)
        return self.supervisor.torques(observation, action)[0]


def hand_rule(obs: Any, s: dict[str, slice]) -> Any:
    """mpc-guarantee where the reference is high, pid-bounded where the tracking error exceeds 1 cm."""
    reference, position = obs[s["reference_position"]], obs[s["position"]]
    if reference[2] > -0.33:
        return np.array([1.0, 0.0])
    if np.linalg.norm(reference - position) > 0.01:
        return np.array([0.0, 1.0])
    return np.zeros(2)


def main(family: str, count: int) -> None:
    """Run the controllers on ``count`` paths of ``family``."""
    config = TrainingPathConfig(**{f: float(f == family) for f in FAMILIES})  # type: ignore[arg-type]
    controllers: dict[str, Any] = {
        "mpc-ff": "mpc-ff",
        "mpc-guarantee": "mpc-guarantee",
        "pid-bounded": "pid-bounded",
        "hand rule": lambda p, s: FixedSupervisor(p, s, [0.0, 0.0], hand_rule),
        "half mpc-guarantee": lambda p, s: FixedSupervisor(p, s, [0.5, 0.0]),
    }
    errors: dict[str, list[float]] = {name: [] for name in controllers}
    for k in range(count):
        _, ref = sample_training_path(np.random.default_rng(3_000_000 + k), None, config)
        if family == "moves" and np.ptp(ref.waypoints[:, 0]) > 1e-9:  # type: ignore[attr-defined]
            continue
        for name, controller in controllers.items():
            _, m = evaluate(controller, ref, scenario="realistic", **ENV_REQUIREMENTS["mpc-ff"])
            error = 1e3 * max(float(m["contour_error_rms_m"]), float(m["path_coverage_rms_m"]))
            errors[name].append(error)
            print(
                f"{k} {name:18s} {error:8.2f} mm, outside the bounds {m['time_outside_bounds_s']:.3f} s, "
                f"ended {m['terminated']}"
            )
    for name, values in errors.items():
        print(f"{name}: geometric mean path error {float(np.exp(np.mean(np.log(values)))):.2f} mm")


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]))
