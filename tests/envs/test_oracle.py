"""The scripted oracle: success rates per setting, phase order, and the perturb drop."""

from __future__ import annotations

import numpy as np
import pytest

from s2hwm.envs import scene
from s2hwm.envs.oracle import Oracle, run_episode
from s2hwm.envs.peg_transfer import PegTransferEnv
from s2hwm.envs.phases import PHASES

REQUIRED = {"single": 0.95, "repeat": 0.90, "perturb": 0.90}


def _phase_runs(infos):
    """Collapse per-step phase labels into runs: ['approach-source', 'approach-grasp', ...]."""
    runs = [infos[0]["phase"]]
    for info in infos[1:]:
        if info["phase"] != runs[-1]:
            runs.append(info["phase"])
    return runs


def _check_phase_order(infos):
    """Within each transfer the phases only move forward; a drop may send the block back
    to an approach phase (then it moves forward again)."""
    done = 0
    last = -1
    for info in infos:
        if info["transfers_done"] != done:
            done, last = info["transfers_done"], -1
        k = PHASES.index(info["phase"])
        if k < last:
            assert info["dropped"] and k <= PHASES.index("approach-grasp"), _phase_runs(infos)
        last = k
    return True


def _evaluate(setting, episodes, seed0=0):
    env = PegTransferEnv(setting=setting, obs="state")
    oracle = Oracle(env)
    results = []
    for i in range(episodes):
        ok, steps, infos = run_episode(env, oracle, seed=seed0 + i)
        results.append((ok, steps, infos))
    env.close()
    return results


@pytest.mark.parametrize("setting", ["single", "repeat", "perturb"])
def test_oracle_10_episodes(setting):
    results = _evaluate(setting, 10, seed0=1000)
    rate = np.mean([ok for ok, _, _ in results])
    assert rate >= REQUIRED[setting], rate
    for ok, _, infos in results:
        if ok:
            _check_phase_order(infos)
            runs = _phase_runs(infos)
            assert runs[0] == "approach-source" and runs[-1] == "release-stable"
            for phase in PHASES:
                assert phase in runs


@pytest.mark.slow
@pytest.mark.parametrize("setting", ["single", "repeat", "perturb"])
def test_oracle_50_episodes(setting):
    results = _evaluate(setting, 50)
    rate = np.mean([ok for ok, _, _ in results])
    print(setting, "success", rate, "mean steps", np.mean([s for _, s, _ in results]))
    assert rate >= REQUIRED[setting], rate
    for ok, _, infos in results:
        if ok:
            _check_phase_order(infos)


def test_perturb_really_drops_the_block():
    """The drop comes during the transfer: in the second transfer, while the welded block is
    carried with its bottom above the peg tops, over the board and with no peg under it (so
    it falls onto the board, not back down its source peg); then the oracle recovers."""
    env = PegTransferEnv(setting="perturb", obs="state")
    oracle = Oracle(env)
    env.reset(seed=3)
    heights, dropped_at, welded_before = [], None, False
    for t in range(800):
        welded_before = env.welded
        _, _, term, trunc, info = env.step(oracle.act())
        heights.append(env.block_pos[2])
        if info["dropped"] and dropped_at is None:
            dropped_at = t
            assert info["transfers_done"] == 1  # only in the second transfer
            assert welded_before  # it was being carried
            assert not info["grasped"] and env.jaw_open
            z_drop, xy_drop = env.block_pos[2], env.block_pos[:2].copy()
        if term or trunc:
            break
    assert dropped_at is not None and env.drop_step == dropped_at + 1
    assert z_drop - scene.BLOCK_HALF_H > scene.PEG_TOP  # cleared the pegs
    assert np.all(np.abs(xy_drop - np.array(scene.BOARD_CENTER[:2])) < scene.BOARD_HALF[:2])
    # No peg under the block (a peg this close would be under it at any yaw): not back onto
    # its source peg, not onto a peg top.
    assert np.min(np.linalg.norm(scene.PEG_XY - xy_drop, axis=1)) > (
        scene.BLOCK_R_IN + scene.PEG_RADIUS
    )
    # The block fell to the board within a few steps, and landed upright.
    assert min(heights[dropped_at : dropped_at + 5]) < scene.BLOCK_REST_Z + 0.005
    assert info["is_success"]  # and the oracle re-grasped it and finished
    env.close()


def test_repeat_draws_a_new_goal_after_the_first_transfer():
    env = PegTransferEnv(setting="repeat", obs="state")
    oracle = Oracle(env)
    _, info = env.reset(seed=4)
    goals = [info["goal_peg"]]
    rewards = 0.0
    while True:
        _, r, term, trunc, info = env.step(oracle.act())
        rewards += r
        if info["goal_peg"] != goals[-1]:
            goals.append(info["goal_peg"])
            assert info["transfers_done"] == 1 and r == 1.0 and not term
        if term or trunc:
            break
    assert len(goals) == 2 and all(0 <= g <= 5 for g in goals)
    assert rewards == 2.0 and info["is_success"] and info["transfers_done"] == 2
    env.close()
