"""Figures of a recorded episode, like the paper's Figures 2–11, as one PNG with eight panels.

Panels: position response with the reference (only the moving axes; z alone for the step, as
in Figure 2), the 3-D path against the reference (Figures 6a, 8a, 10a), cable tensions with
the bounds drawn (Figures 3, 7, 9, 11), contour error over time (Figures 6b, 8b, 10b), motor
angles, speeds and accelerations (Figure 4; accelerations by finite differences of the recorded
speeds), motor torques (Figure 5). Off-screen (Agg canvas); no pyplot state is touched.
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


def plot_episode(episode: Episode, path: str | Path, title: str = "") -> Path:
    """Write the eight-panel figure of ``episode`` to ``path`` (PNG); returns the path."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    out = Path(path)
    if out.suffix.lower() != ".png":
        raise ValueError(f"plot file must end in .png, got {str(path)!r}")
    fig = Figure(figsize=(13.0, 15.0), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    t = episode.time
    ref = episode.reference
    if title:
        fig.suptitle(title)

    ax: Any = fig.add_subplot(4, 2, 1)
    for i in moving_axes(episode):
        (line,) = ax.plot(t, episode.position[:, i], label=f"{AXES[i]}")
        ax.plot(t, episode.reference_position[:, i], ls="--", color=line.get_color(), label=f"{AXES[i]} reference")
    ax.set(xlabel="time (s)", ylabel="position (m)", title="Position response")
    ax.legend(fontsize="small")

    ax = fig.add_subplot(4, 2, 2, projection="3d")
    verts = ref.path.vertices
    ax.plot(*verts.T, ls="--", color="grey", label="reference path")
    ax.plot(*episode.position.T, color="C0", label="actual path")
    ax.set(xlabel="x (m)", ylabel="y (m)", zlabel="z (m)", title="Path")
    _equal_scale_3d(ax, np.vstack([verts, episode.position]))
    ax.legend(fontsize="small")

    ax = fig.add_subplot(4, 2, 3)
    for i in range(episode.tensions.shape[1]):
        ax.plot(t, episode.tensions[:, i], label=f"T{i + 1}")
    for bound, name in ((episode.tension_min, "T_min"), (episode.tension_max, "T_max")):
        ax.axhline(bound, color="red", ls=":", lw=1)
        ax.annotate(name, (t[0], bound), color="red", fontsize="small", va="bottom")
    top = max(float(np.max(episode.tensions)), episode.tension_min) * 1.1 + 1.0
    ax.set_ylim(min(0.0, float(np.min(episode.tensions))) - 1.0, min(top, 1.05 * episode.tension_max))
    off_scale = f"; T_max = {episode.tension_max:g} N off scale" if top < episode.tension_max else ""
    ax.set(xlabel="time (s)", ylabel="tension (N)", title=f"Cable tensions (bounds dotted{off_scale})")
    ax.legend(fontsize="small")

    ax = fig.add_subplot(4, 2, 4)
    ax.plot(t, 1e3 * contour_error(episode.position, ref), color="C3")
    if ref.motion_end > ref.motion_start:
        ax.axvspan(ref.motion_start, ref.motion_end, color="grey", alpha=0.1, label="motion")
        ax.legend(fontsize="small")
    ax.set(xlabel="time (s)", ylabel="contour error (mm)", title="Contour error")

    panels = (
        (episode.motor_angles, "angle (rad)", "Motor angles"),
        (episode.motor_speeds, "speed (rad/s)", "Motor speeds"),
        (motor_accelerations(episode), "acceleration (rad/s²)", "Motor accelerations (finite differences)"),
        (episode.torques, "torque (N·m)", "Motor torques (applied)"),
    )
    for k, (values, ylabel, name) in enumerate(panels):
        ax = fig.add_subplot(4, 2, 5 + k)
        for i in range(values.shape[1]):
            ax.plot(t, values[:, i], label=f"motor {i + 1}")
        ax.set(xlabel="time (s)", ylabel=ylabel, title=name)
        ax.legend(fontsize="small")

    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, format="png")
    return out
