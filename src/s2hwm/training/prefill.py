"""Prefill policies: uniform random actions and a scripted oracle.

GAS prefilled 7k random + 3k oracle steps (GAS's PegTransfer setup; docs/envs.md); the counts are
`train.prefill_random` and `train.prefill_oracle`, the same for every method.

Oracle protocol: an environment (or one of its wrappers) with a method `oracle_action()` that
returns the scripted expert's next action for the current state. PegTransfer gets one from
`OracleHook` (discrete actions), the toy tasks (`s2hwm.envs.toy`) have one, and a user's own
environment can define it to be prefilled with demonstrations. Without it, oracle prefill
steps fall back to random actions (with a warning from the trainer).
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


class OracleHook(gym.Wrapper):
    """Gives a PegTransfer env an `oracle_action()` method (the scripted expert's next action),
    so a vector env can query it in every sub-env, in-process or in a subprocess."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        from s2hwm.envs.oracle import Oracle

        self._oracle = Oracle(env)
        self._oracle.reset()

    def reset(self, **kwargs):
        out = self.env.reset(**kwargs)
        self._oracle.reset()
        return out

    def oracle_action(self) -> int:
        return int(self._oracle.act())


class OraclePolicy:
    """The scripted expert of every sub-env (`oracle_action()`), via `VectorEnv.call`; with
    `eps` > 0, all sub-envs take one uniformly random action instead on that share of steps
    (drawn from `random`), so that the demonstrations also show what other actions do."""

    def __init__(self, envs: gym.vector.VectorEnv, eps: float = 0.0, random=None):
        self.envs = envs
        discrete = isinstance(envs.single_action_space, spaces.Discrete)
        self.dtype = np.int64 if discrete else np.float32
        self.eps, self.random = eps, random

    def __call__(self, obs: np.ndarray, is_first: np.ndarray) -> np.ndarray:
        if self.eps > 0 and self.random.rng.random() < self.eps:
            return np.asarray(self.random(obs, is_first), self.dtype)
        return np.asarray(self.envs.call("oracle_action"), self.dtype)


def oracle_available(envs: gym.vector.VectorEnv) -> bool:
    """Whether every sub-env has `oracle_action()` (asked through the agents' outer wrapper,
    `ToAgentObs.has_oracle`, so it works in subprocesses too)."""
    return all(bool(x) for x in envs.call("has_oracle"))


def has_oracle_action(env: gym.Env) -> bool:
    """Whether env or a wrapper of it defines `oracle_action()`."""
    try:
        return callable(env.get_wrapper_attr("oracle_action"))
    except AttributeError:
        return False
