"""Environments for training and evaluation: construction by name, space checks, vector envs.

`env.name` is anything `s2hwm.envs.make_env` builds: `peg_transfer`, a registered Gymnasium id
(`CartPole-v1`, `s2hwm/Corridor-v0`), or `module:Attr` where Attr is an env class/factory or a
Gymnasium id registered by importing the module. Observations must be a Box: images
(uint8 `[C, H, W]`, `[H, W, C]` or `[H, W]`, all delivered as CHW) or float vectors; actions
must be Discrete or a 1-D Box. Anything else is rejected with a message naming the space.

This module does not import torch, so subprocess workers start quickly.
"""

from __future__ import annotations

import functools
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from s2hwm.training.prefill import OracleHook, has_oracle_action


class EnvSpaceError(ValueError):
    """An environment whose observation or action space the agents cannot handle."""


def _image_layout(space: spaces.Box) -> str | None:
    """'chw', 'hwc', 'hw' for uint8 image Boxes, else None."""
    if space.dtype != np.uint8:
        return None
    if len(space.shape) == 2:
        return "hw"
    if len(space.shape) == 3:
        c_first, c_last = space.shape[0], space.shape[-1]
        if c_last <= 4 < c_first:
            return "hwc"
        return "chw"
    return None


class ToAgentObs(gym.ObservationWrapper):
    """Delivers observations as the agents expect: uint8 CHW images or float32 vectors."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        space = env.observation_space
        if not isinstance(space, spaces.Box):
            raise EnvSpaceError(
                f"observation space {space} is not supported: need a Box image (uint8 "
                "[C,H,W] / [H,W,C]) or a float vector Box"
            )
        self._layout = _image_layout(space)
        if self._layout == "hwc":
            shape = (space.shape[2], space.shape[0], space.shape[1])
            self.observation_space = spaces.Box(0, 255, shape, np.uint8)
        elif self._layout == "hw":
            self.observation_space = spaces.Box(0, 255, (1, *space.shape), np.uint8)
        elif self._layout == "chw":
            self.observation_space = spaces.Box(0, 255, space.shape, np.uint8)
        elif len(space.shape) == 1:
            low = np.asarray(space.low, np.float32)
            high = np.asarray(space.high, np.float32)
            self.observation_space = spaces.Box(low, high, space.shape, np.float32)
        else:
            raise EnvSpaceError(
                f"observation space {space} is not supported: non-uint8 observations must be "
                "1-D vectors"
            )

    def has_oracle(self) -> bool:
        """Whether the wrapped env has a scripted expert (`training.prefill` protocol)."""
        return has_oracle_action(self.env)

    def observation(self, observation):
        obs = np.asarray(observation)
        if self._layout == "hwc":
            return np.ascontiguousarray(obs.transpose(2, 0, 1))
        if self._layout == "hw":
            return obs[None]
        if self._layout == "chw":
            return obs
        return obs.astype(np.float32, copy=False)


class ZeroBasedDiscrete(gym.ActionWrapper):
    """Discrete(n, start=s) seen as Discrete(n): agents emit 0..n-1."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self._start = int(env.action_space.start)
        self.action_space = spaces.Discrete(int(env.action_space.n))

    def action(self, action):
        return int(action) + self._start


def check_action_space(space: gym.Space) -> None:
    if isinstance(space, spaces.Discrete):
        return
    if isinstance(space, spaces.Box) and len(space.shape) == 1:
        return
    raise EnvSpaceError(f"action space {space} is not supported: need Discrete or a 1-D Box")


def make_env(
    env_cfg: dict[str, Any], seed: int, randomize: bool | None = None, setting: str | None = None
) -> gym.Env:
    """One wrapped environment from an EnvConfig-shaped dict (picklable for subprocesses)."""
    from s2hwm.envs import make_env as build  # registers the s2hwm/ Gymnasium ids

    env = build(
        env_cfg["name"],
        setting or env_cfg["setting"],
        env_cfg["obs"],
        env_cfg["action_mode"],
        seed,
        env_cfg["randomize"] if randomize is None else randomize,
        **dict(env_cfg.get("kwargs") or {}),
    )
    check_action_space(env.action_space)
    if isinstance(env.action_space, spaces.Discrete) and env.action_space.start != 0:
        env = ZeroBasedDiscrete(env)
    if type(env.unwrapped).__name__ == "PegTransferEnv" and isinstance(
        env.action_space, spaces.Discrete
    ):
        env = OracleHook(env)
    env = ToAgentObs(env)
    env.action_space.seed(seed)
    return env


def make_vector_env(
    env_cfg: dict[str, Any], seed: int, num_envs: int, parallel: bool, randomize: bool | None = None
) -> gym.vector.VectorEnv:
    """`num_envs` copies (seeds seed, seed+1, ...) with NEXT_STEP autoreset.

    NEXT_STEP: the step that ends an episode returns its final observation; the following
    step ignores that env's action and returns the reset observation with reward 0. The
    driver records both as rows (the reset row gets is_first=True).
    """
    fns = [functools.partial(make_env, dict(env_cfg), seed + i, randomize) for i in range(num_envs)]
    mode = gym.vector.AutoresetMode.NEXT_STEP
    if parallel and num_envs > 1:
        return gym.vector.AsyncVectorEnv(fns, context="spawn", autoreset_mode=mode)
    return gym.vector.SyncVectorEnv(fns, autoreset_mode=mode)


def row_spec(obs_space: spaces.Box, act_space: gym.Space) -> dict[str, tuple[tuple, Any]]:
    """Replay row layout (docs/architecture.md, Data conventions)."""
    if isinstance(act_space, spaces.Discrete):
        action = ((), np.int64)
    else:
        action = (tuple(act_space.shape), np.float32)
    return {
        "obs": (tuple(obs_space.shape), obs_space.dtype),
        "action": action,
        "reward": ((), np.float32),
        "is_first": ((), bool),
        "is_terminal": ((), bool),
        "is_last": ((), bool),
    }
