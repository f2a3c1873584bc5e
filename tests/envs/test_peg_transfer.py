"""PegTransfer task mechanics: scene, actions, workspace, grasp rule, determinism, resets."""

from __future__ import annotations

import inspect
import math

import numpy as np
import pybullet as p
import pytest

from s2hwm.envs import scene
from s2hwm.envs.oracle import Oracle
from s2hwm.envs.peg_transfer import SETTINGS, PegTransferEnv
from s2hwm.envs.tool import CLIP_HIGH, CLIP_LOW, INITIAL_TIP, PIVOT_OFFSET, WORKSPACE_HIGH


def test_settings_table():
    assert (SETTINGS["single"].transfers, SETTINGS["single"].max_steps) == (1, 300)
    assert (SETTINGS["repeat"].transfers, SETTINGS["repeat"].max_steps) == (2, 800)
    assert SETTINGS["perturb"].drop and not SETTINGS["repeat"].drop


def test_scene_layout():
    env = PegTransferEnv(obs="state", random_start=False)
    _, info = env.reset(seed=4)
    assert len(env.pegs) == 12 and len(env.blocks) == 4
    assert 0 <= info["goal_peg"] <= 5
    assert sorted(set(env.block_pegs)) == sorted(env.block_pegs)
    assert all(6 <= k <= 11 for k in env.block_pegs)
    for block, peg in zip(env.blocks, env.block_pegs):
        pos, orn = p.getBasePositionAndOrientation(block, physicsClientId=env.client)
        assert np.hypot(*(np.array(pos[:2]) - scene.PEG_XY[peg])) < 0.005  # settled on peg
        assert abs(pos[2] - scene.BLOCK_REST_Z) < 0.005
        yaw = p.getEulerFromQuaternion(orn)[2]
        assert abs(yaw) <= math.radians(30) + 1e-3
    np.testing.assert_allclose(env.tip_pos, INITIAL_TIP, atol=1e-3)
    assert env.jaw_open
    env.close()


def test_block_geometry_has_a_hole():
    pieces = scene.block_pieces()
    assert len(pieces) == 6
    for poly in pieces:  # every piece lies outside the hexagonal hole's inscribed circle
        assert np.min(np.linalg.norm(poly, axis=1)) >= scene.HOLE_R * math.cos(math.pi / 6) - 1e-9
        assert np.max(np.linalg.norm(poly, axis=1)) <= scene.BLOCK_R + 1e-9


def test_reset_repositions_without_reloading(state_env):
    env = state_env
    n_bodies = p.getNumBodies(physicsClientId=env.client)
    ids = list(env.blocks)
    env.reset(seed=1)
    env.reset(seed=2)
    assert p.getNumBodies(physicsClientId=env.client) == n_bodies
    assert env.blocks == ids


@pytest.mark.parametrize(
    ("action", "axis", "sign"),
    [(0, 0, -1), (1, 0, 1), (2, 1, -1), (3, 1, 1), (4, 2, -1), (5, 2, 1)],
)
def test_discrete_moves_one_axis_by_0p01(action, axis, sign):
    env = PegTransferEnv(obs="state")
    env.reset(seed=0)
    env.tool.reset(np.array([2.75, 0.0, 3.65]), 0.0, jaw_open=True)
    env._read_state()
    before = env.tip_pos.copy()
    env.step(action)
    delta = env.tool.target - before  # the command is the measured pose plus the step
    expected = np.zeros(3)
    expected[axis] = 0.01 * sign
    np.testing.assert_allclose(delta, expected, atol=1e-12)
    np.testing.assert_allclose(env.tip_pos, env.tool.target, atol=2e-3)  # the tool follows
    env.close()


def test_yaw_and_toggle():
    env = PegTransferEnv(obs="state", random_start=False)
    env.reset(seed=0)
    yaw0 = env.tip_yaw
    env.step(7)
    assert env.tool.yaw == pytest.approx(yaw0 + math.radians(4))
    assert env.tip_yaw == pytest.approx(yaw0 + math.radians(4), abs=1e-3)
    env.step(6)
    env.step(6)
    assert env.tip_yaw == pytest.approx(yaw0 - math.radians(4), abs=2e-3)
    assert env.jaw_open
    env.step(8)
    assert not env.jaw_open and env.tool.jaw_angle() < math.radians(2)
    env.step(0)  # the held jaw flag persists through motion actions
    assert not env.jaw_open
    env.step(8)
    assert env.jaw_open and env.tool.jaw_angle() > math.radians(18)


def test_workspace_clipping():
    env = PegTransferEnv(obs="state", random_start=False)
    env.reset(seed=0)  # the pivot starts at (x_min, y_max, z_max)
    for _ in range(3):  # SurRoL's margins: 0.02 beyond x_min and y_max, 0.08 above z_max
        for a in (0, 3, 5):
            env.step(a)
    pivot = env.tool.target + PIVOT_OFFSET
    np.testing.assert_allclose(pivot[:2], [CLIP_LOW[0], CLIP_HIGH[1]], atol=1e-9)
    assert pivot[2] == pytest.approx(WORKSPACE_HIGH[2] + 0.03)
    for _ in range(10):
        env.step(5)
    assert env.tool.target[2] + PIVOT_OFFSET[2] == pytest.approx(CLIP_HIGH[2])
    env.close()


