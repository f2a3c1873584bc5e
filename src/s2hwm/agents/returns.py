"""Returns and return normalisation for actor-critic learning in imagination (DreamerV3).

Time-major indexing over an imagined trajectory s_0..s_H (s_0 = a replayed posterior state):
    reward[t] = r_{t+1}  (reward on arriving at s_{t+1}), t = 0..H-1     [H, N]
    cont[t]   = c_{t+1}  (1 - P(s_{t+1} terminal)),       t = 0..H-1     [H, N]
    value[t]  = v(s_t),                                   t = 0..H       [H+1, N]
These functions are pure and used by the flat agent and the hierarchy (manager/worker).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


def lambda_returns(reward: Tensor, cont: Tensor, value: Tensor, gamma: float, lam: float) -> Tensor:
    """R_t = r_{t+1} + gamma c_{t+1} ((1 - lam) v_{t+1} + lam R_{t+1}), R_H = v_H.

    DreamerV3 Eq. (lambda-return). reward, cont: [H, N]; value: [H+1, N] -> returns [H, N]
    """
    disc = gamma * cont
    # Everything but the recursive term in one vectorised op; the scan adds lam * disc * R_{t+1}.
    return _backward_scan(reward + disc * (1 - lam) * value[1:], disc * lam, value[-1])


def _backward_scan(base: Tensor, coef: Tensor, last: Tensor) -> Tensor:
    """R_t = base_t + coef_t R_{t+1} for t = H-1..0, R_H = last. base, coef [H, N] -> [H, N]"""
    out = []
    for t in range(base.shape[0] - 1, -1, -1):
        last = torch.addcmul(base[t], coef[t], last)
        out.append(last)
    return torch.stack(out[::-1])


def replay_returns(
    reward: Tensor, is_terminal: Tensor, is_last: Tensor, boot: Tensor, gamma: float, lam: float
) -> Tensor:
    """Lambda-returns over a replayed sequence (DreamerV3's replay value loss).

    Replay indexing, time-major: reward[t] = r_t (received on arriving at s_t), is_terminal[t]
    and is_last[t] flags of s_t, boot[t] = a value estimate of s_t; windows may span episodes.
        R_t = r_{t+1} + gamma (1 - term_{t+1}) ((1 - l_{t+1}) boot_{t+1} + l_{t+1} R_{t+1}),
        l_{t+1} = lam (1 - last_{t+1}),  R_{T-1} = boot_{T-1},
    so a return never reaches past the last step of its episode (a terminal step adds its
    reward only; a truncated last step bootstraps from boot). R_t at a step that is itself last
    mixes in the next episode: its loss weight must be 0 (`1 - is_last`).
    All inputs [T, B] -> returns [T - 1, B] for t = 0..T-2.
    """
    live = gamma * (1.0 - is_terminal[1:].float())
    mix = lam * (1.0 - is_last[1:].float())
    return _backward_scan(reward[1:] + live * (1.0 - mix) * boot[1:], live * mix, boot[-1])


@torch.no_grad()
def replay_targets(
    slow_value: Tensor,
    batch: dict[str, Tensor],
    start_index: Tensor,
    start_return: Tensor,
    gamma: float,
    lam: float,
) -> tuple[Tensor, Tensor]:
    """Targets and weights of the replay value loss for a critic over a replayed batch.

    Each step s_t is bootstrapped by the imagination return R_0 of the rollout that started
    there (DreamerV3), or by the slow critic's value where none did.
    slow_value [T, B] (the slow critic on the batch's posterior features); batch: reward,
    is_terminal, is_last [B, T]; start_index [N] into the flattened B x T; start_return [N].
    -> (returns [T - 1, B], weights [T - 1, B]: 0 on last steps)
    """
    T, B = slow_value.shape
    boot = slow_value.float().transpose(0, 1).reshape(B * T).clone()
    boot[start_index] = start_return.float()
    boot = boot.view(B, T).transpose(0, 1)
    flags = [batch[k].transpose(0, 1) for k in ("reward", "is_terminal", "is_last")]
    ret = replay_returns(flags[0].float(), flags[1], flags[2], boot, gamma, lam)
    return ret, 1.0 - flags[2][:-1].float()


def replay_value_loss(
    critic: nn.Module,
    slow_critic: nn.Module,
    feat: Tensor,
    batch: dict[str, Tensor],
    start_index: Tensor,
    start_return: Tensor,
    gamma: float,
    lam: float,
    slow_reg: float,
) -> tuple[Tensor, Tensor]:
    """DreamerV3's replay value loss for a twohot critic and its slow copy (ScalarHeads):
    NLL of `replay_targets` plus -slow_reg log p(sg(v_slow(s_t))), weighted 0 on last steps.

    feat: posterior features [B, T, F] (detached here); batch: reward, is_terminal, is_last
    [B, T]; start_index [N] into the flattened B x T, start_return [N]: where imagination
    started and its R_0. -> (loss [], mean replay return [])
    """
    feat = feat.detach().transpose(0, 1)  # [T, B, F]
    dist = critic(feat[:-1])
    with torch.no_grad():
        slow = slow_critic(feat).mean
    ret, weight = replay_targets(slow, batch, start_index, start_return, gamma, lam)
    nll = -dist.log_prob(ret) - slow_reg * dist.log_prob(slow[:-1])
    return (weight * nll).mean(), ret.mean()


def discount_weights(cont: Tensor, gamma: float) -> Tensor:
    """Loss weights w_t = gamma^t prod_{k<=t} c_k: zero once a terminal state is reached.

    cont: [H+1, N] with cont[0] = 1 - is_terminal(s_0) and cont[t] = c_t -> [H+1, N]
    """
    disc = torch.full_like(cont, gamma)
    disc[0] = 1.0
    return torch.cumprod(disc * cont, 0)


def percentiles(x: Tensor, low: float, high: float) -> tuple[Tensor, Tensor]:
    """Empirical quantiles (linear interpolation) of all entries of x. [...] -> ([], [])"""
    q = torch.tensor([low, high], device=x.device, dtype=torch.float32)
    lo, hi = torch.quantile(x.detach().float().flatten(), q)
    return lo, hi


def ema(old: Tensor, new: Tensor, decay: float) -> Tensor:
    """decay * old + (1 - decay) * new."""
    return decay * old + (1 - decay) * new


def return_scale(lo: Tensor, hi: Tensor, limit: float) -> Tensor:
    """S = max(limit, P95 - P5): divide advantages by S (DreamerV3 return normalisation)."""
    return torch.clamp(hi - lo, min=limit)


class ReturnNormalizer(nn.Module):
    """EMA of the return percentiles (P5, P95); `update(returns)` -> scale S.

    State (buffers `lo`, `hi`, zero-initialised like DreamerV3) is saved with the agent.
    """

    def __init__(
        self, decay: float = 0.99, low: float = 0.05, high: float = 0.95, limit: float = 1.0
    ):
        super().__init__()
        self.decay, self.low, self.high, self.limit = decay, low, high, limit
        self.register_buffer("lo", torch.zeros(()))
        self.register_buffer("hi", torch.zeros(()))

    @torch.no_grad()
    def update(self, returns: Tensor) -> Tensor:
        lo, hi = percentiles(returns, self.low, self.high)
        self.lo.copy_(ema(self.lo, lo, self.decay))
        self.hi.copy_(ema(self.hi, hi, self.decay))
        return self.scale()

    def scale(self) -> Tensor:
        return return_scale(self.lo, self.hi, self.limit)
