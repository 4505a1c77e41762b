import json
import math
import os
import re
import signal

import numpy as np
import pytest

from cspr_gym import references as R
from cspr_gym.cli import main
from cspr_gym.commands import leaderboard as L
from cspr_gym.commands.leaderboard import LeaderboardConfig, aggregate, rank, rank_overall, run_leaderboard
from cspr_gym.metrics import METRIC_KEYS


class ExplodingController:
    """A user controller that raises mid-episode: its rows must report the failure."""

    error: type[BaseException] = RuntimeError

    def __init__(self, params, observation_structure) -> None:
        self.calls = 0

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        self.calls += 1
        if self.calls > 5:
            raise self.error("boom")
        return np.zeros(3, dtype=np.float32), None


class ExitingController(ExplodingController):
    error = SystemExit


class InterruptingController(ExplodingController):
    error = KeyboardInterrupt


class CtrlC(ExplodingController):
    """Sends SIGINT to its own process, as a user's Ctrl-C would."""

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        os.kill(os.getpid(), signal.SIGINT)
        return np.zeros(3, dtype=np.float32), None


def _tiny(**changes):
    base = {
        "controllers": ("pid-antiwindup", "feedforward"),
        "families": (),
        "references": ("hold", "random-7001"),
        "scenarios": ("nominal", "realistic"),
        "seeds": (0, 1),
        "jobs": 2,
    }
    return LeaderboardConfig(**{**base, **changes})


def _rows(config):
    return aggregate(run_leaderboard(config).results)


def _comparable(rows):
    skip = ("compute_time_mean_us", "compute_time_p99_us")
    return [{k: v for k, v in r.items() if not k.startswith(skip)} for r in rows]


@pytest.mark.slow
def test_every_row_present_finite_and_reproducible() -> None:
    rows = _rows(_tiny())
    assert len(rows) == 2 * 2 * 2
    keys = {(r["controller"], r["reference"], r["scenario"]) for r in rows}
    assert len(keys) == 8
    for r in rows:
        assert r["failed"] == 0, r["error"]
        assert r["episodes"] == (2 if r["scenario"] == "realistic" else 1)  # nominal: the seed changes nothing
        assert r["family"] == ("held-out" if r["reference"] == "random-7001" else "user")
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
    again = _rows(_tiny(backend="threading"))
    assert _comparable(again) == _comparable(rows)


@pytest.mark.parametrize("controller", ["ExplodingController", "ExitingController", "InterruptingController"])
def test_a_faulty_controller_is_one_failed_row_whatever_it_raises(controller: str) -> None:
    config = _tiny(controllers=("feedforward", f"tests.test_leaderboard:{controller}"), scenarios=("nominal",))
    rows = _rows(config)
    bad = [r for r in rows if r["controller"].endswith(controller)]
    good = [r for r in rows if r["controller"] == "feedforward"]
    assert bad and all(r["failed"] == r["episodes"] for r in bad)
    assert all("boom" in r["error"] and r["contour_error_rms_m_mean"] is None for r in bad)
    assert good and all(r["failed"] == 0 for r in good)


def test_ctrl_c_writes_what_finished_marked_partial(tmp_path, capsys) -> None:
    argv = ["leaderboard", "--families", "--reference", "hold", "--only", "feedforward", "tests.test_leaderboard:CtrlC",
            "--backend", "sequential", "--seeds", "0", "--out", str(tmp_path), "--quiet"]  # fmt: skip
    assert main(argv) == 130
    assert "interrupted: wrote the 2 of 4 episodes that finished, marked partial" in capsys.readouterr().err
    data = json.loads((tmp_path / "leaderboard.json").read_text())
    assert data["provenance"]["partial"] is True
    assert {r["controller"] for r in data["rows"]} == {"feedforward"}
    assert "**Partial run**" in (tmp_path / "leaderboard.md").read_text()
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no staging folder left


