"""Action interfaces: SurRoL's continuous 5-D action and GAS's nine-way discrete interface.

Continuous (SurRoL): Box(-1, 1, (5,)) = [dx, dy, dz, dyaw, jaw] in the world frame; the tip
moves by up to POS_STEP per axis and the yaw by up to YAW_STEP per step; jaw < 0 closes (and
tries to grasp), jaw >= 0 opens (and releases).

Discrete (GAS): 0 x-, 1 x+, 2 y-, 3 y+, 4 z-, 5 z+, 6 yaw-, 7 yaw+, 8 gripper toggle. Each moves
one dimension by DISCRETE_FRACTION of the continuous step (0.01 world units = 2 mm unscaled,
4 deg of yaw); the toggle flips a held jaw flag, and every step sends that flag as the jaw
command together with the motion. Episodes start with the jaw open.
"""

from __future__ import annotations

import math

import numpy as np
from gymnasium import spaces

from s2hwm.envs.scene import SCALE

POS_STEP = 0.01 * SCALE  # world units per unit action (1 cm unscaled)
YAW_STEP = math.radians(20.0)  # SurRoL-v2's yaw scale; x 0.2 = GAS's 4 deg
DISCRETE_FRACTION = 0.2
ACTION_NAMES = ("x-", "x+", "y-", "y+", "z-", "z+", "yaw-", "yaw+", "toggle")
TOGGLE = 8
ACTION_MODES = ("discrete", "continuous")


def action_space(mode: str) -> spaces.Space:
    if mode == "discrete":
        return spaces.Discrete(len(ACTION_NAMES))
    if mode == "continuous":
        return spaces.Box(-1.0, 1.0, shape=(5,), dtype=np.float32)
    raise ValueError(f"unknown action_mode {mode!r}; allowed: {', '.join(ACTION_MODES)}")


def check_action(action, space: spaces.Space):
    """Validate an action; return it as int (discrete) or float64 [5] (continuous)."""
    if isinstance(space, spaces.Discrete):
        if isinstance(action, bool | np.bool_) or not (
            isinstance(action, int | np.integer)
            or (isinstance(action, np.ndarray) and action.shape == () and action.dtype.kind in "iu")
        ):
            raise ValueError(
                f"action {action!r} (type {type(action).__name__}) is not an integer; "
                f"allowed: an int in [0, {space.n - 1}] ({', '.join(ACTION_NAMES)})"
            )
        a = int(action)
        if not 0 <= a < space.n:
            raise ValueError(
                f"action {a} is outside Discrete({space.n}); allowed: 0..{space.n - 1}"
            )
        return a
    arr = np.asarray(action)
    if arr.dtype.kind not in "fiu":
        raise ValueError(f"action dtype {arr.dtype} is not numeric; allowed: float32 array (5,)")
    if arr.shape != space.shape:
        raise ValueError(f"action shape {arr.shape} is wrong; allowed: {space.shape} in [-1, 1]")
    arr = arr.astype(np.float64)
    if not np.all(np.isfinite(arr)) or np.any(np.abs(arr) > 1.0 + 1e-6):
        raise ValueError(f"action {arr.tolist()} is outside Box(-1, 1, (5,)); allowed: [-1, 1]")
    return np.clip(arr, -1.0, 1.0)


def discrete_to_continuous(action: int, jaw_open: bool) -> tuple[np.ndarray, bool]:
    """One discrete action and the held jaw flag -> (5-D continuous action, new jaw flag)."""
    vec = np.zeros(5)
    if action == TOGGLE:
        jaw_open = not jaw_open
    else:
        axis, sign = divmod(action, 2)
        vec[axis] = DISCRETE_FRACTION * (1.0 if sign else -1.0)
    vec[4] = 1.0 if jaw_open else -1.0
    return vec, jaw_open
