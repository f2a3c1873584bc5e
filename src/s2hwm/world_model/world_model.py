"""The world model: encoder, RSSM (with optional sparse context), heads and the training loss.

Public API (stable; used by agents/ and events/; see docs/architecture.md):
    wm = WorldModel(cfg.world_model, obs_space, act_space)
    post, prior, metrics, loss = wm.loss(batch)     # batch [B, T, ...]; states [B, T, ...]
    feat = wm.feat(state)                           # [..., F], f = [z, h, m]
    state = wm.initial(batch_size)
    embed = wm.embed(obs)                           # [..., E]
    state = wm.obs_step(prev, prev_action, embed, is_first)
    state = wm.img_step(prev, prev_action)
    traj = wm.imagine(start, policy, horizon)       # time-major [H+1, N, ...]
    wm.heads["reward" | "cont" | "decoder"](feat) -> distribution (.mean / .mode / .log_prob)
    wm.action_input(action)                         # int [...] -> one-hot [..., A]; float as is
"""

from __future__ import annotations

import gymnasium as gym
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from s2hwm.config import WorldModelConfig
from s2hwm.nets.layers import pixels
from s2hwm.world_model.heads import (
    ContHead,
    ImageHead,
    ScalarHead,
    VectorHead,
    make_encoder,
)
from s2hwm.world_model.losses import (
    discounted_returns,
    dual_ascent_log_weight,
    kl_loss,
    sparsity_loss,
)
from s2hwm.world_model.rssm import RSSM, Policy, State


def is_image_space(space: gym.Space) -> bool:
    return isinstance(space, gym.spaces.Box) and space.dtype == "uint8" and len(space.shape) == 3


def action_size(space: gym.Space) -> int:
    if isinstance(space, gym.spaces.Discrete):
        return int(space.n)
    if isinstance(space, gym.spaces.Box) and len(space.shape) == 1:
        return int(space.shape[0])
    raise ValueError(f"unsupported action space {space}")


def swap(state: State) -> State:
    """[T, B, ...] <-> [B, T, ...] views of every tensor in a state."""
    return {k: v.transpose(0, 1) for k, v in state.items()}


