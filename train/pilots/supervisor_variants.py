"""rl-supervisor's stage-3 pilot (docs/rl.md): an agent's network with the supervisor around it changed (the
options of its MPCSupervisorFeedback, a JSON object; null removes an option), on leaderboard paths, realistic,
seeds 0-2; prints each path error (the larger of contour and coverage RMS, mean over the seeds), the plant's time
outside the bounds and the slack time. Tidied from the script that ran; the table in docs/rl.md used the agent of
576bda4 (``git show 576bda4:baselines/agents/ppo-supervisor/model.zip`` and its vecnormalize.pkl, config.yml).

    python train/pilots/supervisor_variants.py AGENT_DIR '{"gate_error": 0.04}'
    python train/pilots/supervisor_variants.py AGENT_DIR '{"gate_error": 0.04, "bases": ["rl-mpc",
        "mpc-guarantee", "pid-bounded"], "high_base": "mpc-guarantee"}' top-dwell,lemniscate-2s
"""

from __future__ import annotations

import json
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from cspr_gym.baselines.registry import ENV_REQUIREMENTS, evaluate
from cspr_gym.baselines.rl import RLController

#: The paths where the shipped agent's gate opened (docs/rl.md).
GATED = (
    "top-dwell",
    "vertical-fast",
    "circle-2s-east",
    "lemniscate-2s",
    "fast-random-8001",
    "fast-random-8002",
    "circle-1.5s",
    "step",
)


def variant(agent: Path, changes: dict[str, Any], folder: Path) -> Path:
    """A copy of the agent folder in ``folder`` whose supervisor options have ``changes``."""
    for name in ("model.zip", "vecnormalize.pkl"):
        shutil.copyfile(agent / name, folder / name)
    config = yaml.safe_load((agent / "config.yml").read_text())
    for spec in config["env_wrapper"]:
        for name, options in spec.items():
            if name.endswith("MPCSupervisorFeedback"):
                for key, value in changes.items():
                    if value is None:
                        options.pop(key, None)
                    else:
                        options[key] = value
    (folder / "config.yml").write_text(yaml.safe_dump(config, sort_keys=False))
    return folder


def main(agent: Path, changes: dict[str, Any], paths: tuple[str, ...]) -> None:
    """Run the variant on ``paths``."""
    with tempfile.TemporaryDirectory() as tmp:
        folder = variant(agent, changes, Path(tmp))
        for path in paths:
            rows = []
            for seed in (0, 1, 2):
                _, m = evaluate(
                    lambda p, s: RLController(p, s, folder),
                    path,
                    seed=seed,
                    scenario="realistic",
                    **ENV_REQUIREMENTS["mpc-ff"],
                )
                error = max(float(m["contour_error_rms_m"]), float(m["path_coverage_rms_m"]))
                rows.append((1e3 * error, m["time_outside_bounds_s"], m["time_slack_s"]))
            error, outside, slack = np.mean(np.array(rows, dtype=float), axis=0)
            print(f"{path:18s} {error:8.2f} mm, outside the bounds {outside:.3f} s, slack {slack:.4f} s")


if __name__ == "__main__":
    main(
        Path(sys.argv[1]),
        json.loads(sys.argv[2]) if len(sys.argv) > 2 else {},
        tuple(sys.argv[3].split(",")) if len(sys.argv) > 3 else GATED,
    )
