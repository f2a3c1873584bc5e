"""Flat DreamerV3 actor-critic trained in imagination (GASDreamerV3; s2hwm_flat with context).

Per update (DreamerV3 Sec. 3): start from every replayed posterior state (detached), imagine
H steps under the policy, predict rewards and continues with the world-model heads, compute
lambda-returns bootstrapped by the critic, normalise advantages by the percentile return
scale, and train
    actor:  REINFORCE  -w_t [log pi(a_t | s_t) sg((R_t - v_t) / S) + eta H(pi(. | s_t))]
            (discrete), or dynamics backprop -w_t (R_t - sg v_t) / S - eta H (continuous);
    critic: twohot NLL of R_t plus slow-critic regulariser -log p(sg(v_slow(s_t))), weighted w_t.
"""

from __future__ import annotations

import copy

import torch
from torch import Tensor, nn

from s2hwm.agents.returns import ReturnNormalizer, discount_weights, lambda_returns
from s2hwm.config import ActorCriticConfig, WorldModelConfig
from s2hwm.nets import fused
from s2hwm.nets.distributions import (
    BoundedNormal,
    OneHotCategorical,
    cdf_sample,
    onehot_mode,
    unimix_probs,
)
from s2hwm.nets.layers import MLP, autocast_input, bf16_autocast, fused_fp32_norms
from s2hwm.world_model.heads import ScalarHead
from s2hwm.world_model.world_model import WorldModel

# bf16 autocast (REINFORCE, one-hot z): act with the actor without autograd at each imagination
# step, then run it once with autograd over all H N states for the loss (bench: batched_actor).
BATCHED_ACTOR = True


def sample_action(logits: Tensor, unimix: float) -> Tensor:
    """One-hot cdf_sample of the unimix categorical, one uniform per row (torch.rand, as
    `cdf_sample` draws it): logits [N, A] -> float32 one-hot [N, A], no gradient. On CPU one
    kernel pass (`fused.unimix_cdf_onehot` with one latent of A classes) instead of ~9 ATen ops
    per imagination step; the same maths, the CDF summed in another order (a sample can differ
    only where a uniform falls within rounding of a CDF step)."""
    n, k = logits.shape
    u = torch.rand(n, device=logits.device)
    onehot = torch.empty(n, k, device=logits.device)
    index = torch.empty(n, 1, dtype=torch.int64, device=logits.device)
    if fused.unimix_cdf_onehot(logits.view(n, 1, k), u.view(n, 1), unimix, onehot, index):
        return onehot
    return cdf_sample(unimix_probs(logits, unimix), u)


class Actor(nn.Module):
    """pi(a | feat): unimix categorical (discrete) or bounded Normal (continuous)."""

    def __init__(self, in_size: int, action_size: int, discrete: bool, unimix: float, wm_cfg):
        super().__init__()
        self.discrete, self.unimix, self.action_size = discrete, unimix, action_size
        out = action_size if discrete else 2 * action_size
        self.net = MLP(
            [in_size], wm_cfg.units, wm_cfg.mlp_layers, out=out, act=wm_cfg.act, norm=wm_cfg.norm
        )

    def forward(self, feat: Tensor) -> OneHotCategorical | BoundedNormal:
        out = self.net(feat)
        if self.discrete:
            return OneHotCategorical(out, self.unimix)
        mean, std = out.split(self.action_size, -1)
        return BoundedNormal(mean, std)

    @torch.no_grad()
    def act(self, feat: Tensor, sample: bool = True) -> Tensor:
        """Action without autograd: one-hot [N, A] (discrete) or [N, A] in [-1, 1]."""
        if self.discrete:
            probs = unimix_probs(self.net(feat), self.unimix)
            if not sample:
                return onehot_mode(probs)
            return cdf_sample(probs, torch.rand(probs.shape[:-1], device=probs.device))
        dist = self(feat)
        return (dist.sample() if sample else dist.mode).clamp(-1, 1)


