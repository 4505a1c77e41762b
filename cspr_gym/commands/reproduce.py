"""``cspr reproduce``: the paper's Section 4 in the nominal scenario, paper vs ours, with its figures.

    cspr reproduce                          # writes results/reproduction/
    cspr reproduce --out docs/reproduction  # refresh the copy the docs show

Runs the paper's MPC (N_p = 90 as in its text, and N_p = 80 as Table 1's R_Y = I_240 implies),
the task-space PID with plain saturation and with anti-windup, and two control experiments (the
MPC given the reference over its horizon instead of Eq. 14's constant one, ``mpc-preview``; the
anti-windup PID without the reference-acceleration feed-forward), and three controllers beyond
the paper (``mpc-guarantee``, ``mpc-ff``, ``pid-bounded``: docs/controllers.md) on the four references of
Section 4.2 (``step``, ``circle``, ``lemniscate``, ``line``), nominal scenario, one seed. Writes

- ``OUT/reproduction.md``: the table, paper vs ours (``docs/reproduction.md`` shows it);
- ``OUT/reproduction.json``: every metric of every run, and the paper's numbers;
- ``OUT/figures/*.png``: the paper's Figures 2–11, one PNG per test (MPC with N_p = 90 unless
  a panel labels the controllers).
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cspr_gym import physics
from cspr_gym.baselines.base import PolicyPredictor
from cspr_gym.baselines.pid import PID
from cspr_gym.baselines.registry import CONTROLLERS, controller_env_kwargs
from cspr_gym.commands._output import output_folder, seed_argument
from cspr_gym.evaluation import run_episode
from cspr_gym.metrics import BOUND_TOLERANCE_N, BoolArray, Episode, episode_metrics, line_distance
from cspr_gym.params import RobotParams
from cspr_gym.plots import (
    motor_panels,
    plot_contour_error,
    plot_path_3d,
    plot_per_motor,
    plot_position_response,
    plot_tensions,
)
from cspr_gym.references import PAPER_REFERENCES
from cspr_gym.scenarios import make_env, scenario_env_kwargs

Factory = Callable[[RobotParams, dict[str, slice]], PolicyPredictor]
Metrics = dict[str, float | int | None]

#: The world of the reproduction: the paper's ideal robot.
SCENARIO = "nominal"
#: The figures' resolution (dots per inch): small files for the repository.
FIGURE_DPI = 80


def _pid_without_feedforward(params: RobotParams, structure: dict[str, slice]) -> PolicyPredictor:
    """The anti-windup PID without the reference-acceleration feed-forward (feedback and gravity only)."""
    return PID(params, structure, anti_windup=True, acceleration_feedforward=False)


@dataclass(frozen=True)
class Column:
    """One controller of the table: its key (in the JSON), header, and factory(nominal params, structure)."""

    key: str
    header: str
    factory: Factory


#: The controllers, in the table's order.
COLUMNS = (
    Column("mpc", "MPC, N_p = 90", CONTROLLERS["mpc"]),
    Column("mpc-np80", "MPC, N_p = 80", CONTROLLERS["mpc-np80"]),
    Column("mpc-preview", "MPC + reference preview, N_c = 5 (not the paper's)", CONTROLLERS["mpc-preview"]),
    Column("pid", "PID, plain saturation", CONTROLLERS["pid"]),  # on the paths: = anti-windup (no saturation)
    Column("pid-antiwindup", "PID, anti-windup", CONTROLLERS["pid-antiwindup"]),
    Column("pid-antiwindup-no-ff", "PID, anti-windup, no p̈_ref feed-forward", _pid_without_feedforward),
    # beyond the paper (docs/controllers.md)
    Column(
        "mpc-guarantee", "MPC, Eq. 15 with the plant's motor motion (not the paper's)", CONTROLLERS["mpc-guarantee"]
    ),
    Column(
        "mpc-ff", "MPC + feed-forward, preview, guarantee, friction margin (not the paper's)", CONTROLLERS["mpc-ff"]
    ),
    Column("pid-bounded", "PID, bound-aware: barrier + projection (not the paper's)", CONTROLLERS["pid-bounded"]),
)
#: Columns compared with the paper in % (the paper's controller).
COMPARED = ("mpc", "mpc-np80")
#: Columns of the step's z-response panel (Figure 2).
STEP_FIGURE = ("mpc", "mpc-np80", "pid", "pid-antiwindup")


@dataclass(frozen=True)
class Row:
    """One quantity of the table.

    ``key`` names a metric of :func:`run_metrics`, shown times ``factor`` in ``unit``; ``paper``
    is the paper's value in that unit (compared in %), a text (shown, not compared), or None.
    """

    reference: str
    label: str
    key: str
    factor: float
    unit: str
    paper: float | str | None


#: The paper's numbers (Section 4.2) and ours, reference by reference.
ROWS = (
    Row("step", "rise time 10–90 %", "rise_time_s", 1.0, "s", 0.35),
    Row("step", "settling time 2 %", "settling_time_s", 1.0, "s", 0.81),
    Row("step", "overshoot, % of the final value \\|z\\| = 1.5 m", "overshoot_of_final_value_pct", 1.0, "%", 1.95),
    Row("step", "overshoot, % of the 1 m step", "overshoot_pct", 1.0, "%", "—"),
    Row("step", "time at T_min, commanded tensions", "commanded_time_at_lower_bound_s", 1.0, "s", 0.4),
    Row("step", "time at T_min, plant tensions (within 1e-3 N)", "time_at_lower_bound_s", 1.0, "s", "—"),
    Row("step", "plant tension, min", "tension_min_n", 1.0, "N", "—"),
    Row("circle", "contour error, max", "contour_error_max_m", 1e3, "mm", 5.3),
    Row("circle", "contour error, RMS", "contour_error_rms_m", 1e3, "mm", 2.3),
    Row("circle", "tracking error, max", "tracking_error_max_m", 1e3, "mm", "—"),
    Row("circle", "commanded tension, min", "commanded_tension_min_n", 1.0, "N", "no saturation"),
    Row("circle", "tension the reference needs (inverse dynamics), min", "reference_tension_min_n", 1.0, "N", "—"),
    Row("lemniscate", "contour error, max", "contour_error_max_m", 1e3, "mm", 5.0),
    Row("lemniscate", "contour error, RMS", "contour_error_rms_m", 1e3, "mm", 1.8),
    Row("lemniscate", "tracking error, max", "tracking_error_max_m", 1e3, "mm", "—"),
    Row("lemniscate", "commanded tension, min", "commanded_tension_min_n", 1.0, "N", "5 (T_min)"),
    Row("lemniscate", "intervals with a commanded tension at T_min", "commanded_lower_bound_intervals", 1.0, "", "2"),
    Row(
        "lemniscate",
        "tension the reference needs (inverse dynamics), min",
        "reference_tension_min_n",
        1.0,
        "N",
        "< 5 (beyond the dynamic workspace)",
    ),
    Row("line", "distance to the infinite line, max", "contour_error_line_max_m", 1e3, "mm", 0.070),
    Row("line", "distance to the infinite line, RMS", "contour_error_line_rms_m", 1e3, "mm", 0.034),
    Row("line", "contour error (finite segment), max", "contour_error_max_m", 1e3, "mm", "—"),
    Row("line", "contour error (finite segment), RMS", "contour_error_rms_m", 1e3, "mm", "—"),
    Row("line", "tracking error, max", "tracking_error_max_m", 1e3, "mm", "—"),
    Row("line", "commanded tension, min", "commanded_tension_min_n", 1.0, "N", "no saturation"),
)

#: The paper's numbers by reference and metric key (SI units), for the JSON.
PAPER = {
    ref: {r.key: r.paper / r.factor for r in ROWS if r.reference == ref and isinstance(r.paper, float)}
    for ref in PAPER_REFERENCES
}

#: Figure files, by reference: the paper's figure numbers in the name.
FIGURE_FILES = {
    "step": "fig02-05_step.png",
    "circle": "fig06-07_circle.png",
    "lemniscate": "fig08-09_lemniscate.png",
    "line": "fig10-11_line.png",
}


# --- running -----------------------------------------------------------------------------


def count_intervals(mask: BoolArray) -> int:
    """Number of maximal runs of True in a 1-D boolean array."""
    m = np.asarray(mask, dtype=bool)
    return int(np.count_nonzero(m[1:] & ~m[:-1]) + int(m.size > 0 and m[0]))


def extra_metrics(episode: Episode, params: RobotParams) -> Metrics:
    """What the paper's Section 4 reports beyond :func:`~cspr_gym.metrics.episode_metrics`.

    - ``commanded_tension_min_n``: the smallest tension the controller commanded (N; None when
      it does not report them).
    - ``commanded_lower_bound_intervals``: how many separate times a commanded tension sits at
      T_min (within the metrics' 1e-3 N; the paper: the lemniscate "reach[es] the lower bound twice").
    - ``reference_tension_min_n``: the smallest tension the reference itself needs, the inverse
      dynamics ``V·T = m·(g − p̈_ref)`` along it (N; Eq. 1 with the nominal ``params``): below
      T_min, the path leaves the dynamic workspace.
    """
    p_ref, _, a_ref = episode.reference.sample(episode.time)
    needed = physics.inverse_dynamics_tensions(p_ref, a_ref, params)
    commanded = episode.commanded_tensions
    at_low = None if commanded is None else np.any(np.abs(commanded - episode.tension_min) <= BOUND_TOLERANCE_N, axis=1)
    return {
        "commanded_tension_min_n": None if commanded is None else float(np.min(commanded)),
        "commanded_lower_bound_intervals": None if at_low is None else count_intervals(at_low),
        "reference_tension_min_n": float(np.min(needed)),
    }


def run_one(column: Column, reference: str, seed: int) -> tuple[Episode, Metrics]:
    """One controller on one reference in the nominal scenario: the episode and all its metrics.

    The env gets the scenario's options plus what the controller needs (``controller_env_kwargs``,
    e.g. the reference preview of ``mpc-preview``; it changes the observation, not the robot).
    """
    env = make_env(reference, **scenario_env_kwargs(SCENARIO), **controller_env_kwargs(column.key))
    try:
        u: Any = env.unwrapped
        controller = column.factory(u.nominal_params, u.observation_structure)
        episode = run_episode(env, controller, seed=seed)
        metrics = {**episode_metrics(episode), **extra_metrics(episode, u.nominal_params)}
    finally:
        env.close()
    return episode, metrics


def run_reproduction(
    seed: int = 0, references: Sequence[str] = PAPER_REFERENCES
) -> dict[str, dict[str, tuple[Episode, Metrics]]]:
    """Every column of :data:`COLUMNS` on every reference: ``results[reference][controller key]``."""
    unknown = [r for r in references if r not in PAPER_REFERENCES]
    if unknown or not references:
        raise ValueError(f"references must be a non-empty subset of {list(PAPER_REFERENCES)}, got {list(references)}")
    return {ref: {c.key: run_one(c, ref, seed) for c in COLUMNS} for ref in references}


# --- the table ---------------------------------------------------------------------------


def format_value(value: float | int | None, factor: float = 1.0) -> str:
    """A metric in display units with 3 significant digits; '—' for None."""
    if value is None:
        return "—"
    if isinstance(value, int):
        return str(value)
    return f"{value * factor:.3g}"


def table_cell(row: Row, value: float | int | None, compare: bool) -> str:
    """Our value of ``row``, followed by its difference from the paper's in % when ``compare``."""
    shown = format_value(value, row.factor)
    if compare and isinstance(row.paper, float) and value is not None:
        shown += f" ({100.0 * (value * row.factor / row.paper - 1.0):+.0f} %)"
    return shown


