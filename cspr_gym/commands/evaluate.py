"""``cspr evaluate``: run one controller on one reference, print its metrics, save JSON and a figure.

    cspr evaluate --controller feedforward --reference circle --seed 0 --json out.json --plot out.png
    cspr evaluate --controller feedforward --reference circle --scenario realistic
    cspr evaluate --controller mpc --reference mypaths:helix       # a user's path (docs/leaderboard.md)

The JSON holds ``controller``, ``reference``, ``scenario``, ``seed`` and ``metrics`` (SI units, keys in
``cspr_gym.metrics.METRIC_KEYS``, null where a metric does not apply). ``--plot`` writes one PNG
with eight panels (``cspr_gym.plots.plot_episode``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from cspr_gym.baselines.registry import CONTROLLERS, evaluate
from cspr_gym.commands._output import output_file, seed_argument
from cspr_gym.metrics import METRIC_KEYS
from cspr_gym.scenarios import SCENARIOS, scenario_env_kwargs
from cspr_gym.user_paths import is_user_spec, resolve_path

#: How the table shows each metric: label, factor from the SI value, unit.
DISPLAY: dict[str, tuple[str, float, str]] = {
    "contour_error_max_m": ("contour error, max", 1e3, "mm"),
    "contour_error_rms_m": ("contour error, RMS", 1e3, "mm"),
    "contour_error_motion_max_m": ("contour error during motion, max", 1e3, "mm"),
    "contour_error_motion_rms_m": ("contour error during motion, RMS", 1e3, "mm"),
    "contour_error_line_max_m": ("distance to the infinite line, max", 1e3, "mm"),
    "contour_error_line_rms_m": ("distance to the infinite line, RMS", 1e3, "mm"),
    "contour_error_line_motion_max_m": ("distance to the line during motion, max", 1e3, "mm"),
    "contour_error_line_motion_rms_m": ("distance to the line during motion, RMS", 1e3, "mm"),
    "path_coverage_max_m": ("path coverage (reference to trajectory), max", 1e3, "mm"),
    "path_coverage_rms_m": ("path coverage (reference to trajectory), RMS", 1e3, "mm"),
    "tracking_error_max_m": ("tracking error, max", 1e3, "mm"),
    "tracking_error_rms_m": ("tracking error, RMS", 1e3, "mm"),
    "rise_time_s": ("rise time 10-90 %", 1.0, "s"),
    "settling_time_s": ("settling time 2 %", 1.0, "s"),
    "overshoot_pct": ("overshoot", 1.0, "% of step"),
    "tension_min_n": ("tension, min", 1.0, "N"),
    "tension_max_n": ("tension, max", 1.0, "N"),
    "time_at_lower_bound_s": ("time at T_min", 1.0, "s"),
    "time_at_upper_bound_s": ("time at T_max", 1.0, "s"),
    "time_outside_bounds_s": ("time outside [T_min, T_max]", 1.0, "s"),
    "time_slack_s": ("time with a slack cable", 1.0, "s"),
    "torque_max_nm": ("motor torque, max |C_m|", 1.0, "N·m"),
    "compute_time_mean_us": ("compute time per step, mean", 1.0, "µs"),
    "compute_time_p99_us": ("compute time per step, p99", 1.0, "µs"),
    "overshoot_of_final_value_pct": ("overshoot", 1.0, "% of final value"),
    "commanded_time_at_lower_bound_s": ("time at T_min, commanded tensions", 1.0, "s"),
    "commanded_time_at_upper_bound_s": ("time at T_max, commanded tensions", 1.0, "s"),
    "commanded_time_outside_bounds_s": ("time outside bounds, commanded", 1.0, "s"),
    "tension_violation_integral_ns": ("tension violation, integral", 1.0, "N·s"),
    "tension_violation_max_n": ("tension violation, max", 1.0, "N"),
    "duration_s": ("simulated time", 1.0, "s"),
    "steps": ("steps", 1.0, ""),
    "terminated": ("ended early (1 = yes)", 1.0, ""),
    "qp_failures": ("QPs not solved (MPC)", 1.0, ""),
}


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add the ``evaluate`` subcommand."""
    p = sub.add_parser("evaluate", help="run one controller on one reference and print its metrics")
    p.add_argument(
        "--controller",
        required=True,
        help=f"one of {', '.join(CONTROLLERS)}, or your own package.module:ClassName",
    )
    p.add_argument(
        "--reference",
        required=True,
        help="a path: step, circle, lemniscate, line, hold, random-<seed>, random, a path of a family "
        "(cspr_gym.references.FAMILIES), package.module:factory, or a .csv/.npz/.yaml file (docs/leaderboard.md)",
    )
    p.add_argument("--seed", type=seed_argument, default=0, help="seed of the env reset, >= 0 (default: 0)")
    p.add_argument(
        "--scenario",
        default="nominal",
        choices=sorted(SCENARIOS),
        help="named world of cspr_gym.scenarios: true robot, sensors, delays, disturbances (default: nominal)",
    )
    p.add_argument("--json", type=Path, default=None, metavar="FILE", help="write the metrics as JSON here")
    p.add_argument("--plot", type=Path, default=None, metavar="FILE", help="write the figure here (one .png)")
    p.add_argument(
        "--agent",
        default=None,
        metavar="DIR",
        help="with --controller rl: the agent folder to run (model.zip, vecnormalize.pkl, config.yml; "
        "default: the shipped baselines/agents/ppo-residual)",
    )
    p.add_argument(
        "--episode-timeout",
        type=float,
        default=None,
        metavar="S",
        help="stop a controller whose episode takes longer than S seconds of wall clock (default: no limit)",
    )
    p.set_defaults(func=run)


