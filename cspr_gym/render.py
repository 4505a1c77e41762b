"""Matplotlib 3-D view of the robot: anchors, cables coloured by tension, mass, reference, trace.

One frame shows the time stamp, a colour bar of the cable tensions (N) between the bounds
[T_min, T_max] (a cable outside them is drawn red), the reference as a ring drawn over the
mass, and a view whose height spans the anchors, the path and the mass (not the whole
workspace, which would leave most of the frame empty).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from cspr_gym.params import RobotParams

#: Font sizes (points) at the default 480-pixel frame.
TITLE_SIZE = 10
LABEL_SIZE = 8
TICK_SIZE = 7
#: Space kept below the lowest of path, mass and reference (m).
Z_MARGIN = 0.25


class Renderer:
    """Draws one frame per call; ``human=True`` opens a window, otherwise renders off-screen."""

    def __init__(self, params: RobotParams, human: bool = False, size_px: int = 480) -> None:
        import matplotlib

        if not human:
            matplotlib.use("Agg", force=False)
        import matplotlib.pyplot as plt
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.cm import ScalarMappable
        from matplotlib.colors import Normalize

        self.params = params
        self.human = human
        self._plt = plt
        dpi = 100
        if human:
            plt.ion()
            self.fig = plt.figure(figsize=(size_px / dpi, size_px / dpi), dpi=dpi)
        else:
            from matplotlib.figure import Figure

            self.fig = Figure(figsize=(size_px / dpi, size_px / dpi), dpi=dpi)
            FigureCanvasAgg(self.fig)
        # the 3-D view on the left, the tension scale in a thin column on the right
        self.ax: Any = self.fig.add_axes((-0.02, 0.02, 0.8, 0.88), projection="3d")
        colorbar_ax = self.fig.add_axes((0.84, 0.2, 0.03, 0.6))
        self.cmap = matplotlib.colormaps["viridis"]
        scale = ScalarMappable(norm=Normalize(params.tension_min, params.tension_max), cmap=self.cmap)
        colorbar = self.fig.colorbar(scale, cax=colorbar_ax)
        from matplotlib.ticker import MaxNLocator

        nice = np.asarray(MaxNLocator(4).tick_values(params.tension_min, params.tension_max), dtype=float)
        inner = nice[(nice > params.tension_min) & (nice < params.tension_max)]
        colorbar.set_ticks([params.tension_min, *inner.tolist(), params.tension_max])
        colorbar.set_label("cable tension (N), T_min to T_max", fontsize=LABEL_SIZE)
        colorbar.ax.tick_params(labelsize=TICK_SIZE)
        self._legend: Any = None
        self._title = self.fig.text(0.5, 0.97, "", ha="center", va="top", fontsize=TITLE_SIZE)

    def _z_limits(self, *heights: NDArray[np.float64]) -> tuple[float, float]:
        """Height range of the view (m): from below the lowest finite point to just above the anchors."""
        values = np.concatenate([np.ravel(h) for h in heights if np.size(h)] or [np.zeros(1)])
        values = values[np.isfinite(values)]
        lowest = float(values.min()) if values.size else self.params.workspace.z_min
        top = float(self.params.anchor_array[:, 2].max()) + 0.05
        return max(lowest - Z_MARGIN, self.params.workspace.z_min - Z_MARGIN), top

    def draw(
        self,
        position: NDArray[np.float64],
        tensions: NDArray[np.float64],
        path: NDArray[np.float64] | None,
        reference_position: NDArray[np.float64],
        trace: NDArray[np.float64],
        time: float | None = None,
    ) -> NDArray[np.uint8]:
        """Draw one frame; returns it as an RGB array (``time``: the episode's time stamp, s)."""
        from matplotlib.ticker import MaxNLocator

        ax = self.ax
        ax.cla()
        anchors = self.params.anchor_array
        ws = self.params.workspace
        t_min, t_max = self.params.tension_min, self.params.tension_max
        ax.scatter(*anchors.T, color="black", marker="^", s=30, label="anchors")
        for i in range(3):
            frac = float(np.clip((tensions[i] - t_min) / (t_max - t_min), 0.0, 1.0))
            outside = not (t_min <= tensions[i] <= t_max)
            colour = "red" if outside else self.cmap(frac)
            seg = np.stack([anchors[i], position])
            ax.plot(*seg.T, color=colour, lw=2.5)
        if np.any((tensions < t_min) | (tensions > t_max)):
            ax.plot([], [], color="red", lw=2.5, label="cable outside [T_min, T_max]")
        if path is not None and len(path) > 1:
            ax.plot(*path.T, color="grey", lw=1, ls="--", label="reference path")
        if len(trace) > 1:
            ax.plot(*trace.T, color="tab:orange", lw=1.2, label="trace")
        ax.scatter(*position, color="tab:blue", s=60, label="mass", depthshade=False)
        # a ring over the mass: visible when they coincide, as they do while tracking well
        ax.scatter(
            *reference_position,
            facecolors="none",
            edgecolors="tab:red",
            s=140,
            linewidths=1.5,
            label="reference",
            depthshade=False,
        )
        heights = [anchors[:, 2], np.atleast_1d(position[2]), np.atleast_1d(reference_position[2])]
        if path is not None:
            heights.append(path[:, 2])
        ax.set_xlim(ws.x_min, ws.x_max)
        ax.set_ylim(ws.y_min, ws.y_max)
        ax.set_zlim(*self._z_limits(*heights))
        for axis, name in ((ax.xaxis, "x (m)"), (ax.yaxis, "y (m)"), (ax.zaxis, "z (m)")):
            axis.set_major_locator(MaxNLocator(4))
            axis.set_label_text(name, fontsize=LABEL_SIZE)
        ax.tick_params(labelsize=TICK_SIZE, pad=0)
        stamp = "" if time is None else f"t = {time:.2f} s   "
        tension_text = ", ".join(f"{t:.1f}" for t in tensions)
        self._title.set_text(f"{stamp}tensions {tension_text} N")
        if self._legend is not None:
            self._legend.remove()
        handles, labels = ax.get_legend_handles_labels()
        self._legend = self.fig.legend(
            handles, labels, loc="upper left", bbox_to_anchor=(0.0, 0.92), fontsize=TICK_SIZE, framealpha=0.8
        )
        self.fig.canvas.draw()
        frame = np.asarray(self.fig.canvas.buffer_rgba())[..., :3].copy()  # type: ignore[attr-defined]
        if self.human:
            self._plt.pause(0.001)
        return frame

    def close(self) -> None:
        """Release the renderer."""
        if self.human:
            self._plt.close(self.fig)