def markdown_table(metrics: dict[str, dict[str, Metrics]]) -> str:
    """The Markdown table, paper vs ours, of the references in ``metrics[reference][controller]``."""
    header = ["test", "quantity", "paper (MPC)", *(c.header for c in COLUMNS)]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for row in ROWS:
        if row.reference not in metrics:
            continue
        unit = f" ({row.unit})" if row.unit else ""
        paper = row.paper if isinstance(row.paper, str) else format_value(row.paper)
        cells = [row.reference, row.label + unit, paper]
        cells += [table_cell(row, metrics[row.reference][c.key][row.key], c.key in COMPARED) for c in COLUMNS]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


# --- the figures -------------------------------------------------------------------------


def _figure(width: float, height: float, title: str) -> Any:
    """An off-screen Matplotlib figure (Agg canvas, no pyplot state)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=FIGURE_DPI, layout="constrained")
    FigureCanvasAgg(fig)
    fig.suptitle(title)
    return fig


def step_figure(runs: dict[str, tuple[Episode, Metrics]], path: Path) -> Path:
    """Figures 2–5: z responses of the four controllers; the MPC's tensions, motor motion and torques."""
    fig = _figure(11.0, 10.0, "Test 1, position step: Fig. 2 (z), Fig. 3 (tensions), Fig. 4 (motors), Fig. 5 (torques)")
    ax = fig.add_subplot(3, 2, 1)
    headers = {c.key: c.header for c in COLUMNS}
    for k, key in enumerate(STEP_FIGURE):
        plot_position_response(ax, runs[key][0], label=headers[key], reference=k == 0)
    ax.set_title("Fig. 2: z response")
    mpc = runs["mpc"][0]
    ax = fig.add_subplot(3, 2, 2)
    plot_tensions(ax, mpc, commanded=True)
    ax.set_title("Fig. 3: MPC (N_p = 90) tensions, commanded and plant")
    for k, (values, ylabel, title) in enumerate(motor_panels(mpc)):
        figure_number = "Fig. 5" if k == 3 else "Fig. 4"
        plot_per_motor(fig.add_subplot(3, 2, 3 + k), mpc.time, values, ylabel, f"{figure_number}: MPC, {title.lower()}")
    fig.savefig(path, format="png")
    return path


