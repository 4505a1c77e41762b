"""Matplotlib 3-D view of the robot: anchors, cables coloured by tension, mass, reference, trace."""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from cspr_gym.params import RobotParams


class Renderer:
    """Draws one frame per call; ``human=True`` opens a window, otherwise renders off-screen."""

    def __init__(self, params: RobotParams, human: bool = False, size_px: int = 480) -> None:
        import matplotlib

        if not human:
            matplotlib.use("Agg", force=False)
        import matplotlib.pyplot as plt
        from matplotlib.backends.backend_agg import FigureCanvasAgg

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
        self.ax: Any = self.fig.add_subplot(projection="3d")
        self.cmap = matplotlib.colormaps["viridis"]

    def draw(
        self,
        position: NDArray[np.float64],
        tensions: NDArray[np.float64],
        path: NDArray[np.float64] | None,
        reference_position: NDArray[np.float64],
        trace: NDArray[np.float64],
    ) -> NDArray[np.uint8]:
        """Draw one frame; returns it as an RGB array."""
        ax = self.ax
        ax.cla()
        anchors = self.params.anchor_array
        ws = self.params.workspace
        t_min, t_max = self.params.tension_min, self.params.tension_max
        ax.scatter(*anchors.T, color="black", marker="^", s=30, label="anchors")
        for i in range(3):
            frac = float(np.clip((tensions[i] - t_min) / (t_max - t_min), 0.0, 1.0))
            colour = "red" if tensions[i] < t_min or tensions[i] > t_max else self.cmap(frac)
            seg = np.stack([anchors[i], position])
            ax.plot(*seg.T, color=colour, lw=2)
        if path is not None and len(path) > 1:
            ax.plot(*path.T, color="grey", lw=1, ls="--", label="reference path")
        if len(trace) > 1:
            ax.plot(*trace.T, color="tab:orange", lw=1, label="trace")
        ax.scatter(*reference_position, color="tab:green", s=20, label="reference")
        ax.scatter(*position, color="tab:blue", s=60, label="mass")
        ax.set_xlim(ws.x_min, ws.x_max)
        ax.set_ylim(ws.y_min, ws.y_max)
        ax.set_zlim(min(ws.z_min, float(position[2]) - 0.1) if np.isfinite(position[2]) else ws.z_min, 0.05)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_zlabel("z (m)")
        ax.set_title("cables: tension from T_min (dark) to T_max (yellow); red outside the bounds", fontsize=7)
        ax.legend(loc="upper left", fontsize=6)
        self.fig.canvas.draw()
        frame = np.asarray(self.fig.canvas.buffer_rgba())[..., :3].copy()  # type: ignore[attr-defined]
        if self.human:
            self._plt.pause(0.001)
        return frame

    def close(self) -> None:
        """Release the renderer."""
        if self.human:
            self._plt.close(self.fig)
