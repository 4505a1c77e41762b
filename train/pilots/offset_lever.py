"""The lever of ``rl-mpc`` (docs/scenarios.md, docs/rl.md): a constant offset of the reference ``mpc-ff`` tracks.

The elastic cables stretch by T/k (about 0.1–0.2 mm), the encoders place the mass where rigid cables
would, and ``mpc-ff``'s integrator holds that *measured* pose on the reference: the mass hangs below
it. Moving the reference up by the stretch is what ``rl-mpc``'s action can do. This pilot measures
the lever with a constant upward offset dz (no network) under three worlds:

* ``randomized`` and ``randomized-dynamics``, on the first paths of the training distribution's
  selection set (``validation_paths(1_000_000, ...)``), seeds 0–1: contour RMS (mm);
* ``realistic``, on leaderboard paths (held-out and shapes), seeds 0–2: the path error the leaderboard
  scores (the larger of contour and coverage RMS, mm).

    python train/pilots/offset_lever.py training 7          # both training worlds, 7 selection paths
    python train/pilots/offset_lever.py realistic           # random-7001..7003 and the four shapes
    python train/pilots/offset_lever.py lever               # docs/rl.md's table: realistic, seed 0, dz to 0.3 mm
"""

from __future__ import annotations

import sys
from typing import Any

import numpy as np

from cspr_gym.baselines.base import Controller
from cspr_gym.baselines.registry import ENV_REQUIREMENTS, evaluate
from cspr_gym.baselines.residual import MPCResidual
from cspr_gym.training_paths import validation_paths

OFFSETS = (0.0, 0.5e-4, 1e-4, 1.5e-4)  # m, upwards


class ConstantOffset(Controller):
    """``mpc-ff`` tracking its reference (and preview) moved up by ``dz`` (m): ``rl-mpc``'s transform
    with a constant action."""

    def __init__(self, params: Any, structure: dict[str, slice], dz: float) -> None:
        super().__init__(params, structure)
        self.residual = MPCResidual(params, structure, limit=0.0, offset_limit=1e-3)
        self.action = np.array([0.0, 0.0, dz / 1e-3])

    def reset(self) -> None:
        """Start an episode: the MPC's state too."""
        super().reset()
        self.residual.reset()

    def control_observation(self, obs: Any) -> Any:
        """Motor torques (N·m): the MPC on the moved reference."""
        base, correction = self.residual.torques(obs, self.action)
        return base + correction


def error(reference: Any, scenario: str, dz: float, seeds: tuple[int, ...], coverage: bool) -> float:
    """Mean over the seeds of the contour RMS (or the leaderboard's path error), mm."""
    out = []
    for seed in seeds:
        _, m = evaluate(
            lambda p, s: ConstantOffset(p, s, dz), reference, scenario=scenario, seed=seed, **ENV_REQUIREMENTS["mpc-ff"]
        )
        e = m["contour_error_rms_m"]
        out.append(max(e, m["path_coverage_rms_m"]) if coverage else e)
    return 1e3 * float(np.mean(out))


def main(argv: list[str]) -> None:
    """Print the table of the mode ``argv[0]``."""
    mode = argv[0] if argv else "training"
    header = " ".join(f"{1e3 * dz:.2f} mm" for dz in OFFSETS)
    if mode == "training":
        count = int(argv[1]) if len(argv) > 1 else 7
        for scenario in ("randomized", "randomized-dynamics"):
            print(f"{scenario}, contour RMS (mm), seeds 0-1, dz = {header}")
            for ref in validation_paths(1_000_000, count):
                row = [error(ref, scenario, dz, (0, 1), coverage=False) for dz in OFFSETS]
                gain = 100 * (1 - row[2] / row[0])
                cells = " ".join(f"{e:8.4f}" for e in row)
                print(f"  {ref.name:28s} {cells}   0.1 mm: {gain:+.2f} %", flush=True)
    elif mode == "realistic":
        print(f"realistic, path error (mm), seeds 0-2, dz = {header}")
        for name in ("random-7001", "random-7002", "random-7003", "helix", "rounded-square", "spiral", "saddle"):
            row = [error(name, "realistic", dz, (0, 1, 2), coverage=True) for dz in OFFSETS]
            gain = 100 * (1 - row[2] / row[0])
            cells = " ".join(f"{e:8.4f}" for e in row)
            print(f"  {name:28s} {cells}   0.1 mm: {gain:+.2f} %", flush=True)
    elif mode == "lever":
        offsets = (0.0, 1e-4, 2e-4, 3e-4)
        print("realistic, contour RMS (mm), seed 0, dz = " + " ".join(f"{1e3 * dz:.1f} mm" for dz in offsets))
        for name in ("random-3000001", "circle"):
            cells = " ".join(f"{error(name, 'realistic', dz, (0,), coverage=False):8.3f}" for dz in offsets)
            print(f"  {name:28s} {cells}", flush=True)
    else:
        raise SystemExit(f"expected 'training', 'realistic' or 'lever', got {mode!r}")


if __name__ == "__main__":
    main(sys.argv[1:])
