"""Output distributions and transforms of DreamerV3: symlog, twohot, unimix categoricals, Bernoulli.

All functions are pure and work on any leading shape `[...]`. Losses and log-probabilities are
computed in fp32 (logits are upcast on entry), so bf16 autocast changes only the matmuls.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

TWOHOT_LOW = -20.0  # DreamerV3: bins uniform in symlog space on [-20, 20]
TWOHOT_HIGH = 20.0


def symlog(x: Tensor) -> Tensor:
    """symlog(x) = sign(x) ln(1 + |x|)  (DreamerV3 Eq. 1). [...] -> [...]"""
    return torch.sign(x) * torch.log1p(x.abs())


def symexp(x: Tensor) -> Tensor:
    """symexp(x) = sign(x) (exp|x| - 1), the inverse of symlog. [...] -> [...]"""
    return torch.sign(x) * torch.expm1(x.abs())


# ---------------------------------------------------------------- twohot


def twohot_bins(
    num: int, device=None, low: float = TWOHOT_LOW, high: float = TWOHOT_HIGH
) -> Tensor:
    """The `num` bin centres b_i, uniform on [low, high]. -> [num]"""
    return torch.linspace(low, high, num, device=device)


def twohot_index(
    y: Tensor, num: int, low: float = TWOHOT_LOW, high: float = TWOHOT_HIGH
) -> tuple[Tensor, Tensor]:
    """Lower bin index k and weight w of the upper bin for targets y (clipped to [low, high]).

    twohot(y) puts 1 - w on b_k and w on b_{k+1}, with b_k <= y <= b_{k+1} (DreamerV3 Eq. 9).
    y: [...] -> (k: [...] int64 in [0, num - 2], w: [...] in [0, 1])
    """
    step = (high - low) / (num - 1)
    pos = (y.float().clamp(low, high) - low) / step
    k = pos.floor().clamp(0, num - 2)
    w = (pos - k).clamp(0.0, 1.0)
    return k.long(), w


def twohot_encode(
    y: Tensor, num: int, low: float = TWOHOT_LOW, high: float = TWOHOT_HIGH
) -> Tensor:
    """Dense twohot vector of y (already in symlog space). y: [...] -> [..., num], rows sum to 1."""
    k, w = twohot_index(y, num, low, high)
    out = torch.zeros(*y.shape, num, device=y.device)
    out.scatter_(-1, k.unsqueeze(-1), (1 - w).unsqueeze(-1))
    out.scatter_add_(-1, (k + 1).unsqueeze(-1), w.unsqueeze(-1))
    return out


def twohot_nll(
    logits: Tensor, y: Tensor, low: float = TWOHOT_LOW, high: float = TWOHOT_HIGH
) -> Tensor:
    """-sum_i twohot(y)_i log softmax(logits)_i, without building the dense target.

    logits: [..., K]; y: [...] in symlog space -> [...]
    """
    return twohot_nll_logp(F.log_softmax(logits.float(), -1), y, low, high)


def twohot_nll_logp(
    logp: Tensor, y: Tensor, low: float = TWOHOT_LOW, high: float = TWOHOT_HIGH
) -> Tensor:
    """twohot_nll from log-probabilities logp = log softmax(logits) [..., K]. -> [...]"""
    k, w = twohot_index(y, logp.shape[-1], low, high)
    pair = logp.gather(-1, torch.stack([k, k + 1], -1))  # [..., 2]
    return -((1 - w) * pair[..., 0] + w * pair[..., 1])


def twohot_expectation(
    logits: Tensor, low: float = TWOHOT_LOW, high: float = TWOHOT_HIGH
) -> Tensor:
    """E[b] = sum_i softmax(logits)_i b_i, in symlog space. [..., K] -> [...]"""
    bins = twohot_bins(logits.shape[-1], logits.device, low, high)
    return torch.softmax(logits.float(), -1) @ bins


class TwoHot:
    """Twohot-over-symlog regression head output (reward, critic): mean = symexp(E[b])."""

    def __init__(self, logits: Tensor, transform: bool = True):
        self.logits = logits.float()
        self.transform = transform  # symlog/symexp around the bins

    @property
    def mean(self) -> Tensor:
        m = twohot_expectation(self.logits)
        return symexp(m) if self.transform else m

    mode = mean

    def log_prob(self, x: Tensor) -> Tensor:
        y = symlog(x) if self.transform else x
        return -twohot_nll(self.logits, y)


class MSE:
    """Deterministic regression head: log_prob = -sum of squared errors over `dims` event dims.

    With `transform` the prediction lives in symlog space and `mean` is symexp(pred).
    """

    def __init__(self, pred: Tensor, dims: int = 0, transform: bool = False):
        self.pred = pred.float()
        self.dims = dims
        self.transform = transform

    @property
    def mean(self) -> Tensor:
        return symexp(self.pred) if self.transform else self.pred

    mode = mean

    def log_prob(self, x: Tensor) -> Tensor:
        y = symlog(x) if self.transform else x
        err = torch.square(self.pred - y)
        return -err.sum(tuple(range(-self.dims, 0))) if self.dims else -err


class Bernoulli:
    """Continue head: p(c = 1) = sigmoid(logit)."""

    def __init__(self, logits: Tensor):
        self.logits = logits.float()

    @property
    def mean(self) -> Tensor:
        return torch.sigmoid(self.logits)

    @property
    def mode(self) -> Tensor:
        return (self.logits > 0).float()

    def log_prob(self, x: Tensor) -> Tensor:
        return -F.binary_cross_entropy_with_logits(self.logits, x.float(), reduction="none")


# ---------------------------------------------------------------- categoricals with unimix


def unimix_probs(logits: Tensor, unimix: float) -> Tensor:
    """p = (1 - u) softmax(logits) + u / K  (DreamerV3 unimix). [..., K] -> [..., K]"""
    probs = torch.softmax(logits.float(), -1)
    if unimix > 0:
        probs = (1 - unimix) * probs + unimix / logits.shape[-1]
    return probs


def unimix_logp(logits: Tensor, unimix: float) -> Tensor:
    """log p of the unimix distribution (finite everywhere when unimix > 0). [..., K] -> [..., K]"""
    if unimix > 0:
        return torch.log(unimix_probs(logits, unimix))
    return F.log_softmax(logits.float(), -1)


def exp_noise(shape, device=None, generator=None) -> Tensor:
    """E ~ Exp(1) noise for `race_sample`, drawn once for many steps. -> shape"""
    # u in [0, 1) gives E in (0, inf]: never 0, so p / E is finite or 0 and ties do not occur.
    return -torch.log(torch.rand(shape, device=device, generator=generator))


def race_sample(probs: Tensor, noise: Tensor) -> Tensor:
    """One-hot sample k = argmax_i p_i / E_i with E_i ~ Exp(1) (exponential race = Gumbel-max).

    P(argmax = k) = p_k exactly. probs, noise: [..., K] -> one-hot [..., K] (no gradient).
    """
    score = probs / noise
    return (score == score.amax(-1, keepdim=True)).to(probs.dtype)


def cdf_sample(probs: Tensor, u: Tensor) -> Tensor:
    """One-hot inverse-CDF sample: k = #{j : F_j <= u}, F = cumsum(p), u ~ U[0, 1).

    P(k) = P(F_{k-1} <= u < F_k) = p_k. Needs one uniform per categorical instead of one per
    class (32x fewer random numbers than Gumbel-max for 32 classes).
    probs: [..., K]; u: [...] -> one-hot [..., K] (no gradient)
    """
    classes = torch.arange(probs.shape[-1], device=probs.device)
    return (cdf_index(probs, u).unsqueeze(-1) == classes).to(probs.dtype)


def cdf_index(probs: Tensor, u: Tensor) -> Tensor:
    """The class index of `cdf_sample`. probs: [..., K]; u: [...] -> int64 [...] in [0, K)"""
    K = probs.shape[-1]
    return (probs.cumsum(-1) <= u.unsqueeze(-1)).sum(-1).clamp_(max=K - 1)


def cdf_sample_st(probs: Tensor, u: Tensor) -> Tensor:
    """straight_through(cdf_sample(probs, u), probs). [..., K], [...] -> [..., K]"""
    return straight_through(cdf_sample(probs, u), probs)


def straight_through(sample: Tensor, probs: Tensor) -> Tensor:
    """sample in the forward pass, d/dprobs = identity in the backward pass. [..., K]"""
    return sample + (probs - probs.detach())


def onehot_mode(probs: Tensor) -> Tensor:
    """One-hot of argmax p. [..., K] -> [..., K]"""
    return F.one_hot(probs.argmax(-1), probs.shape[-1]).to(probs.dtype)


def categorical_kl(lhs_logp: Tensor, rhs_logp: Tensor) -> Tensor:
    """KL(p || q) = sum_k p_k (log p_k - log q_k) over the last axis. [..., K] -> [...]"""
    p = lhs_logp.exp()
    return (p * (lhs_logp - rhs_logp)).sum(-1)


def categorical_entropy(logp: Tensor) -> Tensor:
    """H(p) = -sum_k p_k log p_k. [..., K] -> [...]"""
    return -(logp.exp() * logp).sum(-1)


class OneHotCategorical:
    """Discrete policy / latent: unimix categorical with straight-through one-hot samples."""

    def __init__(self, logits: Tensor, unimix: float = 0.0):
        self.unimix = unimix
        self.probs = unimix_probs(logits, unimix)
        # unimix_logp's value, from the probabilities above (one softmax instead of two)
        self.logp = torch.log(self.probs) if unimix > 0 else unimix_logp(logits, unimix)

    @property
    def mode(self) -> Tensor:
        return straight_through(onehot_mode(self.probs), self.probs)

    def sample(self, noise: Tensor | None = None) -> Tensor:
        if noise is None:
            noise = exp_noise(self.probs.shape, self.probs.device)
        return straight_through(race_sample(self.probs, noise), self.probs)

    def log_prob(self, onehot: Tensor) -> Tensor:
        return (self.logp * onehot.float()).sum(-1)

    def entropy(self) -> Tensor:
        return categorical_entropy(self.logp)

    def normalized_entropy(self) -> Tensor:
        """H / log K: 0 deterministic, 1 uniform. [...]"""
        return self.entropy() / math.log(self.probs.shape[-1])


class BoundedNormal:
    """Continuous policy (DreamerV3 'bounded normal'): mean tanh(mu), std in [min_std, max_std]."""

    def __init__(self, mean: Tensor, std_logit: Tensor, min_std: float = 0.1, max_std: float = 1.0):
        self.loc = torch.tanh(mean.float())
        self.std = (max_std - min_std) * torch.sigmoid(std_logit.float() + 2.0) + min_std
        self.min_std, self.max_std = min_std, max_std

    @property
    def mode(self) -> Tensor:
        return self.loc

    def sample(self) -> Tensor:
        """Reparameterised sample (gradients reach loc and std: dynamics backprop)."""
        return self.loc + self.std * torch.randn_like(self.loc)

    def log_prob(self, x: Tensor) -> Tensor:
        z = (x - self.loc) / self.std
        return (-0.5 * z**2 - torch.log(self.std) - 0.5 * math.log(2 * math.pi)).sum(-1)

    def entropy(self) -> Tensor:
        return (0.5 + 0.5 * math.log(2 * math.pi) + torch.log(self.std)).sum(-1)

    def normalized_entropy(self) -> Tensor:
        """Per-dimension entropy between its values at min_std (0) and max_std (1), averaged
        over the action dimensions. [...]"""
        lo, hi = math.log(self.min_std), math.log(self.max_std)
        return ((torch.log(self.std) - lo) / (hi - lo)).mean(-1)
