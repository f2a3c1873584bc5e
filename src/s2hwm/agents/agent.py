"""The agent object used by training/ (docs/architecture.md "Agent interface") and make_agent.

DreamerAgent = WorldModel + FlatActorCritic + one Adam optimiser each (world model, actor,
critic) with the config's learning rates, eps and gradient clipping. bf16 precision runs the
forward passes under torch.autocast(bfloat16); losses, recurrent states and optimiser maths
stay fp32.
"""

from __future__ import annotations

import contextlib

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor, nn

from s2hwm.agents.flat import FlatActorCritic
from s2hwm.config import Config
from s2hwm.nets import fused
from s2hwm.world_model.world_model import WorldModel

_MALLOC_TUNED = False


def keep_freed_memory() -> bool:
    """Ask glibc malloc to keep freed memory for reuse instead of returning it to the OS.

    An update allocates ~2 GB of large tensors (conv maps, imagination buffers); glibc serves
    each one above 32 MB with a fresh mmap and unmaps it on free, so every update pays page
    faults on first touch. With mmap off and trimming off, freed blocks are reused: fp32
    updates took 3.4-3.5 -> 2.9 CPU-s (bench/README.md). Process-wide, done once; the cost is
    that the process keeps its peak heap. Returns whether it was applied (glibc only).
    """
    global _MALLOC_TUNED
    if _MALLOC_TUNED:
        return True
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
        m_trim_threshold, m_mmap_max = -1, -4  # <malloc.h>
        ok = libc.mallopt(m_mmap_max, 0) == 1 and libc.mallopt(m_trim_threshold, 2**30) == 1
    except (OSError, AttributeError):
        return False
    _MALLOC_TUNED = ok
    return ok


def make_agent(cfg: Config, obs_space: gym.Space, act_space: gym.Space) -> nn.Module:
    """Build the agent named by the config (flat DreamerV3 for now)."""
    if torch.device(cfg.train.device).type == "cpu":
        keep_freed_memory()
    if cfg.hierarchy.enabled:
        # Hierarchical agent (agents/hierarchy.py, another engineer's module): it reuses
        # WorldModel and agents/returns.py. Imported lazily so the flat agent never needs it.
        from s2hwm.agents.hierarchy import HierarchicalAgent

        return HierarchicalAgent(cfg, obs_space, act_space)
    return DreamerAgent(cfg, obs_space, act_space)


