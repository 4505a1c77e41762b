"""Figures of a recorded episode, like the paper's Figures 2–11, as one PNG with eight panels.

Panels: position response with the reference (only the moving axes; z alone for the step, as
in Figure 2), the 3-D path against the reference (Figures 6a, 8a, 10a), cable tensions with
the bounds drawn (Figures 3, 7, 9, 11), contour error over time (Figures 6b, 8b, 10b), motor
angles, speeds and accelerations (Figure 4; accelerations by finite differences of the recorded
speeds), motor torques (Figure 5). Off-screen (Agg canvas); no pyplot state is touched.
Each panel is a function of (axes, episode), so other figures (``cspr reproduce``) compose them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.ticker import MaxNLocator

from cspr_gym.metrics import Episode, FloatArray, contour_error

AXES = ("x", "y", "z")


def motor_accelerations(episode: Episode) -> FloatArray:
    """Motor accelerations θ̈ (rad/s²) by central finite differences of the recorded speeds."""
    if episode.time.size < 2:
        return np.zeros_like(episode.motor_speeds)
    return np.gradient(episode.motor_speeds, episode.time, axis=0)


def moving_axes(episode: Episode) -> list[int]:
    """Axes along which the reference moves (all three if it never moves)."""
    span = np.ptp(np.vstack([episode.reference_position, episode.reference.initial_position]), axis=0)
    moving = [i for i in range(3) if span[i] > 1e-9]
    return moving or [0, 1, 2]


def _equal_scale_3d(ax: Any, points: FloatArray) -> None:
    """Same scale on the three axes (a circle looks round); a flat path still gets some depth."""
    lo, hi = np.min(points, axis=0), np.max(points, axis=0)
    centre = 0.5 * (lo + hi)
    half = 0.5 * (hi - lo)
    half = np.maximum(half, 0.15 * max(float(np.max(half)), 1e-3))
    ax.set_xlim(centre[0] - half[0], centre[0] + half[0])
    ax.set_ylim(centre[1] - half[1], centre[1] + half[1])
    ax.set_zlim(centre[2] - half[2], centre[2] + half[2])
    ax.set_box_aspect(tuple(half))
    for axis, span in zip((ax.xaxis, ax.yaxis, ax.zaxis), half, strict=True):
        axis.get_major_formatter().set_useOffset(False)
        axis.set_major_locator(MaxNLocator(max(2, min(5, round(5 * span / max(half))))))


def plot_position_response(ax: Any, episode: Episode, label: str = "", reference: bool = True) -> None:
    """Position of the mass (m) along the moving axes, with the reference dashed (Figure 2).

    ``label`` prefixes the legend entries (to overlay several episodes on one axes).
    """
    prefix = f"{label}: " if label else ""
    for i in moving_axes(episode):
        (line,) = ax.plot(episode.time, episode.position[:, i], label=f"{prefix}{AXES[i]}")
        if reference:
            reference_i = episode.reference_position[:, i]
            ax.plot(episode.time, reference_i, ls="--", color=line.get_color(), label=f"{AXES[i]} reference")
    ax.set(xlabel="time (s)", ylabel="position (m)", title="Position response")
    ax.legend(fontsize="small")


def plot_path_3d(ax: Any, episode: Episode) -> None:
    """The actual 3-D path against the reference path, equal scales (Figures 6a, 8a, 10a); ``ax`` is 3-D."""
    verts = episode.reference.path.vertices
    ax.plot(*verts.T, ls="--", color="grey", label="reference path")
    ax.plot(*episode.position.T, color="C0", label="actual path")
    ax.set(xlabel="x (m)", ylabel="y (m)", zlabel="z (m)", title="Path")
    _equal_scale_3d(ax, np.vstack([verts, episode.position]))
    ax.legend(fontsize="small")


def plot_tensions(ax: Any, episode: Episode, commanded: bool = False) -> None:
    """Cable tensions (N) with the bounds dotted (Figures 3, 7, 9, 11).

    ``commanded``: draw the tensions the controller commanded (when recorded) solid and the
    plant's dashed; else the plant's only.
    """
    t = episode.time
    series = [(episode.tensions, "-", "")]
    if commanded and episode.commanded_tensions is not None:
        series = [(episode.commanded_tensions, "-", " commanded"), (episode.tensions, "--", " plant")]
    for values, ls, what in series:
        for i in range(values.shape[1]):
            ax.plot(t, values[:, i], ls=ls, color=f"C{i}", label=f"T{i + 1}{what}")
    shown = [values for values, _, _ in series]
    for bound, name in ((episode.tension_min, "T_min"), (episode.tension_max, "T_max")):
        ax.axhline(bound, color="red", ls=":", lw=1)
        ax.annotate(name, (t[0], bound), color="red", fontsize="small", va="bottom")
    low, high = min(float(np.min(v)) for v in shown), max(float(np.max(v)) for v in shown)
    top = max(high, episode.tension_min) * 1.1 + 1.0
    ax.set_ylim(min(0.0, low) - 1.0, min(top, 1.05 * episode.tension_max))
    off_scale = f"; T_max = {episode.tension_max:g} N off scale" if top < episode.tension_max else ""
    ax.set(xlabel="time (s)", ylabel="tension (N)", title=f"Cable tensions (bounds dotted{off_scale})")
    ax.legend(fontsize="small", ncol=len(series))


def plot_contour_error(ax: Any, episode: Episode, label: str | None = None, shade_motion: bool = True) -> Any:
    """Contour error (mm) over time (Figures 6b, 8b, 10b), the motion interval shaded; returns the line."""
    ref = episode.reference
    error_mm = 1e3 * contour_error(episode.position, ref)
    (line,) = ax.plot(episode.time, error_mm, color=None if label else "C3", label=label)
    shaded = shade_motion and ref.motion_end > ref.motion_start
    if shaded:
        ax.axvspan(ref.motion_start, ref.motion_end, color="grey", alpha=0.1, label="motion")
    if label or shaded:
        ax.legend(fontsize="small")
    ax.set(xlabel="time (s)", ylabel="contour error (mm)", title="Contour error")
    return line


def motor_panels(episode: Episode) -> list[tuple[FloatArray, str, str]]:
    """(values, y label, title) of the per-motor panels: angles, speeds, accelerations (Fig. 4), torques (Fig. 5)."""
    return [
        (episode.motor_angles, "angle (rad)", "Motor angles"),
        (episode.motor_speeds, "speed (rad/s)", "Motor speeds"),
        (motor_accelerations(episode), "acceleration (rad/s²)", "Motor accelerations (finite differences)"),
        (episode.torques, "torque (N·m)", "Motor torques (applied)"),
    ]


def plot_per_motor(ax: Any, time: FloatArray, values: FloatArray, ylabel: str, title: str) -> None:
    """One line per motor of ``values`` ``(N, 3)`` against ``time`` (s)."""
    for i in range(values.shape[1]):
        ax.plot(time, values[:, i], label=f"motor {i + 1}")
    ax.set(xlabel="time (s)", ylabel=ylabel, title=title)
    ax.legend(fontsize="small")


def plot_episode(episode: Episode, path: str | Path, title: str = "") -> Path:
    """Write the eight-panel figure of ``episode`` to ``path`` (PNG); returns the path."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    out = Path(path)
    if out.suffix.lower() != ".png":
        raise ValueError(f"plot file must end in .png, got {str(path)!r}")
    fig = Figure(figsize=(13.0, 15.0), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    if title:
        fig.suptitle(title)
    plot_position_response(fig.add_subplot(4, 2, 1), episode)
    plot_path_3d(fig.add_subplot(4, 2, 2, projection="3d"), episode)
    plot_tensions(fig.add_subplot(4, 2, 3), episode)
    plot_contour_error(fig.add_subplot(4, 2, 4), episode, shade_motion=True)
    for k, (values, ylabel, name) in enumerate(motor_panels(episode)):
        plot_per_motor(fig.add_subplot(4, 2, 5 + k), episode.time, values, ylabel, name)

    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, format="png")
    return out
