"""ETM training segments from accepted boundaries (paper Eq. event-segments).

Adjacent accepted ETM boundaries tau_i < tau_{i+1} define a segment e_i = [tau_i, tau_{i+1})
with duration Delta_i = tau_{i+1} - tau_i and event state x_i = [z_{tau_i}, m_{tau_i}].

Reward indexing: replay row t holds the reward received on *arriving* at obs_t
(docs/architecture.md). The paper's r_{tau_i + k} (k = 0..Delta_i - 1) is the reward of the
transition leaving step tau_i + k, i.e. replay reward[tau_i + k + 1], so
R_i = sum_{t = tau_i + 1}^{tau_{i+1}} reward[t].

A segment is a training target only if its end boundary lies inside the sampled sequence
(docs/design.md §4), it does not start on an episode's last step and it does not end on a reset
(a reset observation is no consequence of the segment).
"""

from __future__ import annotations

import torch
from torch import Tensor


def next_boundary_index(boundary: Tensor) -> Tensor:
    """Index of the first boundary strictly after t: [B, T] bool -> [B, T] long (T if none)."""
    B, T = boundary.shape
    t_idx = torch.arange(T, device=boundary.device).expand(B, T)
    idx = torch.where(boundary, t_idx, torch.full_like(t_idx, T))
    # Shift left by one so position t sees boundaries at s > t, then a reverse running minimum.
    shifted = torch.cat([idx[:, 1:], torch.full_like(idx[:, :1], T)], 1)
    rev_min = torch.flip(torch.cummin(torch.flip(shifted, [1]), 1).values, [1])
    return rev_min


def gather_time(x: Tensor, idx: Tensor) -> Tensor:
    """x [B, T, ...] at time indices idx [B, T] (clamped to T - 1) -> [B, T, ...]."""
    T = x.shape[1]
    idx = idx.clamp(max=T - 1)
    view = idx.reshape(idx.shape + (1,) * (x.dim() - 2)).expand(idx.shape + x.shape[2:])
    return torch.gather(x, 1, view)


def etm_segments(
    boundary: Tensor,
    reward: Tensor,
    is_first: Tensor | None = None,
    is_last: Tensor | None = None,
    is_terminal: Tensor | None = None,
) -> dict[str, Tensor]:
    """ETM targets per segment start.

    boundary, reward, is_first, is_last, is_terminal: [B, T].
    Returns, all [B, T] and meaningful where `valid`:
      valid     bool: t is a boundary tau_i whose segment ends inside the sequence
      end       long: tau_{i+1}
      duration  float: Delta_i
      reward    float: R_i (sum of rewards over the segment's transitions)
      terminal  float: 1 where the segment ends on a terminal step (no continuation)
    """
    boundary = boundary.bool()
    B, T = boundary.shape
    end = next_boundary_index(boundary)
    inside = end < T
    valid = boundary & inside
    if is_last is not None:
        valid = valid & ~is_last.bool()
    end_c = end.clamp(max=T - 1)
    if is_first is not None:
        valid = valid & ~torch.gather(is_first.bool(), 1, end_c)
    t_idx = torch.arange(T, device=boundary.device).expand(B, T)
    cum = torch.cumsum(reward.float(), 1)
    seg_reward = torch.gather(cum, 1, end_c) - cum
    if is_terminal is not None:
        terminal = torch.gather(is_terminal.float(), 1, end_c)
    else:
        terminal = torch.zeros_like(seg_reward)
    zero = torch.zeros_like(seg_reward)
    return {
        "valid": valid,
        "end": end,
        "duration": torch.where(valid, (end - t_idx).float(), zero),
        "reward": torch.where(valid, seg_reward, zero),
        "terminal": torch.where(valid, terminal, zero),
    }


def boundary_targets(boundary: Tensor, x: Tensor) -> tuple[Tensor, Tensor]:
    """State at the *next* accepted boundary after each t: x [B, T, ...] -> ([B, T, ...], valid).

    Used for the goal autoencoder (docs/design.md §5: it encodes h at the next accepted
    boundary of a replayed segment, i.e. what that segment reaches).
    """
    end = next_boundary_index(boundary.bool())
    return gather_time(x, end), end < boundary.shape[1]
