"""The reproduction of the paper's Section 4 (``cspr reproduce``): pinned numbers, files, table.

The pinned values are what ``cspr reproduce`` gives with seed 0 in the nominal scenario (the
README's table); a change to the physics, the references, the metrics or the controllers that
moves them fails here. One run of the command (all four tests, five controllers) serves every
test of the module.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cspr_gym.cli import main
from cspr_gym.commands.reproduce import COLUMNS, FIGURE_FILES, ROWS, count_intervals, run_reproduction, table_cell

# (controller, reference, metric key) → pinned value (SI units; % for overshoots).
STEP = {
    ("mpc", "rise_time_s"): 0.3699,
    ("mpc", "settling_time_s"): 0.8303,
    ("mpc", "overshoot_pct"): 2.981,
    ("mpc", "overshoot_of_final_value_pct"): 1.987,
    ("mpc-np80", "rise_time_s"): 0.3624,
    ("mpc-np80", "settling_time_s"): 0.7773,
    ("mpc-np80", "overshoot_pct"): 2.667,
    ("pid-antiwindup", "rise_time_s"): 0.3644,
    ("pid-antiwindup", "settling_time_s"): 0.9226,
    ("pid-antiwindup", "overshoot_pct"): 3.677,
    ("pid", "overshoot_pct"): 74.65,
    ("pid", "settling_time_s"): 2.543,
}
PATHS = {
    ("mpc", "circle", "contour_error_max_m"): 1.844e-3,
    ("mpc", "circle", "contour_error_rms_m"): 0.6983e-3,
    ("mpc", "lemniscate", "contour_error_max_m"): 3.904e-3,
    ("mpc", "lemniscate", "contour_error_rms_m"): 1.175e-3,
    ("mpc", "line", "contour_error_line_max_m"): 7.212e-5,
    ("mpc", "line", "contour_error_line_rms_m"): 3.874e-5,
    ("mpc", "line", "contour_error_max_m"): 0.678e-3,
    ("mpc-np80", "circle", "contour_error_max_m"): 1.476e-3,
    ("mpc-np80", "circle", "contour_error_rms_m"): 0.5453e-3,
    ("mpc-np80", "lemniscate", "contour_error_max_m"): 2.448e-3,
    ("mpc-np80", "lemniscate", "contour_error_rms_m"): 0.7633e-3,
    ("mpc-np80", "line", "contour_error_line_max_m"): 9.419e-5,
    ("mpc-np80", "line", "contour_error_line_rms_m"): 5.145e-5,
    ("mpc-preview", "circle", "contour_error_max_m"): 1.919e-3,
    ("mpc-preview", "circle", "tracking_error_max_m"): 4.394e-3,
    ("mpc-preview", "lemniscate", "contour_error_max_m"): 4.142e-3,
    ("pid-antiwindup", "circle", "contour_error_max_m"): 2.086e-5,
    ("pid-antiwindup", "lemniscate", "contour_error_max_m"): 2.906e-5,
    ("pid-antiwindup-no-ff", "circle", "contour_error_max_m"): 3.742e-3,
    ("pid-antiwindup-no-ff", "lemniscate", "contour_error_max_m"): 12.76e-3,
}


@pytest.fixture(scope="module")
def reproduction(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    out = tmp_path_factory.mktemp("reproduction")
    assert main(["reproduce", "--out", str(out)]) == 0
    return out, json.loads((out / "reproduction.json").read_text())


def result(record: dict[str, Any], controller: str, reference: str) -> dict[str, Any]:
    return record["results"][controller][reference]  # type: ignore[no-any-return]


@pytest.mark.slow
def test_files_table_and_figures(reproduction: tuple[Path, dict[str, Any]]) -> None:
    out, record = reproduction
    assert record["scenario"] == "nominal" and record["seed"] == 0
    assert record["command"] == f"cspr reproduce --out {out}"
    assert set(record["results"]) == {c.key for c in COLUMNS}
    for runs in record["results"].values():
        assert set(runs) == {"step", "circle", "lemniscate", "line"}
        assert all(m["terminated"] == 0 and m["time_slack_s"] == 0.0 for m in runs.values())
    assert record["paper"]["step"]["rise_time_s"] == pytest.approx(0.35)
    assert record["paper"]["circle"]["contour_error_max_m"] == pytest.approx(5.3e-3)
    table = (out / "reproduction.md").read_text()
    assert table.count("\n| ") == len(ROWS) + 1  # header and one line per row
    assert "| step | rise time 10–90 % (s) | 0.35 | 0.37 (+6 %) |" in table
    for name in FIGURE_FILES.values():
        png = (out / "figures" / name).read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and 20_000 < len(png) < 400_000


@pytest.mark.slow
@pytest.mark.parametrize(("controller", "key"), sorted(STEP))
def test_step_numbers_pinned(reproduction: tuple[Path, dict[str, Any]], controller: str, key: str) -> None:
    value = result(reproduction[1], controller, "step")[key]
    assert value == pytest.approx(STEP[controller, key], rel=0.05)


@pytest.mark.slow
@pytest.mark.parametrize(("controller", "reference", "key"), sorted(PATHS))
def test_path_numbers_pinned(
    reproduction: tuple[Path, dict[str, Any]], controller: str, reference: str, key: str
) -> None:
    value = result(reproduction[1], controller, reference)[key]
    assert value == pytest.approx(PATHS[controller, reference, key], rel=0.10)


@pytest.mark.slow
def test_what_the_discussion_relies_on(reproduction: tuple[Path, dict[str, Any]]) -> None:
    record = reproduction[1]
    mpc_step = result(record, "mpc", "step")
    # The commanded tensions sit at T_min once, ~0.43 s; the plant's stay above it (drum inertia, Eq. 15).
    assert mpc_step["commanded_time_at_lower_bound_s"] == pytest.approx(0.43, abs=0.02)
    assert mpc_step["commanded_lower_bound_intervals"] == 1
    assert mpc_step["time_at_lower_bound_s"] == 0.0 and 5.01 < mpc_step["tension_min_n"] < 5.1
    # The two overshoot readings: of the 1 m step, and of the final value |z| = 1.5 m.
    assert mpc_step["overshoot_pct"] == pytest.approx(1.5 * mpc_step["overshoot_of_final_value_pct"])
    # Plain saturation winds up: an overshoot > 10x the anti-windup variant's, a second saturation.
    pid, aw = result(record, "pid", "step"), result(record, "pid-antiwindup", "step")
    assert pid["overshoot_pct"] > 10.0 * aw["overshoot_pct"] and pid["commanded_lower_bound_intervals"] == 2
    # Our lemniscate needs no tension near T_min: the commanded ones never reach it (the paper: twice).
    lem = result(record, "mpc", "lemniscate")
    assert lem["commanded_lower_bound_intervals"] == 0 and lem["reference_tension_min_n"] > 7.0
    # The line's paper numbers are distances to the infinite line; the segment adds the end-point overshoot.
    line = result(record, "mpc", "line")
    assert line["contour_error_max_m"] > 5.0 * line["contour_error_line_max_m"]
    for reference in ("circle", "lemniscate"):
        mpc, ff, no_ff = (result(record, c, reference) for c in ("mpc", "pid-antiwindup", "pid-antiwindup-no-ff"))
        # The reference-acceleration feed-forward does the work on the ideal plant ...
        assert ff["contour_error_rms_m"] < mpc["contour_error_rms_m"] / 50.0
        # ... without it the PID is no better than the MPC, which lags the reference by > 10 cm.
        assert no_ff["contour_error_rms_m"] > mpc["contour_error_rms_m"]
        assert mpc["tracking_error_max_m"] > 0.1 > no_ff["tracking_error_max_m"]
        # A preview of the reference (instead of Eq. 14) removes the lag, not the contour error.
        preview = result(record, "mpc-preview", reference)
        assert preview["tracking_error_max_m"] < mpc["tracking_error_max_m"] / 15.0
        assert preview["contour_error_rms_m"] == pytest.approx(mpc["contour_error_rms_m"], rel=0.1)
        # Plain and anti-windup PID coincide where nothing saturates.
        assert result(record, "pid", reference)["contour_error_max_m"] == ff["contour_error_max_m"]


def test_count_intervals() -> None:
    assert count_intervals(np.array([], dtype=bool)) == 0
    assert count_intervals(np.array([True, True, False, True, False, False, True])) == 3
    assert count_intervals(np.zeros(5, dtype=bool)) == 0


def test_table_cell_compares_with_the_paper_in_percent() -> None:
    rise = next(r for r in ROWS if r.key == "rise_time_s")
    assert table_cell(rise, 0.385, compare=True) == "0.385 (+10 %)"
    assert table_cell(rise, 0.385, compare=False) == "0.385"
    assert table_cell(rise, None, compare=True) == "—"
    text_row = next(r for r in ROWS if r.key == "overshoot_pct")
    assert table_cell(text_row, 2.5, compare=True) == "2.5"  # the paper gives no number to compare


def test_bad_references_are_rejected() -> None:
    with pytest.raises(ValueError, match="references must be a non-empty subset"):
        run_reproduction(references=["hold"])
    with pytest.raises(ValueError, match="references must be a non-empty subset"):
        run_reproduction(references=[])
    with pytest.raises(SystemExit) as exc:
        main(["reproduce", "--references", "spiral"])
    assert exc.value.code == 2
