"""rl-supervisor's pilots (docs/rl.md, "How we got there"): a training checkpoint as an agent, on the first path
(seed 3,000,000) of each training family named, realistic, episode seed 0: the mean weights it applied, the share
of decisions off pure mpc-ff, and its path error against mpc-ff's.

    python train/pilots/supervisor_weights.py runs/ppo-supervisor-sde-seed13 80000 top moves smooth fast
"""

from __future__ import annotations

import shutil
import sys
import tempfile
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from cspr_gym.baselines.registry import ENV_REQUIREMENTS, evaluate
from cspr_gym.baselines.rl import RLController
from cspr_gym.training_paths import FAMILIES, TrainingPathConfig, sample_training_path


def path_error_mm(metrics: dict[str, Any]) -> float:
    """The leaderboard's path error (mm): the larger of contour and coverage RMS."""
    return 1e3 * max(float(metrics["contour_error_rms_m"]), float(metrics["path_coverage_rms_m"]))


class Logged(RLController):
    """The agent, recording the weights applied before each decision."""

    weights: ClassVar[list[Any]] = []

    def decide(self, raw: Any) -> Any:
        """The agent's decision; records the weights."""
        Logged.weights.append(self.residual.last_weights.copy())
        return super().decide(raw)


def main(run: Path, steps: int, families: list[str]) -> None:
    """The checkpoint of ``run`` at ``steps`` on one path of each of ``families``."""
    agent = Path(tempfile.mkdtemp())
    shutil.copy(run / "checkpoints" / f"rl_model_{steps}_steps.zip", agent / "model.zip")
    shutil.copy(run / "checkpoints" / f"rl_model_vecnormalize_{steps}_steps.pkl", agent / "vecnormalize.pkl")
    shutil.copy(run / "config.yml", agent / "config.yml")
    for family in families:
        config = TrainingPathConfig(**{f: float(f == family) for f in FAMILIES})  # type: ignore[arg-type]
        _, ref = sample_training_path(np.random.default_rng(3_000_000), None, config)
        _, m = evaluate(lambda p, s: Logged(p, s, agent), ref, scenario="realistic", **ENV_REQUIREMENTS["mpc-ff"])
        _, base = evaluate("mpc-ff", ref, scenario="realistic", **ENV_REQUIREMENTS["mpc-ff"])
        w = np.array(Logged.weights)
        Logged.weights = []
        print(
            f"{family}: mean weights {w.mean(0).round(3).tolist()}, off mpc-ff {np.mean(w[:, 0] < 1):.2f} of the "
            f"decisions; path error {path_error_mm(m):.2f} mm (mpc-ff {path_error_mm(base):.2f})"
        )


if __name__ == "__main__":
    main(Path(sys.argv[1]), int(sys.argv[2]), sys.argv[3:])