@pytest.mark.slow
def test_cli_writes_files(tmp_path) -> None:
    code = main(
        [
            "leaderboard", "--quick", "--only", "feedforward", "--controller", "pid-antiwindup",
            "--families", "paper", "held-out", "--jobs", "2", "--out", str(tmp_path),
        ]
    )  # fmt: skip
    assert code == 0
    for name in ("leaderboard.md", "leaderboard.csv", "leaderboard.json", "contour_error.png", "workspace.png"):
        assert (tmp_path / name).stat().st_size > 0
    data = json.loads((tmp_path / "leaderboard.json").read_text())
    prov = data["provenance"]
    assert {"commit", "packages", "machine", "config", "paths", "load_average_before", "load_average_after"} <= set(
        prov
    )
    assert [p["name"] for p in prov["paths"]] == ["step", "circle", "random-7001"]
    assert set(prov["paths"][1]["needs"]) == {"nominal robot", "realistic robot"}
    assert len(data["rows"]) == 2 * 3 * 2
    assert {r["family"] for r in data["rows"]} == {"paper", "held-out"}
    assert (tmp_path / "contour_error.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # --render writes the same tables again from the JSON, running nothing
    again = tmp_path / "again"
    assert main(["leaderboard", "--render", str(tmp_path / "leaderboard.json"), "--out", str(again)]) == 0
    assert (again / "leaderboard.md").read_text() == (tmp_path / "leaderboard.md").read_text()
    assert (again / "workspace.png").stat().st_size > 0


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--only", "nope"], "unknown controller 'nope'"),
        (["--only", "nomod.x:Y"], "cannot load controller"),
        (["--jobs", "0"], "jobs must be"),
        (["--families", "moon"], "unknown path family 'moon'"),
        (["--reference", "nomod:helix"], "cannot load path 'nomod:helix'"),
        (["--reference", "absent.csv"], "path 'absent.csv': no such file"),
        (["--reference", "circle", "--families", "paper"], "two paths are called 'circle'"),
    ],
)
def test_bad_arguments(argv, message, capsys, tmp_path) -> None:
    assert main(["leaderboard", "--quick", "--out", str(tmp_path), *argv]) == 2
    assert message in capsys.readouterr().err


def test_negative_seeds_are_refused(capsys) -> None:
    with pytest.raises(SystemExit):
        main(["leaderboard", "--quick", "--seeds", "-1"])
    assert "expected a non-negative integer seed, got -1" in capsys.readouterr().err
    with pytest.raises(ValueError, match="seeds must be non-negative integers"):
        LeaderboardConfig(seeds=(-1,))


def test_a_bad_output_folder_fails_before_any_episode(tmp_path, capsys) -> None:
    (tmp_path / "file").write_text("x")
    assert main(["leaderboard", "--quick", "--out", str(tmp_path / "file")]) == 2
    assert "exists and is not a folder" in capsys.readouterr().err


def test_unknown_scenario_or_reference() -> None:
    with pytest.raises(ValueError, match="unknown scenario"):
        LeaderboardConfig(scenarios=("moon",))
    with pytest.raises(ValueError, match="unknown reference"):
        run_leaderboard(_tiny(references=("nonsense",)))


def test_workers_are_capped_at_tasks_and_usable_cpus() -> None:
    cpus = L.usable_cpus()
    assert L.worker_count(10000, 8, "loky") == min(8, cpus)
    assert L.worker_count(-1, 3, "loky") == min(3, cpus)
    assert L.worker_count(10000, 10**6, "loky") == cpus
    assert L.worker_count(64, 10**6, "dask") == 64  # a cluster's workers are its own
    assert L.worker_count(5, 2, "dask") == 2
    assert L.worker_count(-1, 8, "ray") == -1


# --- user paths in worker processes ------------------------------------------------------------

MYPATHS = (
    "from cspr_gym.references import HelixCurve, TimedPath\n"
    "def helix():\n"
    "    return TimedPath(HelixCurve((0.0, 0.2), 0.2, -0.6, -0.8, 1.0), 1.5, 0.3, 0.3, name='my-helix')\n"
)


