"""The leaderboard's figures, from its rows (``cspr leaderboard`` writes them; pure matplotlib, Agg).

- ``contour_error.png``: contour RMS of every path, one panel per family and scenario;
- ``bound_handling.png``: the plant's time outside [T_min, T_max] and the violation integral,
  mean per path of each family, per controller and scenario; ``bounds_paths.png``: the same and
  the commanded time at a bound for each path of the `bounds` family;
- ``speed_sweep.png``: contour RMS against the circle's motion time, one line per controller;
- ``compute_time.png``: the control step's compute time per controller with the 2 ms budget;
- ``workspace.png``: the static tension-feasible region at the paths' heights, the paths on it.

A row that failed or ended early has no value: it is drawn as a cross at the panel's top.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cspr_gym.params import RobotParams
from cspr_gym.physics import inverse_dynamics_tensions, static_tensions
from cspr_gym.references import Reference

_MARKERS = "osD^v<>ph*"
_FAMILY_COLOURS = {"paper": "C0", "held-out": "C2", "bounds": "C3", "shapes": "C4", "speed": "C1", "user": "C5"}


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _lookup(rows: list[dict[str, Any]]) -> dict[tuple[str, str, str], dict[str, Any]]:
    return {(r["controller"], r["reference"], r["scenario"]): r for r in rows}


def _value(row: dict[str, Any] | None, key: str, factor: float = 1.0) -> float:
    """The row's mean of ``key`` (NaN where the row is missing, failed or ended early)."""
    if row is None or row["finished"] < row["episodes"] or row.get(f"{key}_mean") is None:
        return float("nan")
    return float(row[f"{key}_mean"]) * factor


def _controllers(rows: list[dict[str, Any]]) -> list[str]:
    return list(dict.fromkeys(r["controller"] for r in rows))


def _save(fig: Any, path: Path) -> Path:
    fig.savefig(path, dpi=90)
    _plt().close(fig)
    return path


