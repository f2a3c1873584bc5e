"""Two tiny Gymnasium tasks for fast learning tests of the agents (no physics, no images).

Corridor: walk to the far end of a 1-D corridor (reward 1 there, then terminate).
KeyDoor: two stages on a 1-D corridor: first visit the key cell, then the door cell; reward 1
at the door with the key held. info["phase"] is "key" before the key is picked up, "door"
after, so hierarchical agents can be checked against the two stages.

Both have a scripted expert, `oracle_action()` (the protocol `train.prefill_oracle` uses for
any environment, see `s2hwm.training.prefill`).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces


def _check(action, n: int) -> int:
    if isinstance(action, bool | np.bool_) or not isinstance(action, int | np.integer):
        if not (
            isinstance(action, np.ndarray) and action.shape == () and action.dtype.kind in "iu"
        ):
            raise ValueError(f"action {action!r} is not an integer; allowed: 0..{n - 1}")
    a = int(action)
    if not 0 <= a < n:
        raise ValueError(f"action {a} is outside Discrete({n}); allowed: 0..{n - 1}")
    return a


class Corridor(gym.Env):
    """Cells 0..length-1, start at 0; actions 0 left, 1 stay, 2 right.

    Observation: float32 one-hot of the position. Reward 1 on reaching the last cell
    (terminated); truncated after 4 x length steps.
    """

    metadata = {"render_modes": []}

    def __init__(self, length: int = 7, max_steps: int | None = None):
        if length < 2:
            raise ValueError(f"length {length} too small; allowed: >= 2")
        self.length = int(length)
        self.max_steps = int(max_steps or 4 * length)
        self.observation_space = spaces.Box(0.0, 1.0, (self.length,), np.float32)
        self.action_space = spaces.Discrete(3)
        self.pos = 0
        self.t = 0

    def _obs(self) -> np.ndarray:
        o = np.zeros(self.length, np.float32)
        o[self.pos] = 1.0
        return o

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.pos, self.t = 0, 0
        return self._obs(), {"phase": "goal", "is_success": False}

    def step(self, action):
        a = _check(action, 3)
        self.pos = int(np.clip(self.pos + a - 1, 0, self.length - 1))
        self.t += 1
        done = self.pos == self.length - 1
        return (
            self._obs(),
            1.0 if done else 0.0,
            done,
            (not done) and self.t >= self.max_steps,
            {"phase": "goal", "is_success": done},
        )

    def oracle_action(self) -> int:
        """The scripted expert's next action: always right."""
        return 2


class KeyDoor(gym.Env):
    """1-D corridor with the key at cell `key` and the door at cell `door` (default: the last).

    Actions 0 left, 1 right. Observation: float32 [one-hot position (length), key flag].
    Reward 1 (terminated) on the door cell with the key; a visit without the key is an
    ordinary step. Truncated after 4 x length steps. By default the key is at cell 0 and the
    start at cell 2, so the agent must first walk away from the door. With the key beyond the
    door (e.g. start 0, door 2, key 7) the way to the key passes the door without it, so what
    happens at the door depends on the stage even in the agent's own successful episodes.
    With `hide_key=True` the key flag is always 0: the stage is held only in memory (the
    learning test's and the event study's hidden-key variant, `s2hwm events`).
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        length: int = 6,
        key: int = 0,
        start: int = 2,
        max_steps: int | None = None,
        door: int | None = None,
        hide_key: bool = False,
    ):
        door = length - 1 if door is None else door
        if (
            length < 3
            or not (0 <= door < length)
            or not (0 <= key < length)
            or not (0 <= start < length)
            or door in (key, start)
        ):
            raise ValueError(
                f"bad KeyDoor layout (length={length}, key={key}, start={start}, door={door}); "
                "allowed: length >= 3, key, start and door in 0..length-1, the door on neither "
                "the key nor the start"
            )
        self.length, self.key, self.start, self.door = int(length), int(key), int(start), door
        self.hide_key = bool(hide_key)
        self.max_steps = int(max_steps or 4 * length)
        self.observation_space = spaces.Box(0.0, 1.0, (self.length + 1,), np.float32)
        self.action_space = spaces.Discrete(2)
        self.pos, self.has_key, self.t = self.start, False, 0

    def _obs(self) -> np.ndarray:
        o = np.zeros(self.length + 1, np.float32)
        o[self.pos] = 1.0
        o[-1] = 0.0 if self.hide_key else float(self.has_key)
        return o

    def _info(self, success: bool = False) -> dict:
        return {"phase": "door" if self.has_key else "key", "is_success": success}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.pos, self.has_key, self.t = self.start, self.start == self.key, 0
        return self._obs(), self._info()

    def step(self, action):
        a = _check(action, 2)
        self.pos = int(np.clip(self.pos + (1 if a == 1 else -1), 0, self.length - 1))
        self.t += 1
        if self.pos == self.key:
            self.has_key = True
        done = self.has_key and self.pos == self.door
        truncated = (not done) and self.t >= self.max_steps
        return self._obs(), 1.0 if done else 0.0, done, truncated, self._info(done)

    def oracle_action(self) -> int:
        """The scripted expert's next action: towards the key, then towards the door."""
        goal = self.door if self.has_key else self.key
        return 1 if goal > self.pos else 0
