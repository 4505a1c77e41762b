"""The rendered frame: readable, with a time stamp, a tension scale, the reference visible over the mass."""

from __future__ import annotations

import numpy as np

from cspr_gym.params import RobotParams
from cspr_gym.references import make_reference
from cspr_gym.render import Renderer


def _frame(renderer: Renderer, tensions: list[float], time: float | None = 1.5) -> np.ndarray:
    ref = make_reference("circle")
    position = np.array([0.0, 0.4, -0.5])
    return renderer.draw(
        position=position,
        tensions=np.array(tensions),
        path=ref.path.vertices,
        reference_position=position.copy(),
        trace=np.stack([position, position + 0.01]),
        time=time,
    )


def test_frame_has_stamp_scale_and_a_view_that_fits_the_path() -> None:
    params = RobotParams()
    renderer = Renderer(params)
    frame = _frame(renderer, [20.0, 30.0, 40.0])
    assert frame.shape == (480, 480, 3) and frame.dtype == np.uint8
    assert renderer._title.get_text().startswith("t = 1.50 s")
    colorbar_ticks = renderer.fig.axes[1].get_yticks()
    assert colorbar_ticks[0] == params.tension_min and colorbar_ticks[-1] == params.tension_max
    low, high = renderer.ax.get_zlim()
    assert -0.5 - 0.3 < low < -0.5 and high > 0.0  # the circle at z = -0.5 m fills the view, not -2.5 m
    for axis in (renderer.ax.xaxis, renderer.ax.yaxis, renderer.ax.zaxis):
        assert len(axis.get_major_locator().tick_values(*axis.get_view_interval())) <= 6


def test_reference_drawn_over_the_mass_and_red_cable_explained() -> None:
    renderer = Renderer(RobotParams())
    _frame(renderer, [3.0, 30.0, 40.0])
    labels = [t.get_text() for t in renderer._legend.get_texts()]
    assert labels.index("reference") > labels.index("mass")  # drawn later: on top
    assert "cable outside [T_min, T_max]" in labels
    _frame(renderer, [20.0, 30.0, 40.0])  # a second frame replaces the legend instead of stacking one
    assert len(renderer.fig.legends) == 1
    assert "cable outside [T_min, T_max]" not in [t.get_text() for t in renderer._legend.get_texts()]
