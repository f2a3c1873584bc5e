"""Prefill policies: uniform random actions and, on PegTransfer, the scripted oracle.

GAS prefilled 7k random + 3k oracle steps (reference/gas.md); the counts are
`train.prefill_random` and `train.prefill_oracle`, the same for every method.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces


class RandomPolicy:
    """Uniform actions from a seeded Generator (its state goes into checkpoints)."""

    def __init__(self, act_space: gym.Space, num_envs: int, rng: np.random.Generator):
        self.space = act_space
        self.num_envs = num_envs
        self.rng = rng

    def __call__(self, obs: np.ndarray, is_first: np.ndarray) -> np.ndarray:
        n = self.num_envs
        if isinstance(self.space, spaces.Discrete):
            return self.space.start + self.rng.integers(0, self.space.n, size=n)
        low = np.where(np.isfinite(self.space.low), self.space.low, -1.0)
        high = np.where(np.isfinite(self.space.high), self.space.high, 1.0)
        return self.rng.uniform(low, high, size=(n, *self.space.shape)).astype(np.float32)


class OraclePolicy:
    """The scripted PegTransfer expert, queried inside each (sub)env via `VectorEnv.call`.

    Each env is wrapped by `s2hwm.envs.oracle` lazily on its side; the call returns one
    action per env, so it works for in-process and subprocess vector envs alike.
    """

    method = "oracle_action"

    def __init__(self, envs: gym.vector.VectorEnv):
        self.envs = envs

    def __call__(self, obs: np.ndarray, is_first: np.ndarray) -> np.ndarray:
        return np.asarray(self.envs.call(self.method), dtype=np.int64)


def oracle_available(env_name: str) -> bool:
    if not (env_name == "peg_transfer" or env_name.startswith("s2hwm/PegTransfer")):
        return False
    try:
        import s2hwm.envs.oracle  # noqa: F401
    except ImportError:
        return False
    return True