class WorldModel(nn.Module):
    def __init__(self, cfg: WorldModelConfig, obs_space: gym.Space, act_space: gym.Space):
        super().__init__()
        self.cfg = cfg
        self.image = is_image_space(obs_space)
        if not self.image and len(obs_space.shape) != 1:
            raise ValueError(
                f"observations must be uint8 [C, 64, 64] or float [n], got {obs_space}"
            )
        self.obs_shape = tuple(obs_space.shape)
        self.discrete = isinstance(act_space, gym.spaces.Discrete)
        self.action_size = action_size(act_space)
        self.encoder = make_encoder(self.obs_shape, self.image, cfg)
        self.rssm = RSSM(cfg, self.encoder.out_size, self.action_size)
        fs = self.rssm.feat_size
        heads = {
            "decoder": self._decoder(fs),
            "reward": ScalarHead(fs, cfg),
            "cont": ContHead(fs, cfg),
        }
        if cfg.context:
            # coarse heads see [z, m] (THICK) or [e, m] (world_model.coarse_input)
            first = self.rssm.zsize if cfg.coarse_input == "stoch" else self.encoder.out_size
            cs = first + self.rssm.msize
            heads.update(coarse_reward=ScalarHead(cs, cfg), coarse_cont=ContHead(cs, cfg))
            if not self.image or cfg.coarse_image:
                heads["coarse_decoder"] = self._decoder(cs)
        self.heads = nn.ModuleDict(heads)
        if cfg.context and cfg.target_change_rate > 0:
            # log(lambda_sparse) under dual ascent; a buffer: checkpointed, so resume is exact.
            start = torch.tensor(float(cfg.lambda_sparse)).clamp(min=1e-6).log()
            self.register_buffer("log_lambda_sparse", start)
        if cfg.context and (cfg.sparse_warmup > 0 or cfg.gate_grad_after > 0):
            # Training calls of `loss` so far; a buffer: checkpointed, so resume is exact.
            self.register_buffer("train_calls", torch.zeros((), dtype=torch.long))

    def _decoder(self, in_size: int) -> nn.Module:
        if self.image:
            return ImageHead(in_size, self.obs_shape[0], self.cfg)
        return VectorHead(in_size, self.obs_shape[0], self.cfg)

    # ------------------------------------------------------------ API

    @property
    def feat_size(self) -> int:
        return self.rssm.feat_size

    def initial(self, batch_size: int) -> State:
        return self.rssm.initial(batch_size)

    def feat(self, state: State) -> Tensor:
        return self.rssm.feat(state)

    def action_input(self, action: Tensor) -> Tensor:
        """Network input for actions: one-hot float for discrete, float as is. [...] -> [..., A]"""
        if self.discrete:
            return F.one_hot(action.long(), self.action_size).float()
        return action.float()

    def embed(self, obs: Tensor) -> Tensor:
        """[..., *obs_shape] -> [..., E]"""
        lead = obs.shape[: obs.dim() - len(self.obs_shape)]
        e = self.encoder(obs.reshape(-1, *self.obs_shape))
        return e.reshape(*lead, e.shape[-1])

    def obs_step(self, prev, prev_action, embed, is_first, sample: bool = True) -> State:
        return self.rssm.obs_step(prev, prev_action, embed, is_first, sample)

    def img_step(self, prev, prev_action, sample: bool = True) -> State:
        return self.rssm.img_step(prev, prev_action, sample)

    def imagine(
        self, start: State, policy: Policy, horizon: int, grad: bool = False
    ) -> dict[str, Tensor]:
        """See RSSM.imagine: start [N] -> time-major trajectory [H+1, N, ...]."""
        return self.rssm.imagine(start, policy, horizon, grad)

    # ------------------------------------------------------------ training

    def prev_actions(self, action: Tensor, is_first: Tensor) -> Tensor:
        """a_{t-1} for every step, zero at t = 0 and where is_first. [T, B(, A)] -> [T, B, A]"""
        a = self.action_input(action)
        prev = torch.cat([torch.zeros_like(a[:1]), a[:-1]], 0)
        return prev * (~is_first.bool()).unsqueeze(-1).float()

    def _tick(self) -> int:
        """Training calls of `loss` before this one; counts this one in training mode."""
        if not hasattr(self, "train_calls"):
            return 0
        done = int(self.train_calls)
        if self.training:
            self.train_calls += 1
        return done

    def sparse_weight(self, calls: int) -> float | Tensor:
        """lambda_sparse after `calls` training calls: ramped linearly over `sparse_warmup`;
        where `target_change_rate` > 0 the ramp scales the dual-ascent weight, which moves only
        after the ramp."""
        cfg = self.cfg
        if cfg.target_change_rate > 0:
            base = self.log_lambda_sparse.exp()
            return base * (min(1.0, calls / cfg.sparse_warmup) if cfg.sparse_warmup > 0 else 1.0)
        if cfg.sparse_warmup <= 0:
            return cfg.lambda_sparse
        return cfg.lambda_sparse * min(1.0, calls / cfg.sparse_warmup)

    def gate_grad(self, calls: int) -> str:
        """The gate gradient after `calls` training calls: `relu` for the first
        `gate_grad_after`, then `gate_grad`."""
        cfg = self.cfg
        return cfg.gate_grad if calls >= cfg.gate_grad_after else "relu"

    def loss(
        self, batch: dict[str, Tensor], start: State | None = None
    ) -> tuple[State, State, dict[str, Tensor], Tensor]:
        """World-model loss on a replayed batch (DreamerV3 Eq. 4-5 + sparse context terms).

        batch: obs [B, T, ...], action [B, T(, A)], reward [B, T], is_first [B, T],
        is_terminal [B, T]. -> post, prior (states [B, T, ...]), metrics (detached scalars),
        loss (scalar, mean over B and T).
        """
        cfg = self.cfg
        obs = batch["obs"].transpose(0, 1)  # time-major [T, B, ...]
        is_first = batch["is_first"].transpose(0, 1).bool()
        reward = batch["reward"].transpose(0, 1).float()
        cont = 1.0 - batch["is_terminal"].transpose(0, 1).float()
        prev_action = self.prev_actions(batch["action"].transpose(0, 1), is_first)
        T, B = is_first.shape
        calls = self._tick()  # 0 without the buffer (no context, or neither knob set)
        if cfg.context:
            self.rssm.gate_grad = self.gate_grad(calls)

        if self.image:  # one preprocessing pass gives the decoder target and encoder input
            target = pixels(obs.reshape(T * B, *self.obs_shape))
            embed = self.encoder.encode_pixels(target).view(T, B, -1)
        else:
            target = obs.float().reshape(T * B, *self.obs_shape)
            embed = self.embed(obs)
        post, prior = self.rssm.observe(embed, prev_action, is_first, start)
        feat = self.rssm.feat(post).reshape(T * B, -1)  # [T B, F]
        recon = "image" if self.image else "vector"
        scale = cfg.image_scale if self.image else cfg.vector_scale
        terms: dict[str, tuple[Tensor, float]] = {}
        terms[recon] = (self.heads["decoder"].nll(feat, target).view(T, B), scale)
        rew = -self.heads["reward"](feat).log_prob(reward.reshape(T * B)).view(T, B)
        terms["reward"] = (rew, cfg.reward_scale)
        con = -self.heads["cont"](feat).log_prob(cont.reshape(T * B)).view(T, B)
        terms["cont"] = (con, cfg.cont_scale)
        kl, dyn, rep = kl_loss(post["logits"], prior["logits"], cfg)
        terms["kl"] = (kl, 1.0)

        metrics: dict[str, Tensor] = {}
        if cfg.context:
            c = cfg.coarse_scale
            z, coarse_post = self.rssm.coarse_z(post)
            first = z if cfg.coarse_input == "stoch" else embed.float()
            coarse_feat = torch.cat([first, post["context"]], -1)
            ckl, cdyn, _ = kl_loss(coarse_post, prior["coarse_logits"], cfg)
            terms["coarse_kl"] = (ckl, c)
            target_r = reward
            if cfg.coarse_return > 0:
                target_r = discounted_returns(reward, cont, is_first, cfg.coarse_return)
            terms["coarse_reward"] = (
                -self.heads["coarse_reward"](coarse_feat).log_prob(target_r),
                c,
            )
            terms["coarse_cont"] = (-self.heads["coarse_cont"](coarse_feat).log_prob(cont), c)
            if "coarse_decoder" in self.heads:
                cflat = coarse_feat.reshape(T * B, -1)
                nll = self.heads["coarse_decoder"].nll(cflat, target).view(T, B)
                terms[f"coarse_{recon}"] = (nll, c)
            gate = post["gate"]
            metrics["wm/sparsity_loss"] = sparsity_loss(gate, cfg.sparse_free, cfg.sparse_unit)
            metrics["wm/gate_open"] = (gate > 0).float().mean()
            metrics["wm/gate_any"] = (gate > 0).any(-1).float().mean()  # steps with an event
            changes = (gate.detach() > 0).any(-1)[~is_first]  # steps >= 1 of an episode
            rate = changes.float().mean() if changes.numel() else gate.new_zeros(())
            metrics["wm/change_rate"] = rate
            metrics["wm/rho_mean"] = post["rho"].mean()
            metrics["wm/coarse_kl_value"] = cdyn.mean()

        total = sum(scale * value for value, scale in terms.values()).mean()
        if cfg.context:
            weight = self.sparse_weight(calls)
            total = total + weight * metrics["wm/sparsity_loss"]
            metrics["wm/lambda_sparse"] = torch.as_tensor(weight, dtype=torch.float32)
            if cfg.target_change_rate > 0 and self.training and calls >= cfg.sparse_warmup:
                # Dual ascent starts once the ramp is done: during it the rate is high by
                # design, and log(lambda) would grow without bound under a small weight.
                self.log_lambda_sparse.copy_(
                    dual_ascent_log_weight(
                        self.log_lambda_sparse, rate, cfg.target_change_rate, cfg.sparse_dual_lr
                    )
                )
        for name, (value, _) in terms.items():
            metrics[f"wm/{name}_loss"] = value.mean()
        metrics["wm/kl"] = dyn.mean()
        metrics["wm/rep_kl"] = rep.mean()
        with torch.no_grad():
            metrics["wm/post_ent"] = _entropy(post["logits"]).mean()
            metrics["wm/prior_ent"] = _entropy(prior["logits"]).mean()
        metrics["wm/loss"] = total
        metrics = {k: v.detach() for k, v in metrics.items()}
        return swap(post), swap(prior), metrics, total


def _entropy(logp: Tensor) -> Tensor:
    """Entropy summed over latents. [..., S, K] -> [...]"""
    return -(logp.exp() * logp).sum((-2, -1))