def _square() -> R.Reference:
    return R.WaypointPath([(0.0, 0.0, -0.6), (0.2, 0.0, -0.6)], 0.5, 0.2, name="runtime-square")


@pytest.mark.parametrize("backend", ["loky", "threading"])
def test_user_paths_run_in_worker_processes(tmp_path, monkeypatch, backend: str) -> None:
    """A module in the caller's folder, a Reference object, and a name added to REFERENCES at run
    time: each reaches the workers (rebuilt there or unpickled) and is a `user` row."""
    (tmp_path / "mypaths_lb.py").write_text(MYPATHS)
    (tmp_path / "wp.yaml").write_text("waypoints: [[0, 0, -0.6], [0, 0.1, -0.7]]\nmove_time: 0.5\ndwell: 0.2\n")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setitem(R.REFERENCES, "runtime-square", lambda ws: _square())
    obj = R.WaypointPath([(0.0, 0.0, -0.7), (0.1, 0.1, -0.7)], 0.5, 0.2, name="an-object")
    config = _tiny(
        controllers=("feedforward",),
        references=("mypaths_lb:helix", "wp.yaml", "runtime-square", obj),
        scenarios=("nominal",),
        backend=backend,
    )
    run = run_leaderboard(config)
    rows = aggregate(run.results)
    assert [r["reference"] for r in rows] == ["my-helix", "wp", "runtime-square", "an-object"]
    for r in rows:
        assert r["failed"] == 0 and r["family"] == "user", r["error"]
        assert r["finished"] == 1 and r["contour_error_max_m_mean"] < 2e-3
    info = L.provenance(config, run, 1.0, None, "test")
    text = json.dumps(info)  # JSON-safe, with the object described
    assert "WaypointPath(name='an-object')" in text
    assert [p["source"] for p in info["paths"]][:2] == ["mypaths_lb:helix", "wp.yaml"]
    md = L.markdown(rows, info)
    assert "### user, nominal: my-helix, wp, runtime-square, an-object" in md


def test_a_path_that_cannot_be_pickled_is_a_clear_error() -> None:
    class Local(R.Hold):
        def __reduce__(self):
            raise TypeError("no pickling here")

    with pytest.raises(ValueError, match="path 'local' cannot be sent to the workers"):
        L.plan_paths(_tiny(references=(Local(name="local"),)))


# --- ranking rules -------------------------------------------------------------------------------


def _result(controller, reference, family, rms, terminated=0, error=None, seed=0, scenario="nominal"):
    metrics = dict.fromkeys(METRIC_KEYS, 0.0)
    metrics.update(contour_error_rms_m=rms, terminated=terminated, commanded_time_at_lower_bound_s=None)
    return L.EpisodeResult(controller, reference, family, scenario, seed, {} if error else metrics, error)


def _synthetic():
    return aggregate(
        [
            _result("a", "p1", "f", 2e-3),
            _result("a", "p2", "f", 1e-3),
            _result("b", "p1", "f", 1e-3),
            _result("b", "p2", "f", 4e-3),
            _result("c", "p1", "f", 1.5e-3),  # finishes p1 ...
            _result("c", "p2", "f", 0.5, terminated=1),  # ... but ends early on p2
            _result("d", "p1", "f", None, error="RuntimeError: boom"),
            _result("d", "p2", "f", 1e-3),
            _result("a", "q", "g", 1e-3),
            _result("b", "q", "g", 3e-3),
            _result("c", "q", "g", 1e-3),
            _result("d", "q", "g", 1e-3),
        ]
    )


def test_ranking_early_end_and_failure_rank_below_every_finisher() -> None:
    standings = rank(_synthetic(), "nominal", ["f"])
    # c and d finished one path of two: below a and b, then ordered by their ratio on it
    assert [s.controller for s in standings] == ["a", "b", "d", "c"]
    a, b, d, c = standings
    # score: geometric mean of the ratio to the best finisher on each path (p1: b, p2: a)
    assert a.score == pytest.approx(math.sqrt(2.0 * 1.0)) and b.score == pytest.approx(math.sqrt(1.0 * 4.0))
    assert a.contour_rms_m == pytest.approx(1.5e-3)
    assert (c.finished, c.paths_finished, c.score, c.contour_rms_m) == (False, 1, None, None)
    assert (d.finished, d.paths_finished, d.score, d.time_outside_bounds_s) == (False, 1, None, None)
    assert a.commanded_at_bounds_s is None  # not reported: never an invented 0
    assert a.time_outside_bounds_s == 0.0


