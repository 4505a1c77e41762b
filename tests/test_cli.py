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


def test_output_path_error_is_a_value_error() -> None:
    assert issubclass(OutputPathError, ValueError)
    with pytest.raises(OutputPathError, match="--json"):
        output_file(Path(sys.prefix), "--json")
