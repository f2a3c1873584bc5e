"""DSA4-depth channels (docs/design.md §1) and the RGB view."""

from __future__ import annotations

import numpy as np
import pytest

from s2hwm.envs import dsa
from s2hwm.envs.observations import WS_CORNERS
from s2hwm.envs.oracle import Oracle
from s2hwm.envs.peg_transfer import PegTransferEnv


@pytest.fixture(scope="module")
def near_block():
    """A dsa4 env with the oracle's tool just above the target block."""
    env = PegTransferEnv(obs="dsa4")
    oracle = Oracle(env)
    obs, info = env.reset(seed=7)
    while info["phase"] != "approach-grasp":
        obs, _, _, _, info = env.step(oracle.act())
    yield env, obs
    env.close()


def test_observation_space(dsa_env):
    obs, _ = dsa_env.reset(seed=0)
    assert obs.shape == (4, 64, 64) and obs.dtype == np.uint8
    assert dsa_env.observation_space.contains(obs)


def _window_px(window_ndc):
    """Zoom window in global pixel coordinates: (row0, row1, col0, col1)."""
    n, half = 64, dsa.ZOOM_FRACTION
    col0 = (window_ndc[0] - half + 1) / 2 * n
    row0 = (1 - (window_ndc[1] + half)) / 2 * n
    side = dsa.ZOOM_FRACTION * n
    return row0, row0 + side, col0, col0 + side


def test_spotlight_channel(near_block):
    env, obs = near_block
    dbg = {}
    obs = env.dsa4(dbg)
    ch0 = obs[0]
    r0, r1, c0, c1 = _window_px(dbg["window"])
    tr, tc = dbg["tip_px"]
    assert r0 <= tr <= r1 and c0 <= tc <= c1  # the gripper tip lies inside the zoom window
    inside = ch0[int(r0) + 1 : int(r1) - 1, int(c0) + 1 : int(c1) - 1]
    assert inside.min() >= dsa.ZOOM_VALUE  # the window is painted
    # The tip's spotlight square is there (values summed where squares overlap).
    assert ch0[int(tr), int(tc)] >= dsa.ZOOM_VALUE + dsa.SPOT_VALUES["tip"]
    assert (ch0[-dsa.PATCH :, -dsa.PATCH :] == dsa.JAW_PATCH[True]).all()  # jaw open patch
    env.step(8)  # close the jaws
    assert (env.dsa4()[0][-dsa.PATCH :, -dsa.PATCH :] == dsa.JAW_PATCH[False]).all()
    env.step(8)


def test_zoomed_mask_ids(near_block):
    env, _ = near_block
    dbg = {}
    ch2 = env.dsa4(dbg)[2]
    values = set(np.unique(ch2).tolist())
    assert {0, dsa.MASK_VALUES["tip"], dsa.MASK_VALUES["block"]} <= values
    assert values <= {0, *dsa.MASK_VALUES.values()}
    # The tip mask sits near the zoom centre (the window is centred on the projected tip).
    rows, cols = np.nonzero(ch2 == dsa.MASK_VALUES["tip"])
    assert abs(rows.mean() - 32) < 16 and abs(cols.mean() - 32) < 16


def test_zoomed_depth_channel(near_block):
    env, _ = near_block
    dbg = {}
    ch1 = env.dsa4(dbg)[1]
    m = dbg["masks"]
    mask = m["tip"] | m["base"] | m["block"]
    assert mask.any()
    np.testing.assert_array_equal(ch1 > 0, mask)  # masked to gripper and target block
    lo, hi = dbg["zoom_range"]
    assert hi - lo == pytest.approx(dsa.ZOOM_DEPTH_WIDTH)
    d = dbg["zoom_depth"]
    inside = mask & (d > lo) & (d < hi)
    assert inside.sum() > 20
    expected = (hi - d[inside]) * 254 / (hi - lo) + 1
    assert np.abs(ch1[inside].astype(float) - expected).max() <= 1.0
    assert ch1[mask & (d >= hi)].max(initial=1) == 1  # beyond the window: clipped


def test_global_depth_channel(near_block):
    env, _ = near_block
    dbg = {}
    ch3 = env.dsa4(dbg)[3]
    lo, hi = dbg["global_range"]
    corners = WS_CORNERS
    d = env.camera.project(corners)[1]
    assert lo == pytest.approx(d.min()) and hi == pytest.approx(d.max())
    g = dbg["global_depth"]
    inside = (g > lo) & (g < hi)
    assert inside.mean() > 0.3  # the board and tools fill much of the view
    expected = (hi - g[inside]) * 255 / (hi - lo)
    assert np.abs(ch3[inside] - expected).max() <= 1.0
    assert (ch3[g >= hi] == 0).all()


def test_zoom_equals_crop_of_high_res_render(near_block):
    env, _ = near_block
    cam = env.camera
    ndc = cam.project(env.tip_pos[None])[0][0]
    _, _, zseg = cam.render_zoom(ndc)
    big = 640  # 0.3 x 640 = 192 = 3 x 64 pixels
    _, _, seg = cam.render(size=big, seg=True)
    win = cam.zoom_window(ndc)
    c0 = int(round((win[0] - dsa.ZOOM_FRACTION + 1) / 2 * big))
    r0 = int(round((1 - (win[1] + dsa.ZOOM_FRACTION)) / 2 * big))
    crop = seg[r0 : r0 + 192, c0 : c0 + 192][1::3, 1::3]
    assert crop.shape == (64, 64)
    assert (crop == zseg).mean() > 0.93


def test_rgb_observation():
    env = PegTransferEnv(obs="rgb")
    obs, _ = env.reset(seed=0)
    assert obs.shape == (3, 64, 64) and obs.dtype == np.uint8
    r, g, b = obs.astype(int)
    assert ((r > 150) & (g < 90) & (b < 90)).sum() > 3  # the red target block is visible
    assert (g > r + 30).mean() > 0.2  # the green board
    env.close()


def test_state_observation(state_env):
    obs, _ = state_env.reset(seed=0)
    assert obs.shape == (20,) and obs.dtype == np.float32
    assert np.all(np.isfinite(obs))