def test_ratios_have_a_floor_and_the_overall_score_weighs_families_equally() -> None:
    rows = _synthetic()
    on_q = {s.controller: s.score for s in rank(rows, "nominal", ["g"])}
    assert on_q == {"a": 1.0, "c": 1.0, "d": 1.0, "b": pytest.approx(3.0)}
    overall = rank_overall(rows, "nominal")
    assert [s.controller for s in overall] == ["a", "b", "d", "c"]
    assert overall[0].score == pytest.approx(math.sqrt(math.sqrt(2.0) * 1.0))
    tiny = aggregate([_result("x", "p", "f", 1e-9), _result("y", "p", "f", 5e-6), _result("z", "p", "f", 2e-5)])
    standings = rank(tiny, "nominal")
    assert [s.score for s in standings] == pytest.approx([1.0, 1.0, 2.0])  # below 10 µm: a tie
    assert [(s.controller, s.rank) for s in standings] == [("x", 1), ("y", 1), ("z", 3)]  # a tie shares its rank
    # the same ratios on two paths of two families: tied overall too, the third keeps its position
    twice = aggregate(
        [
            _result(c, p, f, rms)
            for c, rms in (("y", 2e-3), ("x", 2e-3), ("z", 1e-3))
            for p, f in (("p", "f"), ("q", "g"))
        ]
    )
    assert [(s.controller, s.rank) for s in rank_overall(twice, "nominal")] == [("z", 1), ("x", 2), ("y", 2)]


def test_a_controller_that_stops_short_of_the_path_does_not_win_on_contour_error() -> None:
    """The score takes the larger of contour and coverage RMS: a mass parked on the path has no
    contour error, but the path's points it never reached give it a coverage error."""
    follows = _result("follows", "p", "f", 2e-3)
    follows.metrics["path_coverage_rms_m"] = 2e-3
    parked = _result("parked", "p", "f", 1e-4)
    parked.metrics["path_coverage_rms_m"] = 0.2
    standings = rank(aggregate([follows, parked]), "nominal", ["f"])
    assert [s.controller for s in standings] == ["follows", "parked"]
    assert standings[1].score == pytest.approx(100.0) and standings[1].coverage_rms_m == pytest.approx(0.2)
    with pytest.raises(ValueError, match="path_coverage_rms_m_mean"):
        L.path_error({"controller": "x", "reference": "p", "contour_error_rms_m_mean": 1e-3})


def test_markdown_shows_a_dash_for_failed_and_early_ended_rows() -> None:
    rows = _synthetic()
    paths = [{"name": n, "family": f, "step": False, "duration_s": 1.0, "source": "x", "needs": {}}
             for n, f in (("p1", "f"), ("p2", "f"), ("q", "g"))]  # fmt: skip
    info = {"config": {"scenarios": ["nominal"], "seeds": [0]}, "paths": paths, "command": "t", "commit": "x",
            "uncommitted_changes": False, "machine": {"usable_cpus": 2, "processor": "p", "python": "3"},
            "elapsed_s": 1.0, "load_average_before": None, "load_average_after": None, "partial": False}  # fmt: skip
    md = L.markdown(rows, info)
    assert "| 4 | c | – (1.5 on 1) | – | – | – | 1/2 | – | – | – | – | – | – |" in md
    assert "| f | p2 | c | – | – | – |" in md  # the early-ended row: no number for it
    assert "| f | p1 | d | – | – | – |" in md and "1 / 0: RuntimeError: boom" in md


# --- the quick leaderboard as CI runs it ------------------------------------------------------


