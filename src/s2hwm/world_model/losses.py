"""World-model loss terms as pure functions (DreamerV3 Eq. 5; DreamerV2 KL balancing; THICK L0).

Inputs are log-probabilities of the (unimix) categoricals, [..., S, K]; KLs are summed over the
S latents *before* free bits are applied (DreamerV3).
"""

from __future__ import annotations

import torch
from torch import Tensor

from s2hwm.nets.distributions import categorical_kl


def kl_value(post_logp: Tensor, prior_logp: Tensor) -> Tensor:
    """KL(q || p) summed over latents. [..., S, K] x2 -> [...]"""
    return categorical_kl(post_logp, prior_logp).sum(-1)


def kl_dyn_rep(
    post_logp: Tensor,
    prior_logp: Tensor,
    free_bits: float = 1.0,
    dyn_scale: float = 0.5,
    rep_scale: float = 0.1,
) -> tuple[Tensor, Tensor, Tensor]:
    """DreamerV3 Eq. 5: dyn * max(1, KL(sg q || p)) + rep * max(1, KL(q || sg p)).

    post_logp, prior_logp: [..., S, K] -> (loss [...], dyn KL [...], rep KL [...])
    """
    dyn = kl_value(post_logp.detach(), prior_logp)
    rep = kl_value(post_logp, prior_logp.detach())
    loss = dyn_scale * dyn.clamp(min=free_bits) + rep_scale * rep.clamp(min=free_bits)
    return loss, dyn, rep


def kl_balanced(
    post_logp: Tensor,
    prior_logp: Tensor,
    alpha: float = 0.8,
    scale: float = 1.0,
    free_bits: float = 0.0,
) -> tuple[Tensor, Tensor, Tensor]:
    """DreamerV2 KL balancing: scale * (alpha KL(sg q || p) + (1 - alpha) KL(q || sg p)).

    Free nats (if any) are applied to each term per step. -> (loss, dyn KL, rep KL) [...]
    """
    dyn = kl_value(post_logp.detach(), prior_logp)
    rep = kl_value(post_logp, prior_logp.detach())
    loss = scale * (alpha * dyn.clamp(min=free_bits) + (1 - alpha) * rep.clamp(min=free_bits))
    return loss, dyn, rep


def kl_loss(post_logp: Tensor, prior_logp: Tensor, cfg) -> tuple[Tensor, Tensor, Tensor]:
    """Dispatch on `cfg.kl_balance`: >= 0 is DreamerV2 balancing, else DreamerV3 dyn/rep."""
    if cfg.kl_balance >= 0:
        return kl_balanced(post_logp, prior_logp, cfg.kl_balance, cfg.kl_scale, cfg.free_bits)
    return kl_dyn_rep(post_logp, prior_logp, cfg.free_bits, cfg.dyn_scale, cfg.rep_scale)


def sparsity_loss(gate: Tensor, free: float = 0.0, unit: str = "gate") -> Tensor:
    """L0 penalty on the gates g [T, B, M] (THICK; paper Eq. sparse-context-update). -> []

    unit "gate": a step's cost is mean_M g (THICK: each open dim costs 1 / M); "step": a
    step's cost is max_M g (a step with any open gate, what the acceptance rules count as an
    event, costs 1 however many dims open; the gradient reaches the open dims through the max).
    free = 0: the mean of the step costs. free > 0: per sequence, the summed step costs are
    free up to `free`: mean_B(max(sum_T cost, free)) / T, so that many changes cost nothing.
    """
    if unit not in ("gate", "step"):
        raise ValueError(f"sparsity unit {unit!r}; allowed: 'gate', 'step'")
    if free <= 0 and unit == "gate":
        return gate.mean()
    cost = gate.mean(-1) if unit == "gate" else gate.amax(-1)  # [T, B]
    if free <= 0:
        return cost.mean()
    per_seq = cost.sum(0).clamp(min=free)  # [B]
    return per_seq.mean() / gate.shape[0]


def discounted_returns(reward: Tensor, cont: Tensor, is_first: Tensor, discount: float) -> Tensor:
    """G_t = r_t + discount * cont_t * [not is_first_{t+1}] * G_{t+1}, G at the last step = r.

    reward [T, B] (row t: the reward of arriving at t), cont [T, B] (1 - is_terminal),
    is_first [T, B] -> G [T, B]. Returns stop at a terminal step, at the step before a new
    episode starts inside the sequence, and at the sequence's end (a truncated sum there).
    """
    keep = cont.float().clone()
    keep[:-1] = keep[:-1] * (~is_first[1:].bool()).float()
    out = torch.empty_like(reward, dtype=torch.float32)
    acc = reward[-1].float()
    out[-1] = acc
    for t in range(reward.shape[0] - 2, -1, -1):
        acc = reward[t].float() + discount * keep[t] * acc
        out[t] = acc
    return out


def dual_ascent_log_weight(log_weight: Tensor, rate: Tensor, target: float, lr: float) -> Tensor:
    """One dual-ascent step on log(lambda) towards a constraint rate ~ target:
    log lambda + lr * clip((rate - target) / target, -1, 1). Scalars [] -> []

    Above the target the weight grows (fewer gates open), below it shrinks; multiplicative, so
    lambda stays positive and a step is the same relative change at any scale.
    """
    error = ((rate - target) / target).clamp(-1.0, 1.0)
    return log_weight + lr * error
