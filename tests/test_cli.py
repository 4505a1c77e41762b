"""The ``cspr`` command line: bad output paths are refused before any work, with exit code 2 and one line."""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any

import pytest

from cspr_gym.cli import main
from cspr_gym.commands import bench, evaluate, reproduce, train
from cspr_gym.commands._output import OutputPathError, output_file, output_folder


def _no_work(*_args: Any, **_kwargs: Any) -> Any:
    raise AssertionError("the command started its work before checking its output path")


@pytest.fixture
def no_work(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every command's work fails the test: the path check must come first."""
    monkeypatch.setattr(evaluate, "evaluate", _no_work)
    monkeypatch.setattr(reproduce, "run_reproduction", _no_work)
    monkeypatch.setattr(train, "make_envs", _no_work)
    monkeypatch.setattr(bench, "measure", _no_work)


def _unwritable(tmp_path: Path) -> Path:
    """A folder this process cannot write in (root ignores permission bits: then /proc)."""
    if os.geteuid() != 0:  # type: ignore[attr-defined,unused-ignore]
        folder = tmp_path / "read-only"
        folder.mkdir()
        folder.chmod(0o500)
        return folder
    if not Path("/proc/self").is_dir():
        pytest.skip("running as root without /proc: no folder root cannot write")
    return Path("/proc")


def bad_folders(tmp_path: Path) -> dict[str, tuple[Path, str]]:
    """Each bad folder path and a piece of its message."""
    a_file = tmp_path / "a_file.txt"
    a_file.write_text("x")
    return {
        "existing file": (a_file, "is not a folder"),
        "/dev/null": (Path(os.devnull), "is not a folder"),
        "under a file": (a_file / "sub", "which is a file"),
        "unwritable": (_unwritable(tmp_path) / "out", "cannot write in the folder"),
    }


def bad_files(tmp_path: Path) -> dict[str, tuple[Path, str]]:
    """Each bad file path and a piece of its message."""
    a_file = tmp_path / "a_file.txt"
    a_file.write_text("x")
    folder = tmp_path / "folder.png"
    folder.mkdir()
    return {
        "existing folder": (folder, "is a folder"),
        "under a file": (a_file / "out.png", "which is a file"),
        "unwritable": (_unwritable(tmp_path) / "out.png", "cannot write in the folder"),
    }


CASES_FOLDER = ["existing file", "/dev/null", "under a file", "unwritable"]
CASES_FILE = ["existing folder", "under a file", "unwritable"]


def _run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    code = main(argv)
    return code, capsys.readouterr().err


@pytest.mark.usefixtures("no_work")
@pytest.mark.parametrize("case", CASES_FOLDER)
@pytest.mark.parametrize(
    "command",
    [
        ["reproduce", "--out"],
        ["train", "--algo", "ppo", "--total-timesteps", "8", "--out"],
        ["bench", "--profile"],
    ],
    ids=["reproduce --out", "train --out", "bench --profile"],
)
def test_bad_output_folder(tmp_path: Path, capsys: pytest.CaptureFixture[str], command: list[str], case: str) -> None:
    if command[0] == "train":
        pytest.importorskip("stable_baselines3")
    path, message = bad_folders(tmp_path)[case]
    code, err = _run([*command, str(path)], capsys)
    assert code == 2
    assert err.count("\n") == 1 and str(path) in err and message in err


@pytest.mark.usefixtures("no_work")
@pytest.mark.parametrize("case", CASES_FILE)
@pytest.mark.parametrize(
    "command",
    [
        ["evaluate", "--controller", "pid", "--reference", "hold", "--json"],
        ["evaluate", "--controller", "pid", "--reference", "hold", "--plot"],
        ["bench", "--json"],
    ],
    ids=["evaluate --json", "evaluate --plot", "bench --json"],
)
def test_bad_output_file(tmp_path: Path, capsys: pytest.CaptureFixture[str], command: list[str], case: str) -> None:
    path, message = bad_files(tmp_path)[case]
    code, err = _run([*command, str(path)], capsys)
    assert code == 2
    assert err.count("\n") == 1 and str(path) in err and message in err


def test_good_paths_pass_and_create_nothing(tmp_path: Path) -> None:
    folder = tmp_path / "new" / "deeper"
    assert output_folder(folder) == folder
    assert output_file(tmp_path / "x" / "out.json") == tmp_path / "x" / "out.json"
    assert output_file(os.devnull) == Path(os.devnull)  # a file output may be discarded
    existing = tmp_path / "old.json"
    existing.write_text("{}")
    assert output_file(existing) == existing and existing.read_text() == "{}"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old.json"]


def test_agent_report_checks_to(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    a_file = tmp_path / "a_file.txt"
    a_file.write_text("x")
    code, err = _run(["agent-report", str(tmp_path), "--to", str(a_file)], capsys)
    assert code == 2 and "--to" in err and str(a_file) in err


def test_agent_report_takes_transform_options(capsys: pytest.CaptureFixture[str]) -> None:
    from cspr_gym.baselines.rl import BOUNDED_AGENT
    from cspr_gym.commands.train import transform_options_argument

    assert transform_options_argument(["fall_ratio=0.5", "flag=true", "name=x"]) == {
        "fall_ratio": 0.5,
        "flag": True,
        "name": "x",
    }
    # the options reach the agent's controller (ppo-bounded's transform takes none), before any episode
    for extra in ([], ["--test-paths", "1"]):
        code, err = _run(["agent-report", str(BOUNDED_AGENT), *extra, "--transform-option", "fall_ratio=0.5"], capsys)
        assert code == 2 and "fall_ratio" in err and "controller_transform" in err
    code, err = _run(["agent-report", str(BOUNDED_AGENT), "--transform-option", "fall_ratio"], capsys)
    assert code == 2 and "KEY=VALUE" in err


def test_output_path_error_is_a_value_error() -> None:
    assert issubclass(OutputPathError, ValueError)
    with pytest.raises(OutputPathError, match="--json"):
        output_file(Path(sys.prefix), "--json")


# --- user controllers that fail: the message names the controller, the call and what was expected ---

CONTROLLER_MODULES = {
    "raises": """
import numpy as np
class Ctrl:
    def __init__(self, params, observation_structure):
        pass
    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        raise RuntimeError("boom")
""",
    "returns_none": """
class Ctrl:
    def __init__(self, params, observation_structure):
        pass
    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        return None
""",
    "bad_action": """
import numpy as np
class Ctrl:
    def __init__(self, params, observation_structure):
        pass
    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        return np.zeros(2), None
""",
    "wrong_init": """
class Ctrl:
    def __init__(self):
        pass
    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        return None
""",
    "syntax_error": """
class Ctrl(:
    pass
""",
    "hangs": """
import numpy as np
class Ctrl:
    def __init__(self, params, observation_structure):
        pass
    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        while True:
            pass
""",
}

EXPECTED = {
    "raises": ["predict(observation, state, episode_start, deterministic) raised RuntimeError: boom"],
    "returns_none": ["returned None", "expected a tuple (action, state)"],
    "bad_action": ["returned an action the env refused"],
    "wrong_init": ["Ctrl(params, observation_structure) raised TypeError", "expected __init__(self, params"],
    "syntax_error": ["a syntax error in", "line 2"],
    "hangs": ["ran longer than the time limit of 0.5 s"],
}


@pytest.mark.parametrize("command", ["evaluate", "demo"])
@pytest.mark.parametrize("kind", list(CONTROLLER_MODULES))
def test_user_controller_failures_are_named(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], command: str, kind: str
) -> None:
    if kind == "hangs" and command == "demo":
        pytest.skip("the time limit is an option of evaluate")
    module = f"user_ctrl_{kind}_{command}"
    (tmp_path / f"{module}.py").write_text(CONTROLLER_MODULES[kind])
    monkeypatch.chdir(tmp_path)
    name = f"{module}:Ctrl"
    argv = [command, "--controller", name, "--reference", "hold"]
    if kind == "hangs":
        argv += ["--episode-timeout", "0.5"]
    code, err = _run(argv, capsys)
    assert code == 2
    assert err.count("\n") == 1, err
    assert module in err
    for piece in EXPECTED[kind]:
        assert piece in err


@pytest.mark.parametrize("controller", [":", "nomodule:", ":Cls", "a b:C"])
def test_malformed_controller_name_is_named(capsys: pytest.CaptureFixture[str], controller: str) -> None:
    code, err = _run(["evaluate", "--controller", controller, "--reference", "hold"], capsys)
    assert code == 2 and repr(controller) in err and "expected 'package.module:ClassName'" in err


def test_evaluate_help_lists_the_controllers(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["evaluate", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    for name in ("mpc", "mpc-preview", "pid-antiwindup", "feedforward", "rl", "package.module:ClassName"):
        assert name in out


@pytest.mark.parametrize(
    "argv",
    [
        ["evaluate", "--controller", "pid", "--reference", "hold", "--seed", "-1"],
        ["demo", "--seed", "-1"],
        ["reproduce", "--seed", "-1"],
        ["bench", "--seed", "-1"],
        ["agent-report", ".", "--seed", "-1"],
    ],
    ids=lambda a: a[0],
)
def test_negative_seed_is_refused(capsys: pytest.CaptureFixture[str], argv: list[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    assert "expected a non-negative integer seed, got -1" in capsys.readouterr().err


def test_train_negative_seed_is_refused(capsys: pytest.CaptureFixture[str]) -> None:
    code, err = _run(["train", "--seed", "-1"], capsys)
    assert code == 2 and "--seed must be a non-negative integer seed, got -1" in err


def test_train_defaults_to_the_shipped_agents_algorithm() -> None:
    from cspr_gym.baselines.rl import DEFAULT_AGENT, read_agent_config

    assert train.Args().algo == read_agent_config(DEFAULT_AGENT)["args"]["algo"] == "ppo"


def test_a_subcommand_imports_only_its_own_module() -> None:
    # `cspr train ...` does not pay the start-up of the controllers, matplotlib or scipy.signal
    import subprocess

    code = (
        "import sys; from cspr_gym.cli import build_parser; p = build_parser('train'); "
        "p.parse_args(['agent-report', 'x']); "
        "heavy = ('cspr_gym.baselines.mpc', 'matplotlib', 'scipy.signal', 'joblib'); "
        "print(sorted(m for m in heavy if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
    with pytest.raises(SystemExit):  # `cspr --help` and unknown words still see every subcommand
        main(["--help"])