def path_figure(reference: str, runs: dict[str, tuple[Episode, Metrics]], path: Path) -> Path:
    """Figures 6–11 for one path: the MPC's 3-D path, everyone's contour error (log scale), the MPC's tensions."""
    first, second = {"circle": (6, 7), "lemniscate": (8, 9), "line": (10, 11)}[reference]
    fig = _figure(15.0, 4.6, f"Test {first // 2 - 1}, {reference}: Fig. {first} (path, contour error), Fig. {second}")
    mpc = runs["mpc"][0]
    plot_path_3d(fig.add_subplot(1, 3, 1, projection="3d"), mpc)
    ax = fig.add_subplot(1, 3, 2)
    for k, column in enumerate(COLUMNS):
        episode = runs[column.key][0]
        if episode.reference.line is None:
            plot_contour_error(ax, episode, label=column.header, shade_motion=k == 0)
        else:  # the paper's line numbers are distances to the infinite line
            ax.plot(episode.time, 1e3 * line_distance(episode.position, *episode.reference.line), label=column.header)
    if mpc.reference.line is not None:
        segment = plot_contour_error(ax, mpc, label="MPC, N_p = 90: to the finite segment", shade_motion=True)
        segment.set(color="black", linestyle="--", linewidth=1.0)
        ax.set_title("distance to the infinite line")
    ax.set_yscale("log")
    ax.set_ylim(bottom=1e-4)
    ax.set_title(f"Fig. {first}b: {ax.get_title().lower()} (log scale)")
    ax.legend(fontsize="x-small")
    ax = fig.add_subplot(1, 3, 3)
    plot_tensions(ax, mpc, commanded=True)
    ax.set_title(f"Fig. {second}: MPC (N_p = 90) tensions")
    fig.savefig(path, format="png")
    return path


