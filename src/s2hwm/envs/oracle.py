"""Scripted expert for PegTransfer acting only through the nine discrete actions.

It follows SurRoL's waypoints (above the block, down to the grasp point, close, lift, over the
goal peg with the block's offset, down, open), but re-plans every step from the simulator state
instead of fixing the waypoints at reset, so it also handles the second transfer of `repeat`
and re-grasps after the drop of `perturb`. One discrete action moves one axis by 0.01, so it
moves the axis with the largest remaining error first.
"""

from __future__ import annotations

import math

import numpy as np

from s2hwm.envs import scene
from s2hwm.envs.actions import TOGGLE
from s2hwm.envs.tool import WORKSPACE_HIGH, WORKSPACE_LOW, YAW_LIMIT

POS_TOL = 0.0051  # half a discrete step: a closer waypoint cannot be reached
YAW_TOL = math.radians(2.01)
SAFE_Z = scene.PEG_TOP + 0.03  # tip height whose open jaws clear the pegs and blocks
CARRY_Z = scene.BLOCK_REST_Z + 0.16  # carried block centre height that clears the pegs
RELEASE_DZ = 0.004
LOWERING_TOL = 0.01  # open the jaws this high above the resting height
SLIP_DZ = scene.BLOCK_HALF_H - scene.GRASP_DEPTH + 0.013  # tip this far above the block: slipped
OUTER_JAW_R = 0.045  # distance of the outer jaw from the block centre
CLEARANCE = 0.065  # keep the outer jaw this far from other blocks' centres


def _wrap_half_turn(a: float) -> float:
    """Wrap an angle to [-pi/2, pi/2): the jaws are symmetric under a half turn."""
    return (a + math.pi / 2) % math.pi - math.pi / 2


def _move(axis: int, err: float) -> int:
    return 2 * axis + (1 if err > 0 else 0)