def test_continuous_action_scale():
    env = PegTransferEnv(obs="state", action_mode="continuous")
    env.reset(seed=0)
    before, yaw0 = env.tip_pos.copy(), env.tip_yaw
    env.step(np.array([1.0, -1.0, -1.0, 0.5, 1.0], np.float32))
    np.testing.assert_allclose(env.tool.target - before, [0.05, -0.05, -0.05])
    assert env.tool.yaw == pytest.approx(yaw0 + math.radians(10))
    env.step(np.array([0, 0, 0, 0, -0.1], np.float32))
    assert not env.jaw_open
    env.close()


def test_closing_in_the_air_does_not_grasp(state_env):
    env = state_env
    env.reset(seed=0)
    _, _, _, _, info = env.step(8)
    assert not info["grasped"] and not env.activated


def _oracle_until(env, oracle, predicate, limit=400):
    for _ in range(limit):
        out = env.step(oracle.act())
        if predicate(out[4]):
            return out
        assert not (out[2] or out[3])
    raise AssertionError("condition not reached")


def test_grasp_rule_lift_and_release():
    env = PegTransferEnv(obs="state")
    oracle = Oracle(env)
    env.reset(seed=1)
    _oracle_until(env, oracle, lambda info: info["grasped"])
    # Activated by closing with both jaws on the block; the fixed constraint appears only
    # once friction has lifted the block above SurRoL's height.
    assert all(env._jaw_contacts())
    assert env._grasp_cid is None
    z0 = env.block_pos[2]
    for _ in range(10):
        env.step(5)
    assert env._grasp_cid is not None and env.block_pos[2] > z0 + 0.06
    # Opening releases: the block falls back onto its peg.
    env.step(8)
    assert not env.held and env._grasp_cid is None
    for _ in range(5):
        env.step(5)
    assert env.block_pos[2] < z0 + 0.01
    env.close()


def test_success_reward_and_termination():
    env = PegTransferEnv(obs="state")
    oracle = Oracle(env)
    env.reset(seed=2)
    rewards, infos = [], []
    while True:
        _, r, term, trunc, info = env.step(oracle.act())
        rewards.append(r)
        infos.append(info)
        if term or trunc:
            break
    assert term and not trunc and info["is_success"] and info["transfers_done"] == 1
    assert sum(rewards) == 1.0 and rewards[-1] == 1.0
    assert not any(i["is_success"] for i in infos[:-1])
    d = env.block_pos - env.goal_position
    assert np.hypot(d[0], d[1]) < 0.025 and abs(d[2]) < 0.02 and not env.held
    env.close()


def test_truncation_at_step_limit():
    env = PegTransferEnv(obs="state", max_steps=5)
    env.reset(seed=0)
    flags = [env.step(5)[2:4] for _ in range(5)]
    assert flags[-1] == (False, True) and all(f == (False, False) for f in flags[:-1])


def _rollout(env, seed, steps):
    oracle = Oracle(env)
    obs, info = env.reset(seed=seed)
    out = [(obs, info)]
    for _ in range(steps):
        obs, r, term, trunc, info = env.step(oracle.act())
        out.append((obs, info, r))
        if term or trunc:
            break
    return out


def _assert_same(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x[0], y[0])
        assert x[1:] == y[1:]


def test_same_seed_same_episode_bit_for_bit():
    a, b = PegTransferEnv(obs="dsa4"), PegTransferEnv(obs="dsa4")
    _assert_same(_rollout(a, 11, 130), _rollout(b, 11, 130))  # fresh envs, through a grasp
    # The same seed sequence in two envs gives the same episodes.
    for seed in (5, 6):
        _assert_same(_rollout(a, seed, 40), _rollout(b, seed, 40))
    a.close()
    b.close()


def test_seed_changes_the_episode(state_env):
    o1, _ = state_env.reset(seed=0)
    o2, _ = state_env.reset(seed=1)
    assert not np.array_equal(o1, o2)


def test_randomize_is_seeded_and_off_by_default():
    a = PegTransferEnv(obs="dsa4", randomize=True)
    b = PegTransferEnv(obs="dsa4", randomize=True)
    c = PegTransferEnv(obs="dsa4")
    oa, ob, oc = a.reset(seed=3)[0], b.reset(seed=3)[0], c.reset(seed=3)[0]
    np.testing.assert_array_equal(oa, ob)
    assert not np.array_equal(oa, oc)
    np.testing.assert_array_equal(a.step(1)[0], b.step(1)[0])
    for env in (a, b, c):
        env.close()


def test_gas_options_are_off_by_default_and_work():
    env = PegTransferEnv(obs="state", virtual_clutch=3, action_noise=0.04, shaping=True)
    params = inspect.signature(PegTransferEnv).parameters
    for name, off in (("randomize", False), ("shaping", False), ("virtual_clutch", 0)):
        assert params[name].default == off
    assert params["action_noise"].default == 0.0
    env.reset(seed=0)
    start = env.tip_pos.copy()
    for _ in range(3):  # clutched: motion and toggle ignored
        _, r, *_ = env.step(8)
        assert env.jaw_open
    np.testing.assert_allclose(env.tip_pos, start, atol=1e-3)
    start = env.tip_pos.copy()
    assert r < 0  # shaping: step cost
    env.step(1)
    dx = env.tool.target[0] - start[0]
    assert dx != pytest.approx(0.01, abs=1e-9) and abs(dx - 0.01) <= 0.04 * 0.05 + 1e-9
    env.close()