def autocast(device: torch.device, precision: str):
    """bf16 autocast for matmul-heavy forward passes (CPU AMX or CUDA); no-op for fp32."""
    if precision == "bf16":
        return torch.autocast(device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


def adam(params, lr: float, eps: float) -> torch.optim.Adam:
    params = list(params)
    try:  # fused Adam runs one kernel for all parameters (CPU and CUDA)
        return torch.optim.Adam(params, lr=lr, eps=eps, fused=True)
    except (RuntimeError, TypeError):
        return torch.optim.Adam(params, lr=lr, eps=eps, foreach=True)


class DreamerAgent(nn.Module):
    def __init__(self, cfg: Config, obs_space: gym.Space, act_space: gym.Space):
        super().__init__()
        self.cfg = cfg
        self.device = torch.device(cfg.train.device)
        if self.device.type == "cpu":
            keep_freed_memory()
        self.precision = cfg.train.precision
        self.act_space = act_space
        self.discrete = isinstance(act_space, gym.spaces.Discrete)
        self.wm = WorldModel(cfg.world_model, obs_space, act_space)
        self.ac = FlatActorCritic(
            cfg.actor_critic, cfg.world_model, self.wm.feat_size, self.wm.action_size, self.discrete
        )
        self.to(self.device)
        wm, ac = cfg.world_model, cfg.actor_critic
        self.opt_wm = adam(self.wm.parameters(), wm.lr, wm.eps)
        self.opt_actor = adam(self.ac.actor.parameters(), ac.actor_lr, ac.eps)
        self.opt_critic = adam(self.ac.critic.parameters(), ac.critic_lr, ac.eps)
        self.register_buffer("updates", torch.zeros((), dtype=torch.int64))
        if not self.discrete:
            low = torch.as_tensor(act_space.low, dtype=torch.float32)
            high = torch.as_tensor(act_space.high, dtype=torch.float32)
            if not (torch.isfinite(low).all() and torch.isfinite(high).all()):
                low, high = -torch.ones_like(low), torch.ones_like(high)
            self.register_buffer("act_low", low.to(self.device))
            self.register_buffer("act_high", high.to(self.device))

    def _autocast(self):
        return autocast(self.device, self.precision)

    # ------------------------------------------------------------ acting

    def initial_state(self, batch_size: int) -> dict:
        return {
            "latent": self.wm.initial(batch_size),
            "action": torch.zeros(batch_size, self.wm.action_size, device=self.device),
        }

    @torch.no_grad()
    def policy(
        self, obs: np.ndarray, is_first: np.ndarray, state: dict | None, mode: str = "train"
    ):
        """One posterior step and an action. obs [B, ...], is_first [B] bool.

        -> action (np [B] int64 or [B, A] float32 in the space's bounds), new state,
        extras (np arrays [B, ...]: `gate` and `rho` with context).
        """
        if mode not in ("train", "eval"):
            raise ValueError(f"mode must be 'train' or 'eval', got {mode!r}")
        was_training = self.training
        self.eval()  # no gate noise while acting
        obs_t = torch.as_tensor(np.asarray(obs), device=self.device)
        first = torch.as_tensor(np.asarray(is_first), device=self.device).bool()
        if state is None:
            state = self.initial_state(obs_t.shape[0])
        with self._autocast():
            embed = self.wm.embed(obs_t)
            latent = self.wm.obs_step(
                state["latent"], state["action"], embed, first, sample=(mode == "train")
            )
            feat = self.wm.feat(latent)
            action = self.ac.actor.act(feat, sample=(mode == "train")).float()
        self.train(was_training)
        extras = {}
        if "gate" in latent:
            extras["gate"] = latent["gate"].float().cpu().numpy()
            extras["rho"] = latent["rho"].float().cpu().numpy()
        new_state = {"latent": latent, "action": action}
        if self.discrete:
            out = action.argmax(-1).cpu().numpy().astype(np.int64)
        else:
            scaled = self.act_low + (action + 1) * 0.5 * (self.act_high - self.act_low)
            out = scaled.cpu().numpy().astype(np.float32)
        return out, new_state, extras

    # ------------------------------------------------------------ training

    def _to_device(self, batch: dict) -> dict[str, Tensor]:
        out = {}
        for key in ("obs", "action", "reward", "is_first", "is_terminal"):
            value = batch[key]
            if not torch.is_tensor(value):
                value = torch.from_numpy(np.asarray(value))  # on the CPU, no copy
            out[key] = value.to(self.device, non_blocking=True)
        if not self.discrete:  # env bounds -> [-1, 1] network space
            a = out["action"].float()
            out["action"] = (2 * (a - self.act_low) / (self.act_high - self.act_low) - 1).clamp(
                -1, 1
            )
        return out

    def train_step(self, batch: dict) -> dict[str, float]:
        """One world-model update and one actor-critic update. batch: tensors [B, T, ...]."""
        self.train()
        batch = self._to_device(batch)
        cfg = self.cfg
        with self._autocast(), fused.table_cache():  # weights fixed until the optimiser step
            post, _, metrics, wm_loss = self.wm.loss(batch)
        self.opt_wm.zero_grad(set_to_none=True)
        wm_loss.backward()
        metrics["wm/grad_norm"] = _clip(self.wm.parameters(), cfg.world_model.grad_clip)
        self.opt_wm.step()

        B, T = batch["is_first"].shape
        start = {k: v.detach().reshape(B * T, *v.shape[2:]) for k, v in post.items()}
        start_cont = 1.0 - batch["is_terminal"].reshape(B * T).float()
        with self._autocast(), fused.table_cache():
            actor_loss, critic_loss, ac_metrics, _ = self.ac.loss(self.wm, start, start_cont)
        metrics.update(ac_metrics)
        self.opt_actor.zero_grad(set_to_none=True)
        self.opt_critic.zero_grad(set_to_none=True)
        actor_params = list(self.ac.actor.parameters())
        if self.ac.reinforce:  # disjoint graphs: one backward pass
            torch.autograd.backward([actor_loss, critic_loss])
        else:  # actor loss flows through world model and critic: keep their grads out
            actor_loss.backward(inputs=actor_params)
            critic_loss.backward(inputs=list(self.ac.critic.parameters()))
        metrics["actor/grad_norm"] = _clip(actor_params, cfg.actor_critic.grad_clip)
        metrics["critic/grad_norm"] = _clip(self.ac.critic.parameters(), cfg.actor_critic.grad_clip)
        self.opt_actor.step()
        self.opt_critic.step()
        self.ac.update_slow_critic()
        self.updates += 1
        names = list(metrics)
        values = torch.stack([metrics[k].float().reshape(()) for k in names]).tolist()
        out = dict(zip(names, values))
        if not all(np.isfinite(v) for v in out.values()):
            bad = [k for k, v in out.items() if not np.isfinite(v)]
            raise FloatingPointError(f"non-finite training metrics: {', '.join(bad)}")
        return out

    # ------------------------------------------------------------ checkpoints

    def save_state(self) -> dict:
        """Weights, optimisers and normalisers; loads with torch.load(weights_only=True)."""
        return {
            "model": {k: v.detach().clone() for k, v in self.state_dict().items()},
            "opt_wm": self.opt_wm.state_dict(),
            "opt_actor": self.opt_actor.state_dict(),
            "opt_critic": self.opt_critic.state_dict(),
        }

    def load_state(self, state: dict) -> None:
        self.load_state_dict(state["model"])
        self.opt_wm.load_state_dict(state["opt_wm"])
        self.opt_actor.load_state_dict(state["opt_actor"])
        self.opt_critic.load_state_dict(state["opt_critic"])


def _clip(params, max_norm: float) -> Tensor:
    return torch.nn.utils.clip_grad_norm_(list(params), max_norm, foreach=True)
