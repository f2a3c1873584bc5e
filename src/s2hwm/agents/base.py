"""What every world-model agent shares: device moves, autocast, optimiser steps, checkpoints.

The training loop talks to an agent through four methods (docs/architecture.md, "Agent
interface"): `initial_state(batch)`, `policy(obs, is_first, state, mode)`, `train_step(batch)`
and `save_state()` / `load_state(data)`. Subclasses build their networks and optimisers and
implement `policy` and `train_step` with the helpers here, so that every method moves data,
casts, clips gradients, checks for non-finite values and writes checkpoints the same way.
"""

from __future__ import annotations

import contextlib
import math

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor, nn

from s2hwm.config import Config
from s2hwm.world_model.world_model import WorldModel

# The layout of `save_state()`; a checkpoint of another version is refused by `load_state`.
CHECKPOINT_VERSION = 2


class CheckpointVersionError(ValueError):
    """A checkpoint written in another format than this code reads."""


def imagination_starts(
    post: dict[str, Tensor], is_terminal: Tensor, count: int, exclude: Tensor | None = None
) -> tuple[dict[str, Tensor], Tensor, Tensor]:
    """Start states for imagination: `count` of the batch's posterior states, drawn without
    replacement (torch's global generator), or all of them when count is 0 or >= their number;
    with `exclude` [B, T] (bool), only from the states it does not mark (from all of them
    if it marks every state, e.g. while replay holds demonstrations only).

    post: {key: [B, T, ...]} (detached here); is_terminal: [B, T].
    -> ({key: [N, ...]}, start_cont [N] = 1 - is_terminal, index [N] into the flattened B x T)
    """
    flat = {k: v.detach().flatten(0, 1) for k, v in post.items()}
    cont = 1.0 - is_terminal.flatten(0, 1).float()
    idx = torch.arange(cont.shape[0], device=cont.device)
    if exclude is not None and not exclude.all():
        idx = (~exclude.flatten().bool()).nonzero(as_tuple=True)[0]
    if 0 < count < idx.shape[0]:
        idx = idx[torch.randperm(idx.shape[0], device=cont.device)[:count]]
    if idx.shape[0] < cont.shape[0]:
        flat = {k: v[idx] for k, v in flat.items()}
        cont = cont[idx]
    return flat, cont, idx


def adam(params, lr: float, eps: float) -> torch.optim.Adam:
    """Adam with one fused kernel for all parameters where the device has it (CPU, CUDA)."""
    params = list(params)
    try:
        return torch.optim.Adam(params, lr=lr, eps=eps, fused=True)
    except (RuntimeError, TypeError):
        return torch.optim.Adam(params, lr=lr, eps=eps, foreach=True)


def compile_networks(root: nn.Module) -> int:
    """torch.compile every network block under root in place (`nn.Module.compile`: parameter
    names and checkpoints are unchanged). The blocks, not the update: the update's Python
    control flow (time loops, acceptance rules) stays eager. -> number of blocks compiled"""
    import torch._dynamo

    from s2hwm.nets.layers import MLP, BlockGRU, ConvDecoder, ConvEncoder

    blocks = (MLP, BlockGRU, ConvEncoder, ConvDecoder)
    # Every MLP instance shares MLP.forward's code object, and dynamo's recompile limit (8) is
    # per code object: with a dozen MLPs of different shapes it would fall back to eager.
    count = sum(isinstance(m, blocks) for m in root.modules())
    limit = max(64, 4 * count)
    torch._dynamo.config.recompile_limit = max(torch._dynamo.config.recompile_limit, limit)
    torch._dynamo.config.accumulated_recompile_limit = max(
        torch._dynamo.config.accumulated_recompile_limit, 4 * limit
    )
    count = 0
    for module in root.modules():
        if isinstance(module, blocks):
            module.compile()
            count += 1
    return count


