"""``cspr leaderboard``: every controller on every path of every scenario, over fixed seeds.

Which controller tracks this robot best, within its tension bounds, and at what cost?

    cspr leaderboard                 # full: 3 seeds, paper paths + held-out paths, nominal and realistic
    cspr leaderboard --quick         # 1 seed, the paper's four paths, nominal and realistic
    cspr leaderboard --controller mypkg.mymodule:MyController   # add your own controller

Writes ``DIR/leaderboard.md``, ``.csv``, ``.json`` (one row per controller × reference × scenario,
every metric of ``cspr evaluate`` as mean and standard deviation over the seeds) and PNG plots.
Episodes run in parallel with joblib; ``--backend`` picks joblib's backend, so the same code runs
on a Ray or Dask cluster (see docs/leaderboard.md). A controller that raises is reported as failed in its
rows; the rest of the table is still produced.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import platform
import sys
import time
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import joblib
import numpy as np

from cspr_gym.baselines.registry import evaluate
from cspr_gym.commands._output import seed_argument
from cspr_gym.commands.provenance import git_commit, package_versions
from cspr_gym.metrics import METRIC_KEYS
from cspr_gym.references import PAPER_REFERENCES
from cspr_gym.scenarios import SCENARIOS, scenario_env_kwargs

#: The controllers of the table, in display order.
DEFAULT_CONTROLLERS = ("mpc", "mpc-preview", "pid", "pid-antiwindup", "rl", "feedforward")
#: Conditions every path runs in.
DEFAULT_SCENARIOS = ("nominal", "realistic")
#: Held-out paths: seeded random feasible paths no controller was tuned or trained on. Training
#: draws its paths' seeds from [0, 2³¹) at random and the MPC preview was tuned on seeds 100-101;
#: these seeds are fixed here and used nowhere else.
HELD_OUT_REFERENCES = tuple(f"random-{s}" for s in (7001, 7002, 7003, 7004, 7005))
#: Seeds of the episodes (env resets: disturbances, sensor noise, randomized robots).
DEFAULT_SEEDS = (0, 1, 2)
#: Metrics whose value depends on the machine's load, not on the seeds.
TIMING_KEYS = ("compute_time_mean_us", "compute_time_p99_us")


@dataclass(frozen=True)
class LeaderboardConfig:
    """What the leaderboard runs (validated)."""

    controllers: tuple[str, ...] = DEFAULT_CONTROLLERS
    references: tuple[str, ...] = PAPER_REFERENCES + HELD_OUT_REFERENCES
    scenarios: tuple[str, ...] = DEFAULT_SCENARIOS
    seeds: tuple[int, ...] = DEFAULT_SEEDS
    #: Parallel jobs for joblib (-1: all cores).
    jobs: int = -1
    #: joblib backend ("loky", "threading", "sequential", or a registered one such as "ray", "dask").
    backend: str = "loky"

    def __post_init__(self) -> None:
        if not self.controllers:
            raise ValueError("controllers must name at least one controller")
        for name in self.scenarios:
            if name not in SCENARIOS:
                raise ValueError(f"unknown scenario {name!r}; expected one of {sorted(SCENARIOS)}")
        if not self.references:
            raise ValueError("references must name at least one reference")
        if not self.seeds:
            raise ValueError("seeds must hold at least one seed")
        if self.jobs == 0:
            raise ValueError("jobs must be a positive number of workers or -1 for all cores, got 0")

    @classmethod
    def quick(cls, **changes: Any) -> LeaderboardConfig:
        """One seed, the paper's four paths, nominal and realistic."""
        return cls(**{"references": PAPER_REFERENCES, "seeds": (0,), **changes})


@dataclass
class EpisodeResult:
    """One episode's metrics, or the error that stopped it."""

    controller: str
    reference: str
    scenario: str
    seed: int
    metrics: dict[str, float | int | None] = field(default_factory=dict)
    error: str | None = None