def plot_contour_error(rows: list[dict[str, Any]], info: dict[str, Any], out: Path) -> Path:
    """Contour RMS (mm, log) of every path; rows of panels: scenarios, columns: families."""
    plt = _plt()
    paths = [p for p in info["paths"] if not p["step"]]
    families = list(dict.fromkeys(p["family"] for p in paths))
    scenarios = info["config"]["scenarios"]
    controllers, table = _controllers(rows), _lookup(rows)
    widths = [max(2, sum(p["family"] == f for p in paths)) for f in families]
    fig, axes = plt.subplots(
        len(scenarios), len(families), figsize=(2.2 + 1.1 * sum(widths), 2.9 * len(scenarios)),
        squeeze=False, gridspec_kw={"width_ratios": widths},
    )  # fmt: skip
    for i, scenario in enumerate(scenarios):
        for j, fam in enumerate(families):
            ax = axes[i, j]
            names = [p["name"] for p in paths if p["family"] == fam]
            top = np.nanmax([_value(table.get((c, n, scenario)), "contour_error_rms_m", 1e3) for c in controllers
                             for n in names] + [1e-3])  # fmt: skip
            for k, c in enumerate(controllers):
                y = [_value(table.get((c, n, scenario)), "contour_error_rms_m", 1e3) for n in names]
                x = np.arange(len(names)) + (k - (len(controllers) - 1) / 2) * 0.08
                ax.plot(x, y, _MARKERS[k % len(_MARKERS)], color=f"C{k}", label=c, ms=5)
                missing = [xx for xx, yy in zip(x, y, strict=True) if not np.isfinite(yy)]
                ax.plot(missing, [top * 2.0] * len(missing), "x", color=f"C{k}", ms=7, mew=2)
            ax.set_yscale("log")
            ax.set_xticks(np.arange(len(names)), names, rotation=30, ha="right", fontsize=7)
            ax.set_title(f"{fam}, {scenario}", fontsize=9)
            ax.grid(axis="y", alpha=0.3, which="both")
            if j == 0:
                ax.set_ylabel("contour RMS (mm)")
    axes[0, -1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.suptitle("Contour error per path (× at the top: failed or ended early)", fontsize=10)
    fig.tight_layout()
    return _save(fig, out / "contour_error.png")


_BOUND_METRICS = (
    ("time_outside_bounds_s", "plant outside bounds (s)"),
    ("tension_violation_integral_ns", "violation (N·s)"),
    ("commanded_time_at_bounds_s", "commanded at a bound (s)"),
)


def _bound_bars(
    rows: list[dict[str, Any]], info: dict[str, Any], groups: list[tuple[str, list[str]]], n_metrics: int, title: str
) -> Any:
    """Rows of panels: the first ``n_metrics`` of :data:`_BOUND_METRICS`; columns: ``groups`` (a title
    and its paths, averaged); one bar per controller and scenario (the second hatched)."""
    plt = _plt()
    scenarios = info["config"]["scenarios"]
    controllers, table = _controllers(rows), _lookup(rows)
    fig, axes = plt.subplots(
        n_metrics, len(groups), figsize=(2.0 + 2.6 * len(groups), 0.4 + 2.6 * n_metrics), squeeze=False
    )
    width = 0.8 / max(len(scenarios), 1)
    for j, (group, names) in enumerate(groups):
        for i, (key, label) in enumerate(_BOUND_METRICS[:n_metrics]):
            ax = axes[i, j]
            for k, scenario in enumerate(scenarios):
                vals = [np.mean([_value(table.get((c, n, scenario)), key) for n in names]) for c in controllers]
                x = np.arange(len(controllers)) + (k - (len(scenarios) - 1) / 2) * width
                ax.bar(x, np.nan_to_num(vals), width, color=[f"C{m}" for m in range(len(controllers))],
                       hatch="//" if k else None, edgecolor="k", linewidth=0.4, label=scenario)  # fmt: skip
                for xx, v in zip(x, vals, strict=True):
                    if not np.isfinite(v):
                        ax.text(xx, 0.0, "×", ha="center", va="bottom", color="k", fontsize=9)
            ax.set_xticks(np.arange(len(controllers)), controllers, rotation=45, ha="right", fontsize=7)
            ax.grid(axis="y", alpha=0.3)
            if not ax.patches or max(p.get_height() for p in ax.patches) == 0.0:
                ax.text(0.5, 0.5, "0 for every finisher", transform=ax.transAxes, ha="center", fontsize=8)
            if i == 0:
                ax.set_title(group, fontsize=9)
            if j == 0:
                ax.set_ylabel(label)
    axes[0, 0].legend(fontsize=7, title="hatched: 2nd scenario", title_fontsize=6)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig


def plot_bound_handling(rows: list[dict[str, Any]], info: dict[str, Any], out: Path) -> Path:
    """Plant time outside the bounds (s) and the violation integral (N·s), mean per path of each
    family; one bar per controller and scenario (realistic hatched)."""
    paths = [p for p in info["paths"] if not p["step"]]
    groups = [(f, [p["name"] for p in paths if p["family"] == f]) for f in dict.fromkeys(p["family"] for p in paths)]
    title = "Bound handling per family: plant tensions outside [T_min, T_max] (× : failed or ended early)"
    return _save(_bound_bars(rows, info, groups, 2, title), out / "bound_handling.png")


def plot_bounds_paths(rows: list[dict[str, Any]], info: dict[str, Any], out: Path) -> Path | None:
    """The `bounds` family path by path: plant time outside the bounds, violation integral and
    commanded time at a bound. None without `bounds` paths."""
    names = [p["name"] for p in info["paths"] if p["family"] == "bounds"]
    if not names:
        return None
    title = "The bounds family, path by path (× : failed, ended early, or not reported)"
    return _save(_bound_bars(rows, info, [(n, [n]) for n in names], 3, title), out / "bounds_paths.png")


def plot_speed_sweep(rows: list[dict[str, Any]], info: dict[str, Any], out: Path) -> Path | None:
    """Contour RMS (mm) against the circle's motion time (s): the `speed` family and the paper's
    5 s circle; one line per controller, one panel per scenario. None without a `speed` path."""
    sweep = [(p["motion_time_s"], p["name"]) for p in info["paths"] if p["family"] == "speed"]
    if not sweep:
        return None
    sweep += [(p["motion_time_s"], p["name"]) for p in info["paths"] if p["name"] == "circle"]
    sweep.sort()
    plt = _plt()
    scenarios = info["config"]["scenarios"]
    controllers, table = _controllers(rows), _lookup(rows)
    fig, axes = plt.subplots(1, len(scenarios), figsize=(5.2 * len(scenarios), 3.8), squeeze=False, sharey=True)
    times = [t for t, _ in sweep]
    for ax, scenario in zip(axes[0], scenarios, strict=True):
        for k, c in enumerate(controllers):
            y = [_value(table.get((c, n, scenario)), "contour_error_rms_m", 1e3) for _, n in sweep]
            ax.plot(times, y, marker=_MARKERS[k % len(_MARKERS)], color=f"C{k}", label=c)
            for t, v in zip(times, y, strict=True):
                if not np.isfinite(v):
                    ax.plot([t], [0.0], "x", color=f"C{k}", ms=8, mew=2, transform=ax.get_xaxis_transform())
        ax.set_yscale("log")
        ax.set_xlabel("motion time of the circle (s)")
        ax.set_title(scenario, fontsize=9)
        ax.grid(alpha=0.3, which="both")
        ax.invert_xaxis()
    axes[0, 0].set_ylabel("contour RMS (mm)")
    axes[0, -1].legend(fontsize=7)
    fig.suptitle("Speed sweep: the paper's circle, faster to the right (× at the bottom: ended early)", fontsize=10)
    fig.tight_layout()
    return _save(fig, out / "speed_sweep.png")


def plot_compute_time(rows: list[dict[str, Any]], info: dict[str, Any], out: Path, budget_us: float) -> Path:
    """Per controller and scenario: the median over the paths of a control step's p99 (bar), of its
    mean (tick) and the worst p99 (dot), µs, log scale, with the real-time budget as a line.
    Machine-dependent: the title says the machine's load."""
    plt = _plt()
    scenarios = info["config"]["scenarios"]
    controllers = _controllers(rows)
    fig, ax = plt.subplots(figsize=(8, 0.5 + 0.45 * len(controllers) * len(scenarios)))
    y0 = np.arange(len(controllers)) * (len(scenarios) + 0.6)
    for k, scenario in enumerate(scenarios):
        p99, worst, mean = [], [], []
        for c in controllers:
            mine = [r for r in rows if r["controller"] == c and r["scenario"] == scenario]
            tails = [r["compute_time_p99_us_mean"] for r in mine if r["compute_time_p99_us_mean"] is not None]
            means = [r["compute_time_mean_us_mean"] for r in mine if r["compute_time_mean_us_mean"] is not None]
            p99.append(float(np.median(tails)) if tails else np.nan)
            worst.append(max(tails) if tails else np.nan)
            mean.append(float(np.median(means)) if means else np.nan)
        y = y0 + k
        ax.barh(y, p99, 0.8, color=f"C{k}", alpha=0.45, label=f"{scenario}: p99 (median over paths)")
        ax.plot(mean, y, "|", color=f"C{k}", ms=14, mew=2.5, label=f"{scenario}: mean (median over paths)")
        ax.plot(worst, y, ".", color=f"C{k}", ms=7, label=f"{scenario}: worst p99 of a path")
    ax.axvline(budget_us, color="r", ls="--", label=f"budget: T_s = {budget_us / 1e3:g} ms")
    ax.set_yticks(y0 + (len(scenarios) - 1) / 2, controllers)
    ax.set_xscale("log")
    ax.set_xlabel("compute time of one control step (µs)")
    ax.invert_yaxis()
    ax.legend(fontsize=7, loc="lower right")
    ax.grid(axis="x", alpha=0.3, which="both")
    ax.set_title(
        f"Machine-dependent: {info['machine']['usable_cpus']} usable CPUs, load average "
        f"{info['load_average_before']} before, {info['load_average_after']} after",
        fontsize=8,
    )
    fig.tight_layout()
    return _save(fig, out / "compute_time.png")


def feasible_region(params: RobotParams, z: float, n: int = 161) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Grid x, y (m) over the workspace at height z and True where the static tensions (the mass at
    rest) lie within [T_min, T_max]."""
    ws = params.workspace
    x, y = np.meshgrid(np.linspace(ws.x_min, ws.x_max, n), np.linspace(ws.y_min, ws.y_max, n))
    t = static_tensions(np.stack([x, y, np.full_like(x, z)], axis=-1), params)
    return x, y, np.all((t >= params.tension_min) & (t <= params.tension_max), axis=-1)


def _leaves(ref: Reference, params: RobotParams, times: np.ndarray) -> np.ndarray:
    p, _, a = ref.sample(times)
    t = inverse_dynamics_tensions(p, a, params)
    return np.any((t < params.tension_min) | (t > params.tension_max), axis=-1)


def plot_workspace(paths: Sequence[tuple[str, str, Reference]], out: Path, params: RobotParams | None = None) -> Path:
    """Top views of the static tension-feasible region at the paths' heights (a path is drawn on
    the view nearest its mean height) and a vertical section at x = 0 with every path; a path is
    drawn thick and dark where its own inverse-dynamics tensions leave the bounds."""
    plt = _plt()
    prm = params or RobotParams()
    tracks = []
    for name, family, ref in paths:
        times = np.linspace(0.0, ref.duration, 1500)
        tracks.append((name, family, ref.sample(times)[0], _leaves(ref, prm, times)))
    # up to four heights (m, to 0.1 m): the most common mean heights of the paths, top first
    levels = [float(np.floor(np.mean(p[:, 2]) * 10.0 + 0.5) / 10.0) for _, _, p, _ in tracks]
    common = sorted(set(levels), key=lambda z: (-levels.count(z), -z))[:4]
    heights = sorted(common, reverse=True)
    fig, axes = plt.subplots(1, len(heights) + 1, figsize=(4.3 * (len(heights) + 1), 4.6), squeeze=False)
    anchors = prm.anchor_array
    for ax, z in zip(axes[0], heights, strict=False):
        x, y, ok = feasible_region(prm, z)
        ax.contourf(x, y, ok, levels=[0.5, 1.5], colors=["#d8ecd8"])
        ax.contour(x, y, ok, levels=[0.5], colors="g", linewidths=0.8)
        ax.fill(*np.vstack([anchors[:, :2], anchors[:1, :2]]).T, fill=False, ls=":", color="grey")
        for name, family, p, bad in tracks:
            if min(heights, key=lambda h: abs(h - float(np.mean(p[:, 2])))) != z:
                continue
            colour = _FAMILY_COLOURS.get(family, "k")
            ax.plot(p[:, 0], p[:, 1], color=colour, lw=1.0, label=f"{family}: {name}")
            ax.plot(np.where(bad, p[:, 0], np.nan), np.where(bad, p[:, 1], np.nan), color="k", lw=2.6)
        ax.set_title(f"top view, static feasible region at z = {z:g} m", fontsize=8)
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.legend(fontsize=5, loc="lower left")
    ax = axes[0, -1]
    ws = prm.workspace
    yy, zz = np.meshgrid(np.linspace(ws.y_min, ws.y_max, 161), np.linspace(-1.6, ws.z_max, 161))
    t = static_tensions(np.stack([np.zeros_like(yy), yy, zz], axis=-1), prm)
    ax.contourf(yy, zz, np.all(t >= prm.tension_min, axis=-1) & np.all(t <= prm.tension_max, axis=-1),
                levels=[0.5, 1.5], colors=["#d8ecd8"])  # fmt: skip
    ax.contour(yy, zz, np.max(t, axis=-1), levels=[prm.tension_max], colors="r", linewidths=0.8)
    for _name, family, p, bad in tracks:
        ax.plot(p[:, 1], p[:, 2], color=_FAMILY_COLOURS.get(family, "k"), lw=0.8)
        ax.plot(np.where(bad, p[:, 1], np.nan), np.where(bad, p[:, 2], np.nan), color="k", lw=2.2)
    ax.set_title("section x = 0 (paths projected); red: static T = T_max", fontsize=8)
    ax.set_xlabel("y (m)")
    ax.set_ylabel("z (m)")
    fig.suptitle(
        "Green: all static tensions within [T_min, T_max]; thick black: where a path's own motion needs "
        "tensions outside them",
        fontsize=9,
    )
    fig.tight_layout()
    return _save(fig, out / "workspace.png")


def plot_all(
    rows: list[dict[str, Any]], info: dict[str, Any], paths: Sequence[tuple[str, str, Reference]], out: Path,
    budget_us: float = 2000.0,
) -> list[Path]:  # fmt: skip
    """Every figure of the leaderboard into folder ``out``; returns the files written."""
    figures = [
        plot_contour_error(rows, info, out),
        plot_bound_handling(rows, info, out),
        plot_bounds_paths(rows, info, out),
        plot_speed_sweep(rows, info, out),
        plot_compute_time(rows, info, out, budget_us),
        plot_workspace(paths, out),
    ]
    return [f for f in figures if f is not None]