class Agent(nn.Module):
    """Base of the flat (DreamerAgent) and hierarchical agents: a world model and its helpers."""

    def __init__(self, cfg: Config, obs_space: gym.Space, act_space: gym.Space):
        super().__init__()
        self.cfg = cfg
        self.device = torch.device(cfg.train.device)
        self.precision = cfg.train.precision
        self.act_space = act_space
        self.discrete = isinstance(act_space, gym.spaces.Discrete)
        self.wm = WorldModel(cfg.world_model, obs_space, act_space)
        self.action_size = self.wm.action_size
        if not self.discrete:
            low = torch.as_tensor(act_space.low, dtype=torch.float32)
            high = torch.as_tensor(act_space.high, dtype=torch.float32)
            if not (torch.isfinite(low).all() and torch.isfinite(high).all()):
                low, high = -torch.ones_like(low), torch.ones_like(high)
            self.register_buffer("act_low", low)
            self.register_buffer("act_high", high)
        self.register_buffer("updates", torch.zeros((), dtype=torch.int64))
        self.optimizers: dict[str, torch.optim.Optimizer] = {}

    # ------------------------------------------------------------ helpers for subclasses

    def autocast(self):
        """bf16 autocast around forward passes (train.precision); a no-op for fp32."""
        if self.precision == "bf16":
            return torch.autocast(self.device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def to_device(self, batch: dict) -> dict[str, Tensor]:
        """A replay batch (arrays or tensors [B, T, ...]) on the agent's device; continuous
        actions mapped from the env's bounds to the networks' [-1, 1]."""
        out = {}
        for key, value in batch.items():
            if not torch.is_tensor(value):
                value = torch.from_numpy(np.asarray(value))
            out[key] = value.to(self.device, non_blocking=True)
        if not self.discrete:
            a = out["action"].float()
            span = self.act_high - self.act_low
            out["action"] = (2 * (a - self.act_low) / span - 1).clamp(-1, 1)
        return out

    def obs_to_device(self, obs, is_first) -> tuple[Tensor, Tensor]:
        """Acting inputs: obs [B, ...] and is_first [B] (bool) on the agent's device."""
        obs_t = torch.from_numpy(np.asarray(obs)).to(self.device)
        first = torch.from_numpy(np.asarray(is_first)).to(self.device).bool()
        return obs_t, first

    def env_action(self, action: Tensor) -> np.ndarray:
        """Network action (one-hot [B, A], or [B, A] in [-1, 1]) -> the env's action:
        int64 [B], or float32 [B, A] in the space's bounds."""
        if self.discrete:
            return action.argmax(-1).cpu().numpy().astype(np.int64)
        scaled = self.act_low + (action.float().clamp(-1, 1) + 1) * 0.5 * (
            self.act_high - self.act_low
        )
        return scaled.cpu().numpy().astype(np.float32)

    def optimize(
        self, name: str, loss: Tensor, params: list[nn.Parameter], clip: float, **backward
    ) -> Tensor:
        """zero_grad, backward (kwargs go to `backward`, e.g. inputs=...), clip to `clip`,
        step the optimiser `name`. -> gradient norm before clipping []"""
        opt = self.optimizers[name]
        opt.zero_grad(set_to_none=True)
        loss.backward(**backward)
        norm = nn.utils.clip_grad_norm_(params, clip, foreach=True)
        opt.step()
        return norm

    def finish(self, metrics: dict[str, Tensor | float]) -> dict[str, float]:
        """Count the update and turn metrics into floats (one host read); a non-finite value
        is an error that names the metrics (a diverged update must not be trained on)."""
        self.updates += 1
        names = list(metrics)
        tensors = [torch.as_tensor(metrics[k], dtype=torch.float32).reshape(()) for k in names]
        values = torch.stack([t.to(self.device) for t in tensors]).tolist() if names else []
        out = dict(zip(names, values))
        bad = [k for k, v in out.items() if not math.isfinite(v)]
        if bad:
            raise FloatingPointError(f"non-finite training metrics: {', '.join(bad)}")
        return out

    # ------------------------------------------------------------ checkpoints

    def save_state(self) -> dict:
        """Weights, optimisers and normalisers; loads with torch.load(weights_only=True)."""
        return {
            "version": CHECKPOINT_VERSION,
            "agent": type(self).__name__,
            "model": {k: v.detach().clone() for k, v in self.state_dict().items()},
            "optimizers": {name: opt.state_dict() for name, opt in self.optimizers.items()},
        }

    def load_state(self, data: dict, weights_only: bool = False) -> None:
        """Restore `save_state()` output. weights_only: the model only (no optimiser state,
        e.g. a published checkpoint). Another format version or agent class is refused."""
        version = data.get("version") if isinstance(data, dict) else None
        if version != CHECKPOINT_VERSION:
            raise CheckpointVersionError(
                f"checkpoint format version {version!r}; this code reads version "
                f"{CHECKPOINT_VERSION} (checkpoints of other versions cannot be resumed: "
                "train again, or use the s2hwm version that wrote it)"
            )
        if data.get("agent") != type(self).__name__:
            raise CheckpointVersionError(
                f"checkpoint of a {data.get('agent')!r} agent, but the config builds a "
                f"{type(self).__name__!r}"
            )
        self.load_state_dict(data["model"])
        if weights_only or not data.get("optimizers"):
            return
        missing = set(self.optimizers) - set(data["optimizers"])
        if missing:
            raise CheckpointVersionError(f"checkpoint lacks optimiser state {sorted(missing)}")
        for name, opt in self.optimizers.items():
            opt.load_state_dict(data["optimizers"][name])
