"""Flat DreamerV3 actor-critic trained in imagination (GASDreamerV3; s2hwm_flat with context).

Per update (DreamerV3 Sec. 3): start from every replayed posterior state (detached), imagine
H steps under the policy, predict rewards and continues with the world-model heads, compute
lambda-returns bootstrapped by the critic, normalise advantages by the percentile return
scale, and train
    actor:  REINFORCE  -w_t [log pi(a_t | s_t) sg((R_t - v_t) / S) + eta H(pi(. | s_t))]
            (discrete), or dynamics backprop -w_t (R_t - sg v_t) / S - eta H (continuous);
    critic: twohot NLL of R_t plus slow-critic regulariser -log p(sg(v_slow(s_t))), weighted w_t.
With `repval` > 0 the critic also fits lambda-returns of the replayed sequences' real rewards
(DreamerV3's replay value loss, `returns.replay_value_loss`).
"""

from __future__ import annotations

import copy

import torch
from torch import Tensor, nn

from s2hwm.agents.returns import ReturnNormalizer, discount_weights, lambda_returns
from s2hwm.config import ActorCriticConfig, WorldModelConfig
from s2hwm.nets.distributions import (
    BoundedNormal,
    OneHotCategorical,
    cdf_sample,
    onehot_mode,
    unimix_probs,
)
from s2hwm.nets.layers import MLP
from s2hwm.world_model.heads import ScalarHead
from s2hwm.world_model.world_model import WorldModel


class Actor(nn.Module):
    """pi(a | feat): unimix categorical (discrete) or bounded Normal (continuous)."""

    def __init__(self, in_size: int, action_size: int, discrete: bool, unimix: float, wm_cfg):
        super().__init__()
        self.discrete, self.unimix, self.action_size = discrete, unimix, action_size
        out = action_size if discrete else 2 * action_size
        self.net = MLP(
            in_size, wm_cfg.units, wm_cfg.mlp_layers, out=out, act=wm_cfg.act, norm_kind=wm_cfg.norm
        )

    def forward(self, feat: Tensor) -> OneHotCategorical | BoundedNormal:
        """[..., F] -> distribution over actions [..., A]"""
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

        REINFORCE: the rollout runs without autograd; the loss evaluates the actor again on
        the imagined states in one batched pass. Dynamics backprop: gradients flow through
        the rollout.
        """
        if self.reinforce:
            return wm.imagine(start, lambda feat, t, s: self.actor.act(feat), self.cfg.horizon)

        def policy(feat: Tensor, t: int, state: dict[str, Tensor]) -> Tensor:
            return self.actor(feat).sample().clamp(-1, 1)

        return wm.imagine(start, policy, self.cfg.horizon, grad=True)

    def loss(
        self, wm: WorldModel, start: dict[str, Tensor], start_cont: Tensor
    ) -> tuple[Tensor, Tensor, dict[str, Tensor], dict[str, Tensor]]:
        """Actor and critic losses from imagination.

        start: posterior states [N] (detached inside); start_cont: 1 - is_terminal [N].
        -> actor_loss [], critic_loss [], metrics (detached), trajectory [H+1, N, ...] with
           its lambda-returns traj["return"] [H, N]
        """
        cfg = self.cfg
        traj = self.imagine(wm, start)
        feat = traj["feat"]  # [H+1, N, F]
        H = feat.shape[0] - 1
        with torch.set_grad_enabled(not self.reinforce and torch.is_grad_enabled()):
            reward = wm.heads["reward"](feat[1:]).mean  # [H, N]
            cont = wm.heads["cont"](feat[1:]).mean
        cont_all = torch.cat([start_cont.float().unsqueeze(0), cont], 0)  # [H+1, N]
        weight = discount_weights(cont_all.detach(), cfg.gamma)[:H]

        critic_dist = self.critic(feat[:H].detach())  # trained on s_0..s_{H-1}
        if self.reinforce:
            with torch.no_grad():
                last = self.critic(feat[H:]).mean
            value = torch.cat([critic_dist.mean.detach(), last], 0)  # [H+1, N]
        else:
            value = self.critic(feat).mean  # gradients reach the actor through feat
        returns = lambda_returns(reward, cont, value, cfg.gamma, cfg.lam)  # [H, N]
        scale = self.retnorm.update(returns)
        adv = (returns - value[:H].detach()) / scale

        policy = self.actor(feat[:H].detach() if self.reinforce else feat[:H])
        entropy = policy.entropy()
        if self.reinforce:
            actor_obj = policy.log_prob(traj["action"]) * adv.detach() + cfg.entropy * entropy
        else:
            actor_obj = adv + cfg.entropy * entropy
        actor_loss = -(weight * actor_obj).mean()

        target = returns.detach()
        with torch.no_grad():
            slow = self.slow_critic(feat[:H].detach()).mean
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
        traj["return"] = returns.detach()
        return actor_loss, critic_loss, metrics, traj
