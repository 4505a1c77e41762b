import json
import math

import numpy as np
import pytest

from cspr_gym.cli import main
from cspr_gym.commands.leaderboard import LeaderboardConfig, aggregate, run_leaderboard


class ExplodingController:
    """A user controller that raises mid-episode: its rows must report the failure."""

    def __init__(self, params, observation_structure) -> None:
        self.calls = 0

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        self.calls += 1
        if self.calls > 5:
            raise RuntimeError("boom")
        return np.zeros(3, dtype=np.float32), None


def _tiny(**changes):
    base = {
        "controllers": ("pid-antiwindup", "feedforward"),
        "references": ("hold", "random-7001"),
        "scenarios": ("nominal", "realistic"),
        "seeds": (0, 1),
        "jobs": 2,
    }
    return LeaderboardConfig(**{**base, **changes})


def _comparable(rows):
    skip = ("compute_time_mean_us", "compute_time_p99_us")
    return [{k: v for k, v in r.items() if not k.startswith(skip)} for r in rows]


def test_every_row_present_finite_and_reproducible() -> None:
    config = _tiny()
    rows = aggregate(run_leaderboard(config))
    assert len(rows) == 2 * 2 * 2
    keys = {(r["controller"], r["reference"], r["scenario"]) for r in rows}
    assert len(keys) == 8
    for r in rows:
        assert r["failed"] == 0, r["error"]
        assert r["episodes"] == (2 if r["scenario"] == "realistic" else 1)  # nominal: the seed changes nothing
        for key in ("contour_error_rms_m_mean", "tracking_error_max_m_mean", "tension_min_n_mean"):
            assert math.isfinite(r[key])
    # the realistic scenario is stochastic across seeds, the nominal one is not
    nominal = next(r for r in rows if r["scenario"] == "nominal" and r["controller"] == "pid-antiwindup")
    realistic = next(
        r
        for r in rows
        if r["scenario"] == "realistic" and r["controller"] == "pid-antiwindup" and r["reference"] == "hold"
    )
    assert nominal["contour_error_rms_m_std"] == 0.0
    assert realistic["contour_error_rms_m_std"] > 0.0
    again = aggregate(run_leaderboard(_tiny(backend="threading")))
    assert _comparable(again) == _comparable(rows)


def test_a_raising_controller_is_a_failed_row_not_a_crash() -> None:
    config = _tiny(controllers=("feedforward", "tests.test_leaderboard:ExplodingController"), scenarios=("nominal",))
    rows = aggregate(run_leaderboard(config))
    bad = [r for r in rows if r["controller"].endswith("ExplodingController")]
    good = [r for r in rows if r["controller"] == "feedforward"]
    assert bad and all(r["failed"] == r["episodes"] for r in bad)
    assert all("boom" in r["error"] for r in bad)
    assert good and all(r["failed"] == 0 for r in good)


def test_cli_writes_files(tmp_path) -> None:
    code = main(
        [
            "leaderboard", "--quick", "--only", "feedforward", "--controller", "pid-antiwindup",
            "--jobs", "2", "--out", str(tmp_path),
        ]
    )  # fmt: skip
    assert code == 0
    for name in ("leaderboard.md", "leaderboard.csv", "leaderboard.json", "contour_error.png"):
        assert (tmp_path / name).stat().st_size > 0
    data = json.loads((tmp_path / "leaderboard.json").read_text())
    assert {"commit", "packages", "machine", "config"} <= set(data["provenance"])
    assert len(data["rows"]) == 2 * 4 * 2
    assert (tmp_path / "contour_error.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--only", "nope"], "unknown controller 'nope'"),
        (["--only", "nomod.x:Y"], "cannot load controller"),
        (["--jobs", "0"], "jobs must be"),
    ],
)
def test_bad_arguments(argv, message, capsys, tmp_path) -> None:
    assert main(["leaderboard", "--quick", "--out", str(tmp_path), *argv]) == 2
    assert message in capsys.readouterr().err


def test_unknown_scenario_or_reference() -> None:
    with pytest.raises(ValueError, match="unknown scenario"):
        LeaderboardConfig(scenarios=("moon",))
    with pytest.raises(ValueError, match="unknown reference"):
        run_leaderboard(_tiny(references=("spiral",)))


@pytest.mark.slow
def test_quick_leaderboard_every_controller_every_row(tmp_path) -> None:
    """`cspr leaderboard --quick` as CI runs it: every default controller, the paper's four paths,
    nominal and realistic; every row present, none failed, the main metrics finite."""
    from cspr_gym.commands.leaderboard import DEFAULT_CONTROLLERS, DEFAULT_SCENARIOS

    assert main(["leaderboard", "--quick", "--out", str(tmp_path)]) == 0
    rows = json.loads((tmp_path / "leaderboard.json").read_text())["rows"]
    expected = {
        (c, r, s)
        for c in DEFAULT_CONTROLLERS
        for r in ("step", "circle", "lemniscate", "line")
        for s in DEFAULT_SCENARIOS
    }
    assert {(r["controller"], r["reference"], r["scenario"]) for r in rows} == expected
    for r in rows:
        assert r["failed"] == 0, (r["controller"], r["reference"], r["error"])
        for key in ("contour_error_rms_m_mean", "contour_error_max_m_mean", "tension_min_n_mean", "torque_max_nm_mean"):
            assert math.isfinite(r[key]), (r["controller"], r["reference"], key)
    # the paper's MPC keeps its tensions within the bounds on every path in both conditions
    for r in rows:
        if r["controller"] == "mpc" and r["reference"] != "step":
            assert r["time_outside_bounds_s_mean"] == 0.0 and r["time_slack_s_mean"] == 0.0


def test_a_user_controller_in_the_current_folder(tmp_path, monkeypatch) -> None:
    (tmp_path / "my_controller_mod.py").write_text(
        "import numpy as np\n"
        "from cspr_gym import physics\n"
        "class Hold:\n"
        "    def __init__(self, params, observation_structure):\n"
        "        self.params, self.s = params, observation_structure\n"
        "    def predict(self, observation, state=None, episode_start=None, deterministic=True):\n"
        "        p = np.asarray(observation, dtype=float)[self.s['reference_position']]\n"
        "        return physics.holding_torques(p, self.params).astype(np.float32), None\n"
    )
    monkeypatch.chdir(tmp_path)
    rows = aggregate(
        run_leaderboard(_tiny(controllers=("my_controller_mod:Hold",), references=("hold",), scenarios=("nominal",)))
    )
    assert rows[0]["failed"] == 0, rows[0]["error"]
    assert rows[0]["contour_error_max_m_mean"] < 1e-5  # holding torques from the float32 observation
