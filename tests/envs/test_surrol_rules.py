"""SurRoL's (and GAS's) rules that make PegTransfer as hard as theirs: the grasp weld, a solid
tool, commands from the measured pose, the goal marker, the render-resolution image noise."""

from __future__ import annotations

import math

import numpy as np
import pybullet as p

from s2hwm.envs import dsa, scene
from s2hwm.envs.oracle import Oracle
from s2hwm.envs.peg_transfer import WELD_Z, PegTransferEnv

JAW_BELOW_TIP = 0.01  # closed jaws end this far below the tip


def _until_held(env, oracle, limit=300):
    for _ in range(limit):
        env.step(oracle.act())
        if env.held:
            return
    raise AssertionError("no grasp")


def test_no_weld_before_surrol_lift_condition():
    env = PegTransferEnv(obs="state")
    oracle = Oracle(env)
    env.reset(seed=1)
    _until_held(env, oracle)
    assert not env.welded
    heights = []
    for _ in range(12):
        env.step(5)  # z+: friction alone lifts the block
        heights.append((env.block_pos[2], env.welded))
        if env.welded:
            break
    assert env.welded, heights
    # Welded only above SurRoL's height (goal z + 0.01 x S), several steps into the lift.
    assert all(z > WELD_Z for z, welded in heights if welded), heights
    assert len(heights) >= 5 and not any(w for _, w in heights[:-1]), heights
    env.close()


def test_tilted_block_is_not_welded(monkeypatch):
    env = PegTransferEnv(obs="state")
    env.reset(seed=0)
    # An activated grasp with both jaws on a block raised above the weld height but tilted by
    # 23 degrees (as open jaws can tip it): no weld.
    monkeypatch.setattr(env, "_jaw_contacts", lambda: (True, True))
    env.jaw_open = False
    env.activated = True
    tilt = p.getQuaternionFromEuler((math.radians(23), 0, 0))
    x, y = scene.PEG_XY[env.block_pegs[0]]
    p.resetBasePositionAndOrientation(
        env.target, (x, y, WELD_Z + 0.02), tilt, physicsClientId=env.client
    )
    env._read_state()
    env._update_grasp()
    assert not env.welded
    # Upright at the same height it is welded.
    p.resetBasePositionAndOrientation(
        env.target, (x, y, WELD_Z + 0.02), (0, 0, 0, 1), physicsClientId=env.client
    )
    env._read_state()
    env._update_grasp()
    assert env.welded
    env.close()


def _place_tool(env, xy, z, jaw_open):
    env.tool.reset(np.array([xy[0], xy[1], z]), 0.0, jaw_open=jaw_open)
    env.jaw_open = jaw_open
    env._read_state()


def test_tool_stops_on_the_board():
    env = PegTransferEnv(obs="state", random_start=False)
    env.reset(seed=0)
    _place_tool(env, (2.93, 0.0), 3.55, jaw_open=False)  # over bare board, no peg near
    for _ in range(30):
        env.step(4)
    assert env.tip_pos[2] - JAW_BELOW_TIP > scene.BOARD_TOP - 0.004, env.tip_pos
    env.close()


def test_tool_stops_on_a_peg():
    env = PegTransferEnv(obs="state", random_start=False)
    env.reset(seed=0)
    free = next(k for k in range(6) if k not in env.block_pegs)
    _place_tool(env, scene.PEG_XY[free], scene.PEG_TOP + 0.06, jaw_open=False)
    for _ in range(15):
        env.step(4)  # closed jaws straight down onto the peg top
    assert env.tip_pos[2] - JAW_BELOW_TIP > scene.PEG_TOP - 0.004, env.tip_pos
    env.close()


def test_command_follows_the_measured_pose():
    env = PegTransferEnv(obs="state", random_start=False)
    env.reset(seed=0)
    _place_tool(env, (2.93, 0.0), 3.55, jaw_open=False)
    for _ in range(30):
        env.step(4)  # pressing on the board
    # No wind-up: the command is one step from the measured tip, not 30 steps below it.
    assert abs(env.tool.target[2] - env.tip_pos[2]) <= 0.0101
    env.step(5)
    assert env.tip_pos[2] - JAW_BELOW_TIP > scene.BOARD_TOP + 0.004  # one z+ lifts it off
    env.close()


