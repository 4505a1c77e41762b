"""rl-supervisor's stage-3 pilot (docs/rl.md): when to switch from the first base to ``high_base`` at the top. The
supervisor with a zero action (no network: rl-mpc, and mpc-guarantee where the plan is high) on a leaderboard path,
realistic, seeds 0-2; prints how each episode ended and its path error. ``reference`` switches where the reference
alone is above the height (the rule first tried), ``plan`` where the reference or its preview is (the shipped one).
Tidied from the script that ran.

    python train/pilots/supervisor_switch.py -0.35 reference      # leaves the workspace
    python train/pilots/supervisor_switch.py -0.45 reference
    python train/pilots/supervisor_switch.py -0.35 plan
    python train/pilots/supervisor_switch.py -0.35 plan random-7001
"""

from __future__ import annotations

import sys
from typing import Any

import numpy as np

from cspr_gym.baselines.base import Controller
from cspr_gym.baselines.registry import ENV_REQUIREMENTS, evaluate
from cspr_gym.baselines.supervisor import MPCSupervisor


class ReferenceSwitch(MPCSupervisor):
    """The supervisor whose ``high_base`` switch looks at the reference alone, not its preview."""

    def planned_height(self, obs: Any) -> float:
        """The reference's height (m)."""
        return float(obs[self.structure["reference_position"]][2])


class ZeroAction(Controller):
    """A supervisor with a zero action at every period."""

    require_finite = False

    def __init__(self, params: Any, structure: dict[str, slice], height: float, rule: str) -> None:
        super().__init__(params, structure)
        cls = ReferenceSwitch if rule == "reference" else MPCSupervisor
        self.supervisor = cls(
            params,
            structure,
            bases=("rl-mpc", "mpc-guarantee", "pid-bounded"),
            dead_zone=0.2,
            gate_height=height,
            gate_error=0.04,
            high_base="mpc-guarantee",
        )

    def reset(self) -> None:
        """Start an episode."""
        super().reset()
        self.supervisor.reset()

    def control_observation(self, observation: Any) -> Any:
        """The supervisor's command for a zero action."""
        return self.supervisor.torques(observation, np.zeros(2))[0]


def main(height: float, rule: str, path: str) -> None:
    """Run the rule on ``path``."""
    for seed in (0, 1, 2):
        episode, m = evaluate(
            lambda p, s: ZeroAction(p, s, height, rule),
            path,
            seed=seed,
            scenario="realistic",
            **ENV_REQUIREMENTS["mpc-ff"],
        )
        error = 1e3 * max(float(m["contour_error_rms_m"]), float(m["path_coverage_rms_m"]))
        print(f"seed {seed}: {episode.termination_reason or 'path done'}, path error {error:.2f} mm")


if __name__ == "__main__":
    main(float(sys.argv[1]), sys.argv[2], sys.argv[3] if len(sys.argv) > 3 else "top-dwell")
