"""Entropy regularisation held at a target (Director): the bonus scale adapts, not the entropy.

A fixed entropy bonus (DreamerV3's 3e-4) works where advantages are small until reward is
found: the return normaliser divides by max(1, P95 - P5), so sparse returns leave the bonus in
charge and the policy stays broad. The hierarchy's worker is paid a dense goal reward whose
normalised advantages are O(1) from the first update, so a fixed bonus is negligible and the
worker can become deterministic before the task reward is ever seen (docs/design.md §5).
Director holds each policy's normalised entropy near a target instead, by a multiplicative
controller on the bonus scale; this module is that controller. The hierarchy uses it where
`hierarchy.worker_entropy_target` / `manager_entropy_target` > 0 (0.5 for both by default).

Normalised entropy (`normalized_entropy` of the policy distributions in nets/distributions.py)
is 0 for a deterministic policy and 1 for the broadest one the distribution allows.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


def adapt_scale(
    scale: float,
    entropy: float,
    target: float,
    rate: float = 0.1,
    band: float = 0.1,
    low: float = 1e-5,
    high: float = 1e2,
) -> float:
    """One step of the controller: the new bonus scale.

    Below target / (1 + band): scale x (1 + rate); above target x (1 + band): scale / (1 + rate);
    inside the band: unchanged. Clipped to [low, high].
    """
    if entropy < target / (1.0 + band):
        scale = scale * (1.0 + rate)
    elif entropy > target * (1.0 + band):
        scale = scale / (1.0 + rate)
    return min(max(scale, low), high)


class EntropyScale(nn.Module):
    """The entropy bonus scale of one policy: fixed, or adapted to hold a normalised entropy.

    init: the starting (or fixed) scale; target in (0, 1): the normalised entropy to hold, 0 for
    a fixed scale. The scale is a buffer, so it is saved and restored with the agent.
    """

    def __init__(self, init: float, target: float):
        super().__init__()
        if not 0.0 <= target < 1.0:
            raise ValueError(
                f"entropy target {target} is not allowed; allowed: 0 (fixed) or in (0, 1)"
            )
        if init <= 0.0:
            raise ValueError(f"entropy scale {init} is not allowed; allowed: > 0")
        self.target = float(target)
        self.register_buffer("scale", torch.tensor(float(init)))

    def forward(self) -> Tensor:
        """The current scale (a 0-d tensor, no gradient)."""
        return self.scale

    @torch.no_grad()
    def update(self, normalized_entropy: Tensor) -> None:
        """Adapt the scale to the mean normalised entropy of the last update (no-op if fixed)."""
        if self.target > 0.0:
            self.scale.fill_(adapt_scale(float(self.scale), float(normalized_entropy), self.target))


__all__ = ["EntropyScale", "adapt_scale"]