def _red_pixels(img):
    r, g, b = (img[..., i].astype(int) for i in range(3))
    return (r > 180) & (g < 60) & (b < 60)


def test_goal_marker_in_rgb_not_in_dsa4():
    env = PegTransferEnv(obs="dsa4", random_start=False)
    env.reset(seed=0)
    goal = np.array([*scene.PEG_XY[env.goal_peg], scene.PEG_Z])
    ndc, _ = env.camera.project(goal[None])
    row, col = env.camera.ndc_to_pixel(ndc)[0] * 4  # 256 x 256 view
    with_marker, without = env.render_rgb(256), env.camera.render(size=256)[0]
    near = np.zeros((256, 256), bool)
    near[int(row) - 8 : int(row) + 9, int(col) - 8 : int(col) + 9] = True
    added = _red_pixels(with_marker) & ~_red_pixels(without)
    assert added[near].sum() >= 10 and added[~near].sum() == 0
    # DSA4 does not see it (GAS's DSA has no goal marker).
    obs = env.dsa4()
    env.render_rgb(64)
    np.testing.assert_array_equal(env.dsa4(), obs)
    assert env.step(1)[0].shape == (4, 64, 64)
    rgb_env = PegTransferEnv(obs="rgb", random_start=False)
    rgb_obs, _ = rgb_env.reset(seed=0)
    assert _red_pixels(rgb_obs.transpose(1, 2, 0)).sum() >= 1
    rgb_env.close()
    env.close()


def test_marker_would_change_dsa4_if_not_parked():
    """The parking matters: with the marker left at the goal, the global depth sees it."""
    env = PegTransferEnv(obs="dsa4", random_start=False)
    env.reset(seed=0)
    clean = env.dsa4()
    env.show_goal_marker(True)
    _, depth, _ = env.camera.render()
    env.show_goal_marker(False)
    _, depth0, _ = env.camera.render()
    assert (depth != depth0).any() and clean.shape == (4, 64, 64)
    env.close()


def test_image_noise_at_render_resolution():
    noisy = PegTransferEnv(obs="dsa4", randomize=True)
    noisy.reset(seed=5)
    oracle = Oracle(noisy)
    info = {"phase": ""}
    while info["phase"] != "approach-grasp":  # the tool near the block: non-empty masks
        obs, _, _, _, info = noisy.step(oracle.act())
    ref = noisy.dsa4()  # the same camera and depth windows, without the noise
    fp = ref[2] > 0
    grown = fp.copy()
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            grown |= np.roll(np.roll(fp, dr, 0), dc, 1)
    assert fp.sum() > 20
    # Noise is added before the masks are applied and the images are area-downsampled: no
    # full-value specks outside the gripper and block (the old 64 x 64 salt and pepper put
    # hundreds of 255s into the mask channel), but the depth is perturbed inside them.
    assert (obs[2][~grown] == 0).all()
    assert (obs[1][~grown] == 0).all()
    assert not np.array_equal(obs[3], ref[3])
    assert (obs[3] == 255).sum() <= (ref[3] == 255).sum() + 5
    assert dsa.NOISE_RENDER_SCALE * 64 >= 192
    noisy.close()


def test_image_noise_can_stay_on_in_evaluation():
    """GAS keeps its image noise in evaluation: image_noise=True without the randomisation."""
    plain = PegTransferEnv(obs="dsa4")
    kept = PegTransferEnv(obs="dsa4", image_noise=True)
    off = PegTransferEnv(obs="dsa4", randomize=True, image_noise=False)
    assert not plain.image_noise and kept.image_noise and not off.image_noise
    assert PegTransferEnv(obs="state", randomize=True).image_noise  # follows randomize
    a, _ = plain.reset(seed=2)
    b, _ = kept.reset(seed=2)
    # Same camera (no jitter): the spotlight channel is equal, the noisy channels differ.
    np.testing.assert_array_equal(a[0], b[0])
    assert not np.array_equal(a[3], b[3])
    np.testing.assert_array_equal(kept.dsa4()[3], a[3])  # without noise it is the plain view
    c, _ = off.reset(seed=2)
    np.testing.assert_array_equal(off.dsa4(), c)  # randomised camera, no noise
    for env in (plain, kept, off):
        env.close()