class Oracle:
    """`act(env)` returns the next discrete action for the (unwrapped) PegTransferEnv."""

    def __init__(self, env):
        self.env = env.unwrapped
        self.reset()

    def reset(self) -> None:
        self._failed_closes = 0
        self._lowering = False
        self._last = None  # (action, tip position) of the previous call
        self._climb = False
        self._wall_penalty = np.zeros(3)

    def act(self) -> int:
        a = self._act()
        self._last = (a, self.env.tip_pos.copy())
        return a

    def _stalled(self, action: int) -> bool:
        """The previous step was `action` (a move along one axis) and the tip did not move
        along that axis: a jaw rests on a peg top or presses against a peg (or the block is
        stuck)."""
        e = self.env
        if self._last is None or self._last[0] != action or action >= 6:
            return False
        axis = action // 2
        return abs(e.tip_pos[axis] - self._last[1][axis]) < 0.003

    def grasp_plan(self) -> tuple[np.ndarray, float]:
        """Grasp point (world) and tool yaw for the best wall of the target block."""
        e = self.env
        points, normals = scene.grasp_points(e.block_pos, e.block_orn)
        others = [e.body_position(b)[:2] for b in e.blocks if b != e.target]
        best, best_cost = None, math.inf
        for k, (pt, n) in enumerate(zip(points, normals)):
            yaw = _wrap_half_turn(math.atan2(n[1], n[0]) - math.pi / 2)
            if abs(yaw) > YAW_LIMIT:
                continue
            outer = e.block_pos[:2] + OUTER_JAW_R * n[:2] / max(np.linalg.norm(n[:2]), 1e-9)
            near = min((np.linalg.norm(outer - o) for o in others), default=1.0)
            outside = np.any(pt < WORKSPACE_LOW - 0.002) or np.any(pt > WORKSPACE_HIGH + 0.002)
            cost = abs(yaw - e.tip_yaw) + (10.0 if near < CLEARANCE else 0.0) + 2 * abs(n[2])
            cost += self._wall_penalty[k]
            cost += 100.0 if outside else 0.0
            if cost < best_cost:
                best, best_cost, self._best_wall = (pt, yaw), cost, k
        return best

    def _act(self) -> int:
        e = self.env
        tip = e.tip_pos
        if e.held:
            if not e.welded and (tip[2] - e.block_pos[2] > SLIP_DZ or self._stalled(5)):
                # Friction alone did not lift the block (it slipped out of the jaws before the
                # weld): open and grasp again, from another wall if there is one.
                self._failed_closes += 1
                self._wall_penalty[self._best_wall] += 1.0
                return TOGGLE
            self._failed_closes = 0
            err = np.max(np.abs(e.goal_position[:2] - e.block_pos[:2]))
            # Once lowering over the peg the block may shift a little in the jaws: accept that
            # (the hole leaves ~0.014 of clearance) instead of climbing back up.
            if err > (LOWERING_TOL if self._lowering else POS_TOL):
                self._lowering = False
                if e.block_pos[2] < CARRY_Z:
                    return 5
                d = e.goal_position[:2] - e.block_pos[:2]
                axis = int(np.argmax(np.abs(d)))
                return _move(axis, d[axis])
            if e.block_pos[2] > scene.BLOCK_REST_Z + RELEASE_DZ:
                self._lowering = True
                return 4
            return TOGGLE
        self._lowering = False
        if e.block_pos[2] > scene.BLOCK_REST_Z + 0.02 and e.jaw_open:
            # The block is falling (a drop) or has not settled: back off upwards and wait for
            # it to land instead of snatching it in the air.
            return 5
        if self._last is not None and self._last[0] < 4 and self._stalled(self._last[0]):
            # A sideways move did not move the tip: an open jaw presses against a peg or a
            # block wall. Climb clear of the pegs before aligning again.
            self._climb = True
        if self._climb and tip[2] < SAFE_Z:
            return 5
        self._climb = False
        if not e.jaw_open:
            if all(e._jaw_contacts()):
                # Both jaws on the block: the grasp activates before the next physics step;
                # start lifting (by friction until the weld).
                return 5
            # Closed without a grasp: open again (and go a little deeper next time).
            self._failed_closes = self._failed_closes + 1
            return TOGGLE
        if np.hypot(*(e.block_pos[:2] - e.goal_position[:2])) < 0.025:
            return 5  # released on the goal peg: back off upwards while it settles
        point, yaw = self.grasp_plan()
        err = point - tip
        if np.max(np.abs(err[:2])) > POS_TOL:
            if tip[2] < SAFE_Z and np.max(np.abs(err[:2])) > 0.03:
                return 5
            dyaw = yaw - e.tip_yaw
            if abs(dyaw) > YAW_TOL and tip[2] >= SAFE_Z:
                return 7 if dyaw > 0 else 6
            axis = int(np.argmax(np.abs(err[:2])))
            return _move(axis, err[axis])
        dyaw = yaw - e.tip_yaw
        if abs(dyaw) > YAW_TOL:
            return 7 if dyaw > 0 else 6
        depth = 0.005 * min(self._failed_closes, 2)
        if err[2] < -POS_TOL + depth:
            if self._stalled(4) and err[2] < -0.02:
                # A jaw landed on the peg top: try another wall (or this one again, realigned).
                self._wall_penalty[self._best_wall] += 1.0
                return 5
            return 4
        return TOGGLE


def run_episode(env, oracle: Oracle | None = None, seed: int | None = None, on_step=None):
    """Roll out one oracle episode; returns (success, steps, infos)."""
    oracle = oracle or Oracle(env)
    oracle.reset()
    _, info = env.reset(seed=seed)
    infos = [info]
    steps = 0
    while True:
        obs, _, terminated, truncated, info = env.step(oracle.act())
        steps += 1
        infos.append(info)
        if on_step is not None:
            on_step(obs, info)
        if terminated or truncated:
            return bool(info["is_success"]), steps, infos
