"""The rendered frame: readable, with a time stamp, a tension scale, the reference visible over the mass."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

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


@pytest.mark.slow
def test_record_video_plays_in_real_time(tmp_path: Path) -> None:
    """Gymnasium's RecordVideo at the env's render_fps: a 3 s episode makes a 3 s video."""
    pytest.importorskip("moviepy")
    import gymnasium as gym

    import cspr_gym  # noqa: F401

    env = gym.make("CSPR-v0", reference="hold", frame_skip=20, render_mode="rgb_array")  # 40 ms steps
    videos = tmp_path / "videos"
    env = gym.wrappers.RecordVideo(env, str(videos), episode_trigger=lambda episode: episode == 0)
    env.reset(seed=0)
    hold = np.asarray(env.unwrapped.reference.initial_position)  # type: ignore[attr-defined]
    from cspr_gym.physics import holding_torques

    torques = holding_torques(hold, env.unwrapped.params).astype(np.float32)  # type: ignore[attr-defined]
    steps = 0
    while True:
        _, _, terminated, truncated, _ = env.step(torques)
        steps += 1
        if terminated or truncated:
            break
    env.close()
    (video,) = videos.glob("*.mp4")
    from moviepy import VideoFileClip

    with VideoFileClip(str(video)) as clip:
        assert clip.fps == pytest.approx(25.0)
        assert clip.duration == pytest.approx(3.0, abs=0.1)  # the hold path's 3 s
    assert steps == 75
