"""Demo video frames: layout, annotations, and a short oracle episode."""

import numpy as np
import pytest

from s2hwm.analysis import demo_video
from s2hwm.cli import main


def _inputs():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (64, 64, 3), dtype=np.uint8)
    dsa4 = rng.integers(0, 255, (4, 64, 64), dtype=np.uint8)
    return rgb, dsa4


def test_frame_layout_and_boundary_border():
    rgb, dsa4 = _inputs()
    plain = demo_video.compose_frame(rgb, dsa4, step=3, phase="grasp-lift", code=7, gates_open=2)
    marked = demo_video.compose_frame(rgb, dsa4, step=3, boundary=True)
    assert plain.shape == (demo_video.BANNER + demo_video.PANEL, 2 * demo_video.PANEL, 3)
    assert plain.dtype == np.uint8
    border = marked[demo_video.BANNER : demo_video.BANNER + 4, :, :]
    assert (border[..., 0] == 255).all() and (border[..., 1:] == 0).all()
    # The banner carries text: some non-black pixels.
    assert plain[: demo_video.BANNER].max() > 0


def test_dsa4_grid_keeps_channel_order():
    dsa4 = np.stack([np.full((64, 64), v, np.uint8) for v in (10, 60, 110, 160)])
    grid = demo_video.dsa4_grid(dsa4, size=128)
    assert grid[10, 10, 0] == 10 and grid[10, 100, 0] == 60
    assert grid[100, 10, 0] == 110 and grid[100, 100, 0] == 160


def test_bad_shapes_are_named():
    rgb, dsa4 = _inputs()
    with pytest.raises(ValueError, match=r"\[4, H, W\]"):
        demo_video.compose_frame(rgb, dsa4[:3], step=0)
    with pytest.raises(ValueError, match=r"\[H, W, 3\]"):
        demo_video.compose_frame(rgb[..., 0], dsa4, step=0)


def test_oracle_episode_frames():
    from s2hwm.envs import make_env

    env = make_env(setting="single", obs="state", max_steps=12)
    frames, summary = demo_video.record_episode(env, demo_video.oracle_actor(env), seed=0)
    env.close()
    assert summary["steps"] == 12 and len(frames) == 13
    assert len({f.shape for f in frames}) == 1


def test_demo_cli_rejects_bad_arguments(capsys):
    assert main(["demo", "--video", "x.mp4"]) == 2
    assert "exactly one of RUN_DIR or --oracle" in capsys.readouterr().err
    assert main(["demo", "--oracle", "--setting", "twice", "--video", "x.mp4"]) == 2
    assert "'twice'" in capsys.readouterr().err