@pytest.mark.slow
def test_quick_leaderboard_every_family_every_controller_and_a_user_path(tmp_path, monkeypatch) -> None:
    """`cspr leaderboard --quick --reference mypaths:helix --jobs 2` in a user's folder: every default
    controller on one path of every family and the user's, nominal and realistic; every row
    present with its family, and the bounds path makes the PID and the MPC command a bound."""
    (tmp_path / "mypaths.py").write_text(MYPATHS)
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "out"
    assert main(["leaderboard", "--quick", "--reference", "mypaths:helix", "--jobs", "2", "--out", str(out)]) == 0
    rows = json.loads((out / "leaderboard.json").read_text())["rows"]
    expected = {
        (c, r, s)
        for c in L.DEFAULT_CONTROLLERS
        for r in (*(p for f in R.FAMILIES.values() for p in f.quick), "my-helix")
        for s in L.DEFAULT_SCENARIOS
    }
    assert {(r["controller"], r["reference"], r["scenario"]) for r in rows} == expected
    assert {r["family"] for r in rows} == {*R.FAMILIES, "user"}
    for r in rows:
        assert r["failed"] == 0, (r["controller"], r["reference"], r["error"])
    for r in rows:
        if r["family"] == "bounds" and r["controller"] in ("pid", "mpc"):
            assert r["commanded_time_at_bounds_s_mean"] > 0.0, (r["controller"], r["scenario"])
        if r["controller"] == "mpc" and r["family"] in ("paper", "held-out", "shapes") and r["reference"] != "step":
            assert r["time_outside_bounds_s_mean"] == 0.0 and r["time_slack_s_mean"] == 0.0
    for name in ("bound_handling.png", "speed_sweep.png", "compute_time.png", "workspace.png"):
        assert (out / name).stat().st_size > 10_000


def test_progress_bar_only_on_a_terminal_and_not_when_quiet(monkeypatch) -> None:
    pytest.importorskip("tqdm")
    assert L._progress_bar(10, enabled=False) is None
    monkeypatch.setattr("sys.stderr.isatty", lambda: False, raising=False)
    assert L._progress_bar(10, enabled=True) is None
    monkeypatch.setattr("sys.stderr.isatty", lambda: True, raising=False)
    bar = L._progress_bar(10, enabled=True)
    assert bar is not None and bar.total == 10
    bar.close()


class CrashingController(ExplodingController):
    """Kills its worker process, as a segfault or the out-of-memory killer would."""

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        os._exit(17)


@pytest.mark.slow
def test_a_worker_that_dies_is_a_failed_row_not_a_lost_run() -> None:
    config = _tiny(
        controllers=("feedforward", "tests.test_leaderboard:CrashingController"),
        references=("hold",),
        scenarios=("nominal",),
        backend="loky",
    )
    rows = {r["controller"]: r for r in _rows(config)}
    assert rows["feedforward"]["failed"] == 0 and rows["feedforward"]["finished"] == 1
    crashed = rows["tests.test_leaderboard:CrashingController"]
    assert crashed["failed"] == 1 and "the worker process running this episode died" in crashed["error"]


def test_the_docs_page_shows_the_generated_tables() -> None:
    """Every table row docs/leaderboard.md and the README quote from the leaderboard is in the generated file."""
    from pathlib import Path

    docs = Path(__file__).resolve().parents[1] / "docs"
    generated = set((docs / "leaderboard" / "leaderboard.md").read_text().splitlines())
    run = json.loads((docs / "leaderboard" / "leaderboard.json").read_text())["provenance"]["config"]
    quoted = [ln for ln in (docs / "leaderboard.md").read_text().splitlines() if re.match(r"^\| \d+ \| ", ln)]
    assert len(quoted) >= 4 * len(run["controllers"])
    assert [ln for ln in quoted if ln not in generated] == []
    readme = [ln for ln in (docs.parent / "README.md").read_text().splitlines() if re.match(r"^\| \d+ \| ", ln)]
    assert len(readme) >= len(run["controllers"]), "the README quotes the realistic standings"
    assert [ln for ln in readme if ln not in generated] == []