class FlatActorCritic(nn.Module):
    def __init__(
        self,
        cfg: ActorCriticConfig,
        wm_cfg: WorldModelConfig,
        feat_size: int,
        action_size: int,
        discrete: bool,
    ):
        super().__init__()
        self.cfg = cfg
        self.discrete = discrete
        grad = cfg.actor_grad
        self.reinforce = grad == "reinforce" or (grad == "auto" and discrete)
        if discrete and not self.reinforce:
            raise ValueError("actor_grad=dynamics needs continuous actions")
        self.actor = Actor(feat_size, action_size, discrete, cfg.unimix, wm_cfg)
        self.critic = ScalarHead(feat_size, wm_cfg)  # twohot (DreamerV3) or MSE (DreamerV2)
        self.slow_critic = copy.deepcopy(self.critic).requires_grad_(False)
        self.retnorm = ReturnNormalizer(
            cfg.retnorm_decay, cfg.retnorm_low, cfg.retnorm_high, cfg.retnorm_limit
        )

    @torch.no_grad()
    def update_slow_critic(self) -> None:
        """EMA: slow <- (1 - rate) slow + rate critic (DreamerV3, every update)."""
        src = list(self.critic.parameters())
        dst = list(self.slow_critic.parameters())
        torch._foreach_lerp_(dst, src, self.cfg.slow_critic_rate)

    def imagine(self, wm: WorldModel, start: dict[str, Tensor]) -> dict[str, Tensor]:
        """Imagined trajectory [H+1, N, ...] from start states [N] under the current actor.

        REINFORCE: the actor's raw outputs of the rollout are kept with gradients in
        `policy_out` [H, N, A], so the actor loss needs no second forward pass. Under bf16
        autocast (with one-hot z) the actor instead acts without autograd at each step and
        runs once with autograd over all H N states for `policy_out`: one batched backward
        instead of H small ones (the whole bf16 update 0.964, paired; in fp32 the second
        forward costs more than it saves, 1.041 for the actor-critic part; bench/README.md,
        Session 11). The same maths; the acting and the loss's logits are bf16 roundings
        of the same sums in another order.
        """
        if self.reinforce:
            outs = []
            Z = wm.rssm.zsize

            batched = BATCHED_ACTOR and bf16_autocast(start["deter"])

            # feat is a view of imagine's buffer (policy_copies=True): copy what the graph keeps
            def policy(feat: Tensor, t: int, extra: dict[str, Tensor]) -> Tensor:
                if batched and "stoch_index" in extra and extra.get("rest") is not None:
                    with torch.no_grad():  # to act; the loss's outputs come batched below
                        out = self.actor.net.forward_onehot(extra["stoch_index"], extra["rest"])
                    return sample_action(out, self.actor.unimix)
                if "stoch_index" in extra:  # z through its one-hot indices, same gradients
                    rest = extra.get("rest")  # the deter part in bf16 (a fresh tensor), or
                    if rest is None:
                        rest = feat[:, Z:].clone()  # its fp32 values, kept by the product
                    # the z part is not kept: its one-hot layer saves the indices only
                    out = self.actor.net.forward_sparse(extra["stoch_index"], feat[:, :Z], rest)
                else:
                    out = self.actor.net(feat.clone())
                outs.append(out)
                return sample_action(out.detach(), self.actor.unimix)

            traj = wm.imagine(start, policy, self.cfg.horizon, policy_grad=True, policy_copies=True)
            if outs:
                traj["policy_out"] = torch.stack(outs)
            else:  # batched: one forward with autograd over all H N imagined states
                H = self.cfg.horizon
                index, feat = traj["stoch_index"][:H], traj["feat"][:H]
                rest = autocast_input(feat[..., Z:])
                traj["policy_out"] = self.actor.net.forward_sparse(index, feat[..., :Z], rest)
            return traj

        def policy(feat: Tensor, t: int, extra: dict[str, Tensor]) -> Tensor:
            return self.actor(feat).sample().clamp(-1, 1)

        return wm.imagine(start, policy, self.cfg.horizon, grad=True)

    def loss(
        self, wm: WorldModel, start: dict[str, Tensor], start_cont: Tensor
    ) -> tuple[Tensor, Tensor, dict[str, Tensor], dict[str, Tensor]]:
        """Actor and critic losses from imagination.

        start: posterior states [N] (detached inside); start_cont: 1 - is_terminal [N].
        -> actor_loss [], critic_loss [], metrics (detached), trajectory [H+1, N, ...]
        fp32 LayerNorm + SiLU of imagination's batches run as the fused kernel
        (`layers.fused_fp32_norms`: the flat agents' numerics, not S2-HWM's).
        """
        with fused_fp32_norms():
            return self._loss(wm, start, start_cont)

    def _loss(self, wm, start, start_cont):
        cfg = self.cfg
        traj = self.imagine(wm, start)
        feat = traj["feat"]  # [H+1, N, F]
        H = feat.shape[0] - 1
        sparse = self.reinforce and "stoch_index" in traj
        Z = wm.rssm.zsize
        if sparse:  # heads and critic read z through its one-hot indices (MLP.forward_sparse)
            index = traj["stoch_index"]
            rest = autocast_input(feat[..., Z:].detach())  # one cast, of the dense part only
            reward = wm.heads["reward"].forward_onehot(index[1:], rest[1:]).mean  # [H, N]
            cont = wm.heads["cont"].forward_onehot(index[1:], rest[1:]).mean
        else:
            sfeat = autocast_input(feat.detach())  # one cast for the heads on fixed features
            reward = wm.heads["reward"](feat[1:]).mean  # [H, N]
            cont = wm.heads["cont"](feat[1:]).mean
        cont_all = torch.cat([start_cont.float().unsqueeze(0), cont], 0)  # [H+1, N]
        weight = discount_weights(cont_all.detach(), cfg.gamma)[:H]

        if sparse:  # trained on s_0..s_{H-1}
            critic_dist = self.critic.forward_sparse(index[:H], feat[:H, :, :Z], rest[:H])
        else:
            critic_dist = self.critic(sfeat[:H])
        if self.reinforce:
            with torch.no_grad():  # (the critic's mean without autograd: one pass under bf16)
                if sparse:
                    last = self.critic.forward_onehot(index[H:], rest[H:]).mean
                else:
                    last = self.critic(sfeat[H:]).mean
                value = torch.cat([critic_dist.mean, last], 0)  # [H+1, N]
        else:
            value = self.critic(feat).mean  # gradients reach the actor through feat
        returns = lambda_returns(reward, cont, value, cfg.gamma, cfg.lam)  # [H, N]
        scale = self.retnorm.update(returns)
        adv = (returns - value[:H].detach()) / scale

        if self.reinforce:
            policy = OneHotCategorical(traj["policy_out"], self.actor.unimix)
        else:
            policy = self.actor(feat[:H])
        entropy = policy.entropy()
        if self.reinforce:
            logp = policy.log_prob(traj["action"])
            actor_obj = logp * adv.detach() + cfg.entropy * entropy
        else:
            actor_obj = adv + cfg.entropy * entropy
        actor_loss = -(weight * actor_obj).mean()

        target = returns.detach()
        with torch.no_grad():
            if sparse:
                slow = self.slow_critic.forward_onehot(index[:H], rest[:H]).mean
            else:
                slow = self.slow_critic(sfeat[:H]).mean
        critic_nll = -critic_dist.log_prob(target) - cfg.slow_critic_reg * critic_dist.log_prob(
            slow
        )
        critic_loss = (weight * critic_nll).mean()

        metrics = {
            "actor/loss": actor_loss,
            "actor/entropy": entropy.mean(),
            "critic/loss": critic_loss,
            "critic/value": value[:H].mean(),
            "critic/slow_value": slow.mean(),
            "ret/mean": returns.mean(),
            "ret/std": returns.std(),
            "ret/scale": scale,
            "ret/lo": self.retnorm.lo,
            "ret/hi": self.retnorm.hi,
            "adv/mean": adv.mean(),
            "adv/std": adv.std(),
            "imag/reward": reward.mean(),
            "imag/cont": cont.mean(),
            "imag/weight": weight.mean(),
        }
        if "gate" in traj:
            metrics["imag/gate_open"] = traj["gate"][1:].mean()
        metrics = {k: v.detach().float() for k, v in metrics.items()}
        return actor_loss, critic_loss, metrics, traj
