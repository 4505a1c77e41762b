"""rl-zoo end to end on CSPR-v0: train with rl-zoo's entry point and our hyperparameter file, enjoy the
agent with rl-zoo's entry point, record a video through ``python -m cspr_gym.commands.zoo``."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("rl_zoo3")
pytest.importorskip("moviepy")

from cspr_gym.commands.zoo import _with_saved_env_kwargs, main

ROOT = Path(__file__).resolve().parents[1]
PPO_YML = ROOT / "train" / "hyperparams" / "ppo-residual.yml"  # ppo.yml draws its own paths (TrainingPaths)
#: A budget that only checks the pipeline: one rollout of 128 steps in one env, one epoch.
TINY = ["-n", "128", "--hyperparams", "n_envs:1", "n_steps:128", "batch_size:64", "n_epochs:1"]


def _run(*args: str) -> str:
    done = subprocess.run([sys.executable, "-m", *args], capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    return done.stdout


def test_record_video_env_gets_the_saved_env_kwargs() -> None:
    import rl_zoo3.utils

    create = _with_saved_env_kwargs(rl_zoo3.utils.create_test_env)
    saved = {"env_kwargs": {"frame_skip": 5, "reference": "random"}}
    env = create("CSPR-v0", n_envs=1, hyperparams=saved, env_kwargs={"reference": "hold"}, should_render=False)
    env.reset()
    unwrapped = env.envs[0].unwrapped
    assert unwrapped.dt == pytest.approx(5 * unwrapped.params.control_period)  # saved frame_skip: 5
    assert unwrapped.reference.name == "hold"  # the command line wins
    env.close()


def test_usage_without_a_script(capsys: pytest.CaptureFixture[str]) -> None:
    assert main([]) == 2
    assert "record_video" in capsys.readouterr().err


@pytest.mark.slow
def test_train_enjoy_record_video(tmp_path: Path) -> None:
    logs = str(tmp_path / "logs")
    common = ["--algo", "ppo", "--env", "CSPR-v0"]
    _run(
        "rl_zoo3.train",
        *common,
        "--gym-packages",
        "cspr_gym",
        "--conf-file",
        str(PPO_YML),
        "-f",
        logs,
        "--eval-freq",
        "-1",
        "--seed",
        "0",
        *TINY,
    )
    run = tmp_path / "logs" / "ppo" / "CSPR-v0_1"
    assert (run / "CSPR-v0.zip").is_file() and (run / "CSPR-v0" / "vecnormalize.pkl").is_file()

    # enjoy: the saved env_kwargs (frame_skip 5) apply, so the 3 s hold path is 300 agent steps
    out = _run(
        "rl_zoo3.enjoy",
        *common,
        "--gym-packages",
        "cspr_gym",
        "-f",
        logs,
        "--exp-id",
        "1",
        "-n",
        "310",
        "--no-render",
        "--deterministic",
        "--env-kwargs",
        "reference:'hold'",
    )
    assert "Episode Length 300" in out

    _run(
        "cspr_gym.commands.zoo",
        "record_video",
        *common,
        "-f",
        logs,
        "--exp-id",
        "1",
        "-n",
        "20",
        "--no-render",
        "--deterministic",
        "--env-kwargs",
        "reference:'hold'",
    )
    videos = list((run / "videos").glob("*.mp4"))
    assert len(videos) == 1 and videos[0].stat().st_size > 1000
