"""Broken agent folders give one clear error naming the file: RLController, load_agent, cspr evaluate
--agent, cspr agent-report and cspr train --resume."""

from __future__ import annotations

import pickle
import shutil
import zipfile
from collections.abc import Callable
from pathlib import Path

import pytest

pytest.importorskip("stable_baselines3")

from cspr_gym.baselines.rl import DEFAULT_AGENT, RLController, load_agent
from cspr_gym.cli import main
from cspr_gym.params import RobotParams
from cspr_gym.scenarios import make_env


def _copy_agent(tmp_path: Path) -> Path:
    agent = tmp_path / "agent"
    shutil.copytree(DEFAULT_AGENT, agent)
    return agent


def _invalid_yaml(agent: Path) -> None:
    (agent / "config.yml").write_text("args: [ppo,\n")


def _list_yaml(agent: Path) -> None:
    (agent / "config.yml").write_text("- ppo\n- 1\n")


def _args_list(agent: Path) -> None:
    (agent / "config.yml").write_text("args: [ppo]\n")


def _other_algo(agent: Path) -> None:
    text = (agent / "config.yml").read_text()
    (agent / "config.yml").write_text(text.replace("  algo: ppo\n", "  algo: sac\n", 1))


def _truncated_stats(agent: Path) -> None:
    data = (agent / "vecnormalize.pkl").read_bytes()
    (agent / "vecnormalize.pkl").write_bytes(data[: len(data) // 3])


def _foreign_stats(agent: Path) -> None:
    (agent / "vecnormalize.pkl").write_bytes(pickle.dumps({"mean": [0.0]}))


def _truncated_policy(agent: Path) -> None:
    _rewrite_zip(agent / "model.zip", "policy.pth", lambda data: data[: len(data) // 2])


def _not_a_zip(agent: Path) -> None:
    (agent / "model.zip").write_bytes(b"not a zip")


def _rewrite_zip(path: Path, member: str, change: Callable[[bytes], bytes]) -> None:
    with zipfile.ZipFile(path) as archive:
        members = {name: archive.read(name) for name in archive.namelist()}
    members[member] = change(members[member])
    with zipfile.ZipFile(path, "w") as archive:
        for name, data in members.items():
            archive.writestr(name, data)


#: breakage → (file the message must name, a piece of the message).
BREAKAGES: dict[str, tuple[Callable[[Path], None], str, str]] = {
    "invalid config.yml": (_invalid_yaml, "config.yml", "is not valid YAML"),
    "list-valued config.yml": (_list_yaml, "config.yml", "must be a mapping"),
    "list-valued args": (_args_list, "config.yml", "args must be a mapping"),
    "config names another algo": (_other_algo, "model.zip", "holds a ppo policy"),
    "truncated vecnormalize.pkl": (_truncated_stats, "vecnormalize.pkl", "is not VecNormalize statistics"),
    "foreign vecnormalize.pkl": (_foreign_stats, "vecnormalize.pkl", "holds a dict"),
    "truncated policy.pth": (_truncated_policy, "model.zip", "cannot load"),
    "model.zip not a zip": (_not_a_zip, "model.zip", "is not a Stable-Baselines3 model archive"),
}


@pytest.fixture(params=list(BREAKAGES))
def broken(request: pytest.FixtureRequest, tmp_path: Path) -> tuple[Path, str, str]:
    breakage, file, message = BREAKAGES[request.param]
    agent = _copy_agent(tmp_path)
    breakage(agent)
    return agent, file, message


def test_rl_controller(broken: tuple[Path, str, str]) -> None:
    agent, file, message = broken
    env = make_env("hold")
    u = env.unwrapped
    with pytest.raises(ValueError, match=message) as exc:
        RLController(u.nominal_params, u.observation_structure, agent)  # type: ignore[attr-defined]
    assert str(agent / file) in str(exc.value)


def test_load_agent(broken: tuple[Path, str, str]) -> None:
    agent, file, message = broken
    with pytest.raises(ValueError, match=message) as exc:
        load_agent(agent, reference="hold")
    assert str(agent / file) in str(exc.value)


@pytest.mark.parametrize("command", ["evaluate", "agent-report"])
def test_commands(broken: tuple[Path, str, str], capsys: pytest.CaptureFixture[str], command: str) -> None:
    agent, file, message = broken
    if command == "evaluate":
        argv = ["evaluate", "--controller", "rl", "--agent", str(agent), "--reference", "hold"]
    else:
        argv = ["agent-report", str(agent)]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(agent / file) in err and message in err


@pytest.mark.parametrize("breakage", ["truncated policy.pth", "foreign vecnormalize.pkl", "model.zip not a zip"])
def test_train_resume(tmp_path: Path, capsys: pytest.CaptureFixture[str], breakage: str) -> None:
    change, file, message = BREAKAGES[breakage]
    agent = _copy_agent(tmp_path)
    change(agent)
    run = tmp_path / "run"
    run.mkdir()
    shutil.copyfile(agent / "model.zip", run / "best_model.zip")
    shutil.copyfile(agent / "vecnormalize.pkl", run / "vecnormalize.pkl")
    name = {"model.zip": "best_model.zip"}.get(file, file)
    argv = ["train", "--algo", "ppo", "--resume", str(run / "best_model.zip"), "--total-timesteps", "8"]
    argv += ["--n-envs", "1", "--out", str(tmp_path / "out"), "--no-progress-bar"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(run / name) in err and message in err


def test_agent_folder_still_loads() -> None:
    ctrl = RLController(RobotParams(), make_env("hold").unwrapped.observation_structure)  # type: ignore[attr-defined]
    assert ctrl.normalizer is not None and ctrl.model.observation_space.shape == (9,)