def format_table(metrics: dict[str, float | int | None]) -> str:
    """The metrics as an aligned text table (display units; '-' where not applicable)."""
    rows = []
    for key in METRIC_KEYS:
        label, factor, unit = DISPLAY[key]
        value = metrics[key]
        shown = "-" if value is None else f"{value * factor:.6g}"
        rows.append(f"  {label:<42} {shown:>12} {unit}")
    return "\n".join(rows)


def _agent_factory(agent: str) -> Any:
    """A factory ``(params, observation_structure) -> RLController`` of an agent folder."""
    from cspr_gym.baselines.rl import RLController

    def factory(params: Any, structure: dict[str, slice]) -> Any:
        return RLController(params, structure, agent=agent)

    return factory


def run(args: argparse.Namespace) -> int:
    """Evaluate, print, and write the requested files."""
    if args.plot is not None and args.plot.suffix.lower() != ".png":
        raise ValueError(f"--plot must name a .png file, got {str(args.plot)!r}")
    if args.json is not None:
        output_file(args.json, "--json")
    if args.plot is not None:
        output_file(args.plot, "--plot")
    if args.episode_timeout is not None and not args.episode_timeout > 0:
        raise ValueError(f"--episode-timeout must be a positive number of seconds, got {args.episode_timeout}")
    controller: Any = args.controller
    if args.agent is not None:
        if args.controller != "rl":
            raise ValueError(f"--agent goes with --controller rl, got --controller {args.controller!r}")
        controller = _agent_factory(args.agent)
    reference = resolve_path(args.reference) if is_user_spec(args.reference) else args.reference
    episode, metrics = evaluate(
        controller,
        reference,
        seed=args.seed,
        timeout=args.episode_timeout,
        **scenario_env_kwargs(args.scenario),
    )
    print(
        f"controller {args.controller}, reference {episode.reference.name}, scenario {args.scenario}, seed {args.seed}"
    )
    print(format_table(metrics))
    if episode.termination_reason is not None:
        print(f"  the episode ended early: {episode.termination_reason} at t = {episode.time[-1]:.3f} s")
    if args.json is not None:
        record = {
            "controller": args.controller,
            "reference": args.reference,
            "reference_name": episode.reference.name,
            "scenario": args.scenario,
            "seed": args.seed,
            "metrics": metrics,
        }
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(record, indent=2) + "\n")
        print(f"wrote {args.json}")
    if args.plot is not None:
        from cspr_gym.plots import plot_episode

        title = f"{args.controller} on {episode.reference.name}, {args.scenario} (seed {args.seed})"
        print(f"wrote {plot_episode(episode, args.plot, title=title)}")
    return 0
