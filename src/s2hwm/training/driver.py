"""Steps a vector env with a policy and writes one replay row per env per step.

Row convention (docs/architecture.md): row t holds obs_t, the action chosen at obs_t, the
reward received on arriving at obs_t (0 at reset), and is_first / is_terminal / is_last of
obs_t. With NEXT_STEP autoreset an episode's final observation is a row of its own
(is_last, and is_terminal if terminated; its action is never executed) and the next row is
the reset observation (is_first, reward 0). Env steps are counted as rows.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from s2hwm.training.replay import Replay

# policy(obs [E, ...], is_first [E]) -> actions [E] or [E, A]
Policy = Callable[[np.ndarray, np.ndarray], np.ndarray]


@dataclass
class Episode:
    env: int
    ret: float
    length: int
    success: float | None  # None when the env reports no info["is_success"]


class Driver:
    def __init__(self, envs: gym.vector.VectorEnv, replay: Replay | None):
        self.envs = envs
        self.replay = replay
        self.num_envs = n = envs.num_envs
        self.obs: np.ndarray | None = None
        self.reward = np.zeros(n, np.float32)
        self.is_first = np.ones(n, bool)
        self.is_terminal = np.zeros(n, bool)
        self.is_last = np.zeros(n, bool)
        self.ep_return = np.zeros(n, np.float64)
        self.ep_length = np.zeros(n, np.int64)

    def reset(self, seeds: list[int]) -> None:
        """Fresh episodes in every env (at start and on resume)."""
        self.obs, _ = self.envs.reset(seed=seeds)
        self.reward[:] = 0.0
        self.is_first[:] = True
        self.is_terminal[:] = False
        self.is_last[:] = False
        self.ep_return[:] = 0.0
        self.ep_length[:] = 0

    def step(self, policy: Policy) -> list[Episode]:
        """One vector step: act, record the current rows, advance. Returns finished episodes."""
        action = policy(self.obs, self.is_first)
        if self.replay is not None:
            self.replay.add(
                {
                    "obs": self.obs,
                    "action": action,
                    "reward": self.reward,
                    "is_first": self.is_first,
                    "is_terminal": self.is_terminal,
                    "is_last": self.is_last,
                }
            )
        resetting = self.is_last.copy()  # NEXT_STEP: these envs return a reset obs now
        obs, reward, term, trunc, info = self.envs.step(action)
        self.obs = obs
        self.is_first = resetting
        self.reward = np.where(resetting, 0.0, reward).astype(np.float32)
        self.is_terminal = np.asarray(term, bool) & ~resetting
        self.is_last = (np.asarray(term, bool) | np.asarray(trunc, bool)) & ~resetting
        self.ep_return = np.where(resetting, 0.0, self.ep_return + self.reward)
        self.ep_length = np.where(resetting, 0, self.ep_length + 1)
        if not self.is_last.any():
            return []
        success = info.get("is_success")
        has_success = info.get("_is_success", np.ones(self.num_envs, bool))
        out = []
        for i in np.flatnonzero(self.is_last):
            succ = float(success[i]) if success is not None and has_success[i] else None
            out.append(Episode(int(i), float(self.ep_return[i]), int(self.ep_length[i]), succ))
        return out
