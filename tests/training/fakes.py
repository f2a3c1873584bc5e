"""Test doubles for the training system: a fake agent and tiny envs."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces


class FakeAgent(torch.nn.Module):
    """Implements the Agent interface (docs/architecture.md) with a random policy.

    train_step fits a scalar to the mean reward, so save/load round trips are observable.
    """

    def __init__(self, cfg, obs_space, act_space):
        super().__init__()
        self.act_space = act_space
        self.w = torch.nn.Parameter(torch.zeros(()))
        self.opt = torch.optim.Adam([self.w], lr=1e-2)
        self.seen_batches = 0
        self.nan_after = None  # set to an int to emit NaN metrics after that many updates

    def initial_state(self, batch_size):
        return {"t": torch.zeros(batch_size)}

    def policy(self, obs, is_first, state, mode="train"):
        t = torch.where(torch.as_tensor(is_first), torch.zeros_like(state["t"]), state["t"] + 1)
        n = len(obs)
        if isinstance(self.act_space, spaces.Discrete):
            if mode == "eval":
                action = np.zeros(n, np.int64)
            else:
                action = torch.randint(0, int(self.act_space.n), (n,)).numpy()
        else:
            action = np.zeros((n, *self.act_space.shape), np.float32)
        return action, {"t": t}, {"gate": t.numpy()[:, None].repeat(2, 1), "code": t.numpy()}

    def train_step(self, batch):
        loss = (self.w - batch["reward"].float().mean()) ** 2
        self.opt.zero_grad()
        loss.backward()
        self.opt.step()
        self.seen_batches += 1
        value = float(loss.detach())
        if self.nan_after is not None and self.seen_batches > self.nan_after:
            value = float("nan")
        return {"loss": value, "w": float(self.w.detach())}

    def save_state(self):
        return {
            "model": self.state_dict(),
            "opt": self.opt.state_dict(),
            "seen": torch.tensor(self.seen_batches),
        }

    def load_state(self, d):
        self.load_state_dict(d["model"])
        self.opt.load_state_dict(d["opt"])
        self.seen_batches = int(d["seen"])


class Line(gym.Env):
    """A 1-D walk to the right end in `size` steps; image or vector observations."""

    def __init__(self, size: int = 6, image: bool = False, max_steps: int = 20):
        self.size, self.image, self.max_steps = size, image, max_steps
        self.action_space = spaces.Discrete(2)
        if image:
            self.observation_space = spaces.Box(0, 255, (8, 8, 3), np.uint8)
        else:
            self.observation_space = spaces.Box(-1.0, 1.0, (2,), np.float64)

    def _obs(self):
        if self.image:
            img = np.zeros((8, 8, 3), np.uint8)
            img[:, self.pos % 8, 0] = 255
            return img
        return np.array([self.pos / self.size, self.t / self.max_steps])

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.pos, self.t = 0, 0
        return self._obs(), {"phase": "start"}

    def step(self, action):
        self.t += 1
        self.pos = max(0, self.pos + (1 if int(action) == 1 else -1))
        done = self.pos >= self.size
        trunc = not done and self.t >= self.max_steps
        info = {"phase": "walk", "is_success": bool(done)}
        return self._obs(), float(done), done, trunc, info


class MultiDiscreteLine(Line):
    def __init__(self):
        super().__init__()
        self.action_space = spaces.MultiDiscrete([2, 2])


class ShiftedLine(Line):
    """Line with actions Discrete(2, start=5): 6 moves right."""

    def __init__(self):
        super().__init__()
        self.action_space = spaces.Discrete(2, start=5)

    def step(self, action):
        assert int(action) in (5, 6)
        return super().step(int(action) - 5)


class BoxLineWithOracle(Line):
    """Line with a 1-D Box action (> 0 steps right) and a scripted expert: always +0.5."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)

    def step(self, action):
        a = np.asarray(action, np.float32)
        assert a.shape == (1,) and a.dtype == np.float32, (a.shape, a.dtype)
        return super().step(1 if a[0] > 0 else 0)

    def oracle_action(self) -> np.ndarray:
        return np.array([0.5], np.float32)