def write_figures(results: dict[str, dict[str, tuple[Episode, Metrics]]], directory: Path) -> list[Path]:
    """One PNG per reference in ``results`` into ``directory``; returns the paths."""
    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    for reference, runs in results.items():
        path = directory / FIGURE_FILES[reference]
        paths.append(step_figure(runs, path) if reference == "step" else path_figure(reference, runs, path))
    return paths


# --- the command -------------------------------------------------------------------------


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add the ``reproduce`` subcommand."""
    p = sub.add_parser("reproduce", help="the paper's Section 4: table paper vs ours, JSON and figures")
    p.add_argument(
        "--out",
        type=Path,
        default=Path("results/reproduction"),
        help="output directory (default: results/reproduction; the docs' copy is docs/reproduction)",
    )
    p.add_argument("--seed", type=seed_argument, default=0, help="seed of the env resets, >= 0 (default: 0)")
    p.add_argument(
        "--references",
        nargs="+",
        default=list(PAPER_REFERENCES),
        choices=PAPER_REFERENCES,
        help="which of the paper's tests (default: all four)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run the reproduction and write the table, the JSON and the figures."""
    output_folder(args.out, "--out")
    results = run_reproduction(seed=args.seed, references=args.references)
    metrics = {ref: {key: m for key, (_, m) in runs.items()} for ref, runs in results.items()}
    command = f"cspr reproduce --out {args.out}" + (f" --seed {args.seed}" if args.seed else "")
    if list(args.references) != list(PAPER_REFERENCES):
        command += " --references " + " ".join(args.references)
    table = markdown_table(metrics)
    args.out.mkdir(parents=True, exist_ok=True)
    md = args.out / "reproduction.md"
    md.write_text(
        f"# Reproduction of the paper's Section 4\n\n`{command}` (scenario {SCENARIO}, seed {args.seed}); "
        f"in parentheses: MPC vs the paper.\n\n{table}\n"
    )
    record = {
        "command": command,
        "scenario": SCENARIO,
        "seed": args.seed,
        "controllers": {c.key: c.header for c in COLUMNS},
        "paper": {ref: PAPER[ref] for ref in results},
        "results": {c.key: {ref: metrics[ref][c.key] for ref in results} for c in COLUMNS},
    }
    js = args.out / "reproduction.json"
    js.write_text(json.dumps(record, indent=2, ensure_ascii=False) + "\n")
    print(table)
    print(f"wrote {md}, {js}")
    for path in write_figures(results, args.out / "figures"):
        print(f"wrote {path}")
    return 0