def run_one(controller: str, reference: str, scenario: str, seed: int, import_path: str = "") -> EpisodeResult:
    """One episode; any exception of the controller (or its construction) becomes ``error``.

    ``import_path``: a folder to import a user's ``package.module:ClassName`` from (the caller's
    current folder: a worker process may have started elsewhere).
    """
    if import_path and import_path not in sys.path:
        sys.path.append(import_path)
    result = EpisodeResult(controller, reference, scenario, seed)
    try:
        _, metrics = evaluate(controller, reference, seed=seed, **scenario_env_kwargs(scenario))
        result.metrics = metrics
    except Exception as exc:
        last = traceback.extract_tb(exc.__traceback__)[-1]
        result.error = f"{type(exc).__name__}: {exc} ({Path(last.filename).name}:{last.lineno})"
    return result


def _check_controllers(names: tuple[str, ...]) -> None:
    """Unknown controller names are an error before anything runs."""
    from cspr_gym.baselines.registry import check_controller

    for name in names:
        check_controller(name)  # also imports a user's class: a bad module or class name fails here


def run_leaderboard(config: LeaderboardConfig) -> list[EpisodeResult]:
    """Every controller × reference × scenario × seed, in parallel; results in a fixed order."""
    from cspr_gym.references import make_reference

    _check_controllers(config.controllers)
    for ref in config.references:
        make_reference(ref)  # a bad name or an infeasible path fails here, before any episode
    # A scenario the seed cannot change (no noise, disturbance or randomization: `nominal`) runs
    # once per path, with the first seed: the other seeds would repeat it exactly.
    seeds = {s: config.seeds if SCENARIOS[s].stochastic else config.seeds[:1] for s in config.scenarios}
    tasks = [
        (c, r, s, seed)
        for c in config.controllers
        for s in config.scenarios
        for r in config.references
        for seed in seeds[s]
    ]
    with joblib.parallel_config(backend=config.backend, n_jobs=config.jobs):
        here = os.getcwd()
        results = joblib.Parallel()(joblib.delayed(run_one)(*task, import_path=here) for task in tasks)
    return list(results)


def aggregate(results: list[EpisodeResult]) -> list[dict[str, Any]]:
    """One row per controller × reference × scenario: mean and spread (std) of every metric."""
    groups: dict[tuple[str, str, str], list[EpisodeResult]] = {}
    for res in results:
        groups.setdefault((res.controller, res.reference, res.scenario), []).append(res)
    rows = []
    for (controller, reference, scenario), runs in groups.items():
        ok = [r for r in runs if r.error is None]
        row: dict[str, Any] = {
            "controller": controller,
            "reference": reference,
            "scenario": scenario,
            "seeds": [r.seed for r in runs],
            "episodes": len(runs),
            "failed": len(runs) - len(ok),
            "error": next((r.error for r in runs if r.error is not None), None),
        }
        for key in METRIC_KEYS:
            values = [r.metrics[key] for r in ok if r.metrics.get(key) is not None]
            arr = np.asarray(values, dtype=float)
            row[f"{key}_mean"] = float(arr.mean()) if arr.size else None
            row[f"{key}_std"] = float(arr.std()) if arr.size else None
        rows.append(row)
    return rows


def provenance(config: LeaderboardConfig, elapsed_s: float) -> dict[str, Any]:
    """Seeds, package versions, commit and machine of a run."""
    commit = git_commit()
    return {
        "config": asdict(config),
        "commit": commit.removesuffix("-dirty"),
        "uncommitted_changes": commit.endswith("-dirty"),
        "packages": package_versions(),
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(),
            "python": platform.python_version(),
            "cpus": os.cpu_count(),
        },
        "elapsed_s": round(elapsed_s, 2),
        "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
    }


# --- output -----------------------------------------------------------------------------


def _fmt(value: float | None, factor: float = 1.0, digits: int = 3) -> str:
    if value is None or not math.isfinite(value):
        return "–"
    return f"{value * factor:.{digits}g}"


