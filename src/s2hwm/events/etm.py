"""Event Transition Model (paper Eq. etm-transition; docs/design.md §4).

The ETM models transitions between accepted ETM boundaries at event resolution. From the event
state x_i = [z_{tau_i}, m_{tau_i}] (stop-gradient) and a categorical transition mode u_i it
predicts the next-boundary stochastic state z_{tau_{i+1}}, the duration Delta_i and the summed
segment reward R_i. The posterior q(u | x_i, z_{tau_{i+1}}) is used in training, the prior
p(u | x_i) (its most probable mode) in imagination. A continuation head (probability that the
segment does not end the episode) lets chained predictions stop at episode ends; docs/design.md §6's
recursion is the special case of continuation 1.

The ETM has its own Adam optimiser and never sends gradients into the world model.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from s2hwm.events.acceptance import accept_etm
from s2hwm.events.segments import etm_segments, gather_time
from s2hwm.nets.distributions import (
    categorical_kl,
    symexp,
    symlog,
    twohot_expectation,
    twohot_nll,
    unimix_logp,
)
from s2hwm.nets.layers import MLP


class ETM(nn.Module):
    """Event Transition Model M^e(x_i, u_i) -> (z^_{i+1}, Delta^_i, R^_i) plus its training."""

    def __init__(
        self,
        cfg,
        stoch: int,
        classes: int,
        context_size: int,
        max_len: int,
        reward_bins: int = 255,
        unimix: float = 0.01,  # as the RSSM categoricals (DreamerV3)
    ):
        super().__init__()
        self.cfg = cfg
        self.stoch, self.classes = stoch, classes
        self.modes = cfg.modes
        self.unimix = unimix
        zdim = self.zdim = stoch * classes
        xdim = zdim + context_size
        self.context_size = context_size
        self.prior_net = MLP(xdim, cfg.units, 1, out=cfg.modes)
        self.post_net = MLP(xdim + zdim, cfg.units, 1, out=cfg.modes)
        self.body = MLP(xdim + cfg.modes, cfg.units, cfg.layers)
        self.z_head = nn.Linear(cfg.units, zdim)
        # Durations are integers in [0, max_len]: twohot on integer bins is a categorical.
        self.max_len = max_len
        self.dur_head = nn.Linear(cfg.units, max_len + 1)
        self.rew_head = nn.Linear(cfg.units, reward_bins)
        self.cont_head = nn.Linear(cfg.units, 1)
        for head in (self.rew_head,):  # zero-init twohot reward output (DreamerV3)
            nn.init.zeros_(head.weight)
            nn.init.zeros_(head.bias)
        self.opt = torch.optim.Adam(self.parameters(), lr=cfg.lr, eps=1e-8)

    # ----------------------------------------------------------------------------- model
    def event_state(self, z: Tensor, m: Tensor | None) -> Tensor:
        """x = [z, m], stop-gradient (docs/design.md §4)."""
        parts = [z.detach()] + ([m.detach()] if m is not None and self.context_size else [])
        return torch.cat(parts, -1)

    def prior_logits(self, x: Tensor) -> Tensor:
        """x [..., X] -> log p(u | x) [..., U]"""
        return unimix_logp(self.prior_net(x), self.unimix)

    def post_logits(self, x: Tensor, z_next: Tensor) -> Tensor:
        """x [..., X], z_next [..., Z] probabilities -> log q(u | x, z_next) [..., U]"""
        return unimix_logp(self.post_net(torch.cat([x, z_next], -1)), self.unimix)

    def heads(self, x: Tensor, u: Tensor) -> dict[str, Tensor]:
        """Eq. (etm-transition): logits of z^, duration and reward, and continuation logit."""
        feat = self.body(torch.cat([x, u], -1))
        z_logits = self.z_head(feat).float().reshape(*feat.shape[:-1], self.stoch, self.classes)
        return {
            "z": unimix_logp(z_logits, self.unimix),
            "duration": self.dur_head(feat).float(),
            "reward": self.rew_head(feat).float(),
            "cont": self.cont_head(feat).float().squeeze(-1),
        }

    @torch.no_grad()
    def predict(self, x: Tensor) -> dict[str, Tensor]:
        """One imagined event step with the prior's most probable mode.

        x: [N, X] -> z (one-hot of the most probable class per latent) [N, stoch * classes],
        duration [N] (expected, at least 1), reward [N], cont [N] probability.
        """
        mode = self.prior_logits(x).argmax(-1)
        u = F.one_hot(mode, self.modes).float()
        out = self.heads(x, u)
        z = F.one_hot(out["z"].argmax(-1), self.classes).float().flatten(-2)
        dur = twohot_expectation(out["duration"], 0.0, float(self.max_len)).clamp(min=1.0)
        rew = symexp(twohot_expectation(out["reward"]))
        return {
            "z": z,
            "duration": dur,
            "reward": rew,
            "cont": torch.sigmoid(out["cont"]),
        }

    @torch.no_grad()
    def chain(self, z0: Tensor, m: Tensor | None, steps: int) -> dict[str, Tensor]:
        """K chained event steps from x_0 = [z0, m] with the context m retained (docs/design.md §6).

        z0: one-hot [N, stoch * classes], m: [N, d] -> z [K, N, Z], duration/reward/cont [K, N].
        """
        z, outs = z0, []
        for _ in range(steps):
            out = self.predict(self.event_state(z, m))
            outs.append(out)
            z = out["z"]
        return {k: torch.stack([o[k] for o in outs]) for k in outs[0]}

    # ------------------------------------------------------------------------- training
    def loss(
        self,
        x: Tensor,
        z_next_probs: Tensor,
        duration: Tensor,
        reward: Tensor,
        terminal: Tensor,
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """ETM loss on M valid segments.

        x: [M, X]; z_next_probs: [M, stoch, classes] posterior probabilities at tau_{i+1};
        duration, reward, terminal: [M].
        """
        cfg = self.cfg
        z_next = z_next_probs.flatten(-2)
        post = self.post_logits(x, z_next)
        prior = self.prior_logits(x)
        # Straight-through sample of the posterior mode.
        probs = post.exp()
        sample = F.one_hot(torch.multinomial(probs, 1).squeeze(-1), self.modes).float()
        u = sample + probs - probs.detach()
        out = self.heads(x, u)
        loss_state = -(z_next_probs * out["z"]).sum((-2, -1))
        loss_duration = twohot_nll(out["duration"], duration, 0.0, float(self.max_len))
        loss_reward = twohot_nll(out["reward"], symlog(reward))
        loss_cont = F.binary_cross_entropy_with_logits(
            out["cont"], 1.0 - terminal, reduction="none"
        )
        # KL balancing (DreamerV2): alpha KL(sg(q) || p) + (1 - alpha) KL(q || sg(p)).
        a = cfg.kl_balance
        kl_prior = categorical_kl(post.detach(), prior)
        kl_post = categorical_kl(post, prior.detach())
        kl = a * kl_prior + (1 - a) * kl_post
        total = loss_state + loss_duration + loss_reward + loss_cont + cfg.kl_scale * kl
        metrics = {
            "etm/loss_state": loss_state.mean(),
            "etm/loss_duration": loss_duration.mean(),
            "etm/loss_reward": loss_reward.mean(),
            "etm/loss_cont": loss_cont.mean(),
            "etm/kl": categorical_kl(post, prior).mean(),
        }
        return total.mean(), metrics

    def train_step(self, post: dict[str, Tensor], batch: dict[str, Tensor], events_cfg) -> dict:
        """One optimiser step on the ETM segments of a replayed batch of posterior states.

        post: world-model posterior states [B, T, ...] (stoch, logits, context, gate);
        batch: replay batch with reward, is_first, is_last, is_terminal [B, T].
        """
        with torch.no_grad():
            gate = post["gate"]
            is_first = batch["is_first"].bool()
            is_last = batch.get("is_last")
            boundary = accept_etm(
                gate,
                is_first,
                events_cfg.etm_threshold,
                events_cfg.etm_max_len,
                is_last=None if is_last is None else is_last.bool(),
            )
            seg = etm_segments(
                boundary,
                batch["reward"].float(),
                is_first=is_first,
                is_last=is_last,
                is_terminal=batch.get("is_terminal"),
            )
            valid = seg["valid"]
            metrics: dict[str, float] = {
                "etm/segments": float(valid.sum()),
                "events/etm_seg_len": float(seg["duration"][valid].mean()) if valid.any() else 0.0,
            }
            if not valid.any():
                return metrics
            z_probs = gather_time(post["logits"].float().softmax(-1), seg["end"])
            x = self.event_state(post["stoch"], post.get("context"))
            x, z_probs = x[valid], z_probs[valid]
            dur, rew, term = seg["duration"][valid], seg["reward"][valid], seg["terminal"][valid]
        loss, parts = self.loss(x, z_probs, dur, rew, term)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(self.parameters(), self.cfg.grad_clip)
        self.opt.step()
        metrics["etm/loss"] = float(loss.detach())
        metrics.update({k: float(v.detach()) for k, v in parts.items()})
        return metrics


def build_etm(cfg) -> ETM:
    """The ETM of a full config (its `etm` section, the world model's latent and context sizes,
    `events.etm_max_len`), as the hierarchy and the event study build it."""
    w = cfg.world_model
    return ETM(
        cfg.etm,
        stoch=w.stoch,
        classes=w.classes,
        context_size=w.context_size,
        max_len=cfg.events.etm_max_len,
        reward_bins=w.bins,
        unimix=w.unimix,
    )
