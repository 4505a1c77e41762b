"""``qp_failures`` of the MPCs reaches cspr evaluate's JSON and the leaderboard's rows; None for others."""

from __future__ import annotations

import json
from pathlib import Path

from cspr_gym.cli import main
from cspr_gym.commands.leaderboard import aggregate, run_one
from cspr_gym.metrics import METRIC_KEYS


def test_evaluate_json_has_qp_failures(tmp_path: Path) -> None:
    assert "qp_failures" in METRIC_KEYS
    for controller, expected in (("mpc", 0), ("pid", None)):
        out = tmp_path / f"{controller}.json"
        assert main(["evaluate", "--controller", controller, "--reference", "hold", "--json", str(out)]) == 0
        assert json.loads(out.read_text())["metrics"]["qp_failures"] == expected


def test_leaderboard_row_has_qp_failures() -> None:
    result = run_one("mpc", "hold", "nominal", 0)
    assert result.error is None and result.metrics["qp_failures"] == 0
    (row,) = aggregate([result])
    assert row["qp_failures_mean"] == 0.0
