"""`cspr train` on a staged hyperparameter file: one command, the stages in sequence, each resumed from the last."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from cspr_gym.commands.train import Args, load_stages, train

HYPERPARAMS = Path(__file__).resolve().parent.parent / "train" / "hyperparams"


def _tiny(tmp_path: Path, small_hyperparams: Callable[..., Path]) -> Path:
    """rl-supervisor's first two stage files at a tiny budget, and a staged file of them (40 + 32 steps)."""
    for name in ("ppo-supervisor-sde.yml", "ppo-supervisor-gated.yml"):
        small_hyperparams(name, n_steps=16, batch_size=32, n_epochs=1, n_envs=2)
    staged = tmp_path / "staged.yml"
    stages = [
        {"hyperparams": "ppo-supervisor-sde.yml", "timesteps": 40},
        {"hyperparams": "ppo-supervisor-gated.yml", "timesteps": 32},
    ]
    staged.write_text(yaml.safe_dump({"CSPR-v0": {"stages": stages}}))
    return staged


def _common(**extra: Any) -> dict[str, Any]:
    common: dict[str, Any] = dict(
        seed=5,
        scenario="randomized",
        eval_freq=32,
        eval_episodes=1,
        eval_reward="shaped",
        checkpoint_freq=10**9,
        progress_bar=False,
    )
    return {**common, **extra}


@pytest.mark.slow
def test_a_staged_file_trains_as_its_stages_run_one_after_the_other(
    tmp_path: Path, small_hyperparams: Callable[..., Path], policy_weights: Callable[[Path], dict[str, Any]]
) -> None:
    """One command = stage 1, then stage 2 resumed from stage 1's checkpoint at its last step (and its
    VecNormalize): the same weights and statistics to the bit as the two commands run by hand."""
    staged = _tiny(tmp_path, small_hyperparams)
    run = train(Args(**_common(hyperparams=str(staged), out=str(tmp_path / "staged"))), "test")
    first = train(
        Args(
            **_common(
                checkpoint_freq=40,
                hyperparams=str(tmp_path / "ppo-supervisor-sde.yml"),
                total_timesteps=40,
                out=str(tmp_path / "one"),
            )
        ),
        "test",
    )
    second = train(
        Args(
            **_common(
                hyperparams=str(tmp_path / "ppo-supervisor-gated.yml"),
                total_timesteps=32,
                resume=str(first / "checkpoints" / "rl_model_40_steps.zip"),
                out=str(tmp_path / "two"),
            )
        ),
        "test",
    )
    for name in ("final_model.zip", "best_model.zip"):
        a, b = policy_weights(run / "stage2" / name), policy_weights(second / name)
        assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a), name
    for name in ("final_vecnormalize.pkl", "vecnormalize.pkl"):
        assert (run / "stage2" / name).read_bytes() == (second / name).read_bytes(), name
    # the run's own files: the last stage's best model, the earlier stage's evaluations, both stages' costs
    assert (run / "best_model.zip").read_bytes() == (run / "stage2" / "best_model.zip").read_bytes()
    for name in ("vecnormalize.pkl", "evaluations.npz", "evaluations_stage1.npz", "learning_curve_stage1.png"):
        assert (run / name).is_file(), name
    config = yaml.safe_load((run / "config.yml").read_text())
    assert [s["timesteps"] for s in config["stages"]] == [40, 32]
    summary = yaml.safe_load((run / "training.json").read_text())
    assert summary["total_timesteps"] >= 72 and len(summary["stages"]) == 2
    assert summary["stages"][1]["start_timesteps"] == 40


def test_staged_file_errors(tmp_path: Path, small_hyperparams: Callable[..., Path]) -> None:
    staged = _tiny(tmp_path, small_hyperparams)
    with pytest.raises(ValueError, match="--total-timesteps and --resume do not apply"):
        train(Args(hyperparams=str(staged), total_timesteps=10, out=str(tmp_path / "x")), "test")
    bad = tmp_path / "bad.yml"
    for entry, message in (
        ({"stages": [], "n_envs": 2}, "must hold only 'stages'"),
        ({"stages": []}, "non-empty list"),
        ({"stages": [{"hyperparams": "ppo-supervisor-sde.yml"}]}, "exactly the keys"),
        ({"stages": [{"hyperparams": "ppo-supervisor-sde.yml", "timesteps": 0}]}, "integer >= 1"),
        ({"stages": [{"hyperparams": "staged.yml", "timesteps": 5}]}, "is itself staged"),
        ({"stages": [{"hyperparams": "missing.yml", "timesteps": 5}]}, "does not exist"),
    ):
        bad.write_text(yaml.safe_dump({"CSPR-v0": entry}))
        with pytest.raises(ValueError, match=message):
            load_stages(bad)


def test_the_shipped_staged_file_names_existing_stages() -> None:
    stages = load_stages(HYPERPARAMS / "ppo-supervisor.yml")
    assert [s.hyperparams.name for s in stages][:2] == ["ppo-supervisor-sde.yml", "ppo-supervisor-gated.yml"]
    assert [s.timesteps for s in stages][:2] == [80_000, 40_000]