def markdown(rows: list[dict[str, Any]], info: dict[str, Any]) -> str:
    """The leaderboard as Markdown: one table per scenario, and a summary ranking."""
    cfg = info["config"]
    lines = [
        "# cspr-gym leaderboard",
        "",
        f"Seeds {cfg['seeds']}; commit `{(info['commit'] or 'unknown')[:10]}`"
        f"{' (with uncommitted changes)' if info['uncommitted_changes'] else ''}; "
        f"{info['machine']['cpus']} CPUs, {info['machine']['processor']}, Python {info['machine']['python']}; "
        f"{info['elapsed_s']} s. Mean over seeds (± std where it is not 0); a scenario the seed cannot "
        "change (`nominal`) runs once per path.",
        "",
    ]
    controllers = list(dict.fromkeys(r["controller"] for r in rows))
    paths = [ref for ref in cfg["references"] if ref != "step"]
    for scenario in cfg["scenarios"]:
        lines += [
            f"## Ranking, {scenario}: mean contour-error RMS over the {len(paths)} paths (mm)",
            "",
            "Paths only (the step is ranked by its own response below). A controller with a failed or "
            "early-ended path episode ranks last.",
            "",
        ]
        ranking = []
        for c in controllers:
            sub = [r for r in rows if r["controller"] == c and r["scenario"] == scenario and r["reference"] in paths]
            vals = [r["contour_error_rms_m_mean"] for r in sub if r["contour_error_rms_m_mean"] is not None]
            tracking = [r["tracking_error_rms_m_mean"] for r in sub if r["tracking_error_rms_m_mean"] is not None]
            failed = sum(r["failed"] for r in sub)
            early = sum(r["terminated_mean"] or 0.0 for r in sub)
            outside = sum(r["time_outside_bounds_s_mean"] or 0.0 for r in sub)
            slack = sum(r["time_slack_s_mean"] or 0.0 for r in sub)
            p99 = max((r["compute_time_p99_us_mean"] or 0.0 for r in sub), default=0.0)
            score = float(np.mean(vals)) if vals else math.inf
            track = float(np.mean(tracking)) if tracking else math.inf
            groups = []
            for names in (set(PAPER_REFERENCES), set(HELD_OUT_REFERENCES)):
                part = [r["contour_error_rms_m_mean"] for r in sub if r["reference"] in names]
                groups.append(float(np.mean(part)) if part and None not in part else None)
            ranking.append((failed + early > 0, score, c, *groups, track, outside, slack, p99, failed, early))
        ranking.sort(key=lambda item: (item[0], item[1], item[2]))
        lines += [
            "| rank | controller | contour RMS (mm) | paper's paths | held-out paths | tracking RMS (mm) "
            "| time outside bounds (s) | time slack (s) | worst p99 step (µs) | failed | ended early |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for i, (_, score, c, paper, held, track, outside, slack, p99, failed, early) in enumerate(ranking, 1):
            lines.append(
                f"| {i} | {c} | {_fmt(score, 1e3)} | {_fmt(paper, 1e3)} | {_fmt(held, 1e3)} | {_fmt(track, 1e3)} "
                f"| {_fmt(outside)} | {_fmt(slack)} | {_fmt(p99, 1, 4)} | {failed} | {_fmt(early)} |"
            )
        lines += [""]
    if "step" in cfg["references"]:
        lines += [
            "## Step response (paper's Test 1: rise 0.35 s, settling 0.81 s, overshoot 1.95 %)",
            "",
            "| scenario | controller | rise 10–90 % (s) | settling 2 % (s) | overshoot (% of step) "
            "| commanded at T_min (s) | plant outside bounds (s) | ended early |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for scenario in cfg["scenarios"]:
            for r in rows:
                if r["reference"] == "step" and r["scenario"] == scenario:
                    lines.append(
                        f"| {scenario} | {r['controller']} | {_fmt(r['rise_time_s_mean'])} "
                        f"| {_fmt(r['settling_time_s_mean'])} | {_fmt(r['overshoot_pct_mean'])} "
                        f"| {_fmt(r['commanded_time_at_lower_bound_s_mean'])} "
                        f"| {_fmt(r['time_outside_bounds_s_mean'])} | {_fmt(r['terminated_mean'])} |"
                    )
        lines += [""]
    for scenario in cfg["scenarios"]:
        lines += [
            f"## {scenario}",
            "",
            "| reference | controller | contour max (mm) | contour RMS (mm) | tracking RMS (mm) "
            "| T min / max (N) | at T_min (s) | outside bounds (s) | slack (s) | max torque (N·m) "
            "| step mean / p99 (µs) | failed |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for ref in cfg["references"]:
            for r in rows:
                if r["reference"] != ref or r["scenario"] != scenario:
                    continue
                rms = _fmt(r["contour_error_rms_m_mean"], 1e3)
                if r["contour_error_rms_m_std"]:
                    rms += f" ± {_fmt(r['contour_error_rms_m_std'], 1e3, 2)}"
                failed = str(r["failed"]) if not r["failed"] else f"{r['failed']}: {r['error']}"
                lines.append(
                    f"| {ref} | {r['controller']} | {_fmt(r['contour_error_max_m_mean'], 1e3)} | {rms} "
                    f"| {_fmt(r['tracking_error_rms_m_mean'], 1e3)} "
                    f"| {_fmt(r['tension_min_n_mean'])} / {_fmt(r['tension_max_n_mean'])} "
                    f"| {_fmt(r['time_at_lower_bound_s_mean'])} | {_fmt(r['time_outside_bounds_s_mean'])} "
                    f"| {_fmt(r['time_slack_s_mean'])} | {_fmt(r['torque_max_nm_mean'])} "
                    f"| {_fmt(r['compute_time_mean_us_mean'], 1, 4)} / {_fmt(r['compute_time_p99_us_mean'], 1, 4)} "
                    f"| {failed} |"
                )
        lines += [""]
    lines += [
        "The step's contour error is the distance to the segment from start to target; see the step's "
        "rise/settling/overshoot in leaderboard.csv. Compute times depend on the machine's load.",
        "",
    ]
    return "\n".join(lines)


def write_csv(rows: list[dict[str, Any]], path: Path) -> None:
    """All rows, all metrics (mean and std), one line each."""
    fields = [k for k in rows[0] if k != "seeds"] + ["seeds"]
    with path.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=fields)
        writer.writeheader()
        for row in rows:
            writer.writerow({**row, "seeds": " ".join(map(str, row["seeds"]))})


def plot(rows: list[dict[str, Any]], scenarios: list[str], out: Path) -> list[Path]:
    """PNG plots: contour error per path and controller, time at the tension bounds, compute time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    controllers = list(dict.fromkeys(r["controller"] for r in rows))
    references = list(dict.fromkeys(r["reference"] for r in rows))
    written = []

    def grouped(metric: str, factor: float, ylabel: str, name: str, log: bool) -> None:
        fig, axes = plt.subplots(len(scenarios), 1, figsize=(11, 3.2 * len(scenarios)), squeeze=False)
        width = 0.8 / len(controllers)
        for ax, scenario in zip(axes[:, 0], scenarios, strict=True):
            ax_vals: list[float] = []
            for j, c in enumerate(controllers):
                vals = []
                for ref in references:
                    row = next(
                        (
                            r
                            for r in rows
                            if r["controller"] == c and r["reference"] == ref and r["scenario"] == scenario
                        ),
                        None,
                    )
                    v = None if row is None else row[f"{metric}_mean"]
                    vals.append(np.nan if v is None else v * factor)
                x = np.arange(len(references)) + (j - (len(controllers) - 1) / 2) * width
                ax.bar(x, vals, width, label=c)
                ax_vals += vals
            ax.set_xticks(np.arange(len(references)), references, rotation=20, fontsize=8)
            ax.set_ylabel(ylabel)
            ax.set_title(scenario, fontsize=9)
            if log and np.any(np.isfinite(all_vals := np.asarray(ax_vals)) & (all_vals > 0)):
                ax.set_yscale("log")
            ax.grid(axis="y", alpha=0.3)
        axes[0, 0].legend(fontsize=7, ncol=len(controllers))
        fig.tight_layout()
        path = out / name
        fig.savefig(path, dpi=90)
        plt.close(fig)
        written.append(path)

    grouped("contour_error_rms_m", 1e3, "contour error RMS (mm)", "contour_error.png", log=True)
    grouped("time_at_lower_bound_s", 1.0, "time at T_min (s)", "time_at_bounds.png", log=False)
    grouped("compute_time_p99_us", 1.0, "control step p99 (µs)", "compute_time.png", log=True)
    return written


def write_outputs(rows: list[dict[str, Any]], info: dict[str, Any], out: Path) -> list[Path]:
    """leaderboard.md, .csv, .json and the plots in ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "leaderboard.md").write_text(markdown(rows, info))
    write_csv(rows, out / "leaderboard.csv")
    (out / "leaderboard.json").write_text(json.dumps({"provenance": info, "rows": rows}, indent=1) + "\n")
    files = [out / "leaderboard.md", out / "leaderboard.csv", out / "leaderboard.json"]
    return files + plot(rows, list(info["config"]["scenarios"]), out)


# --- the subcommand -----------------------------------------------------------------------


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add the ``leaderboard`` subcommand."""
    p = sub.add_parser("leaderboard", help="every controller on every path and scenario; writes tables and plots")
    p.add_argument("--quick", action="store_true", help="one seed, the paper's four paths, nominal and realistic")
    p.add_argument("--out", type=Path, default=Path("results/leaderboard"), help="output folder")
    p.add_argument("--jobs", type=int, default=-1, help="parallel episodes (-1: all cores)")
    p.add_argument(
        "--backend", default="loky", help="joblib backend: loky (default), threading, sequential, or ray/dask"
    )
    p.add_argument(
        "--controller",
        action="append",
        default=[],
        metavar="NAME",
        help="add a controller (a registered name or package.module:ClassName); repeatable",
    )
    p.add_argument(
        "--only", nargs="+", default=None, metavar="NAME", help="run only these controllers instead of the defaults"
    )
    p.add_argument(
        "--seeds", nargs="+", type=seed_argument, default=None, help="episode seeds, >= 0 (default 0 1 2; --quick: 0)"
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run the leaderboard and write its files."""
    controllers = tuple(args.only) if args.only else DEFAULT_CONTROLLERS
    controllers = controllers + tuple(c for c in args.controller if c not in controllers)
    changes: dict[str, Any] = {"controllers": controllers, "jobs": args.jobs, "backend": args.backend}
    if args.seeds:
        changes["seeds"] = tuple(args.seeds)
    config = LeaderboardConfig.quick(**changes) if args.quick else LeaderboardConfig(**changes)
    if args.backend in ("ray", "dask"):
        _register_cluster_backend(args.backend)
    print(f"leaderboard: {len(config.controllers)} controllers, backend {config.backend}")
    t0 = time.perf_counter()
    results = run_leaderboard(config)
    elapsed = time.perf_counter() - t0
    rows = aggregate(results)
    info = provenance(config, elapsed)
    files = write_outputs(rows, info, args.out)
    print((args.out / "leaderboard.md").read_text().split("\n## nominal")[0])
    failed = [r for r in rows if r["failed"]]
    for r in failed:
        print(f"FAILED {r['controller']} on {r['reference']} ({r['scenario']}): {r['error']}")
    print(f"{len(results)} episodes in {elapsed:.1f} s; wrote " + ", ".join(str(f) for f in files))
    return 0


def _register_cluster_backend(name: str) -> None:
    """Make joblib's ``ray`` or ``dask`` backend available (needs ray or dask.distributed installed)."""
    try:
        if name == "ray":
            from ray.util.joblib import register_ray  # type: ignore[import-not-found]

            register_ray()
        else:  # joblib's "dask" backend needs a client: the scheduler at DASK_SCHEDULER_ADDRESS or a local one
            from dask.distributed import Client  # type: ignore[import-not-found]

            Client(os.environ.get("DASK_SCHEDULER_ADDRESS"))
    except ImportError as exc:
        raise ImportError(f"backend {name!r} needs its package installed ({exc})") from exc
