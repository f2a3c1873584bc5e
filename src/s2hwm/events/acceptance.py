"""Acceptance rules: event evidence g -> accepted boundaries (docs/design.md §3).

The sparse context emits dimension-wise event evidence g_t in {0, 1}^d (straight-through gates).
Manager scheduling and ETM segment construction apply separate rules to the same evidence
(paper, Sec. Sparse Context Dynamics and Event Boundaries), so their boundaries need not
coincide. Both rules exist as a sequence form (`[B, T]` masks over replayed or imagined
sequences) and as a stepwise form (one step at a time, for acting and imagination); the two
give identical masks, which the tests check.

Counter convention: `since` is the number of steps between the last accepted boundary and the
current step t (so a boundary at t - 1 gives since = 1 at t). After step t, since' = 1 where t
was accepted, else since + 1. At the start of a replayed sequence the last update is unknown;
the caller passes `since0` (default: `min_gap`, i.e. an update may be accepted at t = 0 but is
not forced there unless `is_first`).
"""

from __future__ import annotations

import torch
from torch import Tensor


def event_evidence(g: Tensor) -> Tensor:
    """Number of open gates per step: g [..., d] -> [...] float (no gradient)."""
    return (g.detach() > 0.5).float().sum(-1)


def manager_step(
    g_t: Tensor,
    since: Tensor,
    is_first: Tensor | None = None,
    *,
    min_gap: int,
    max_gap: int,
    threshold: float,
    fixed_k: int = 0,
) -> tuple[Tensor, Tensor]:
    """One step of the manager rule: (g_t [B, d], since [B]) -> (accept [B] bool, since' [B]).

    Accept when sum_i g_{t,i} >= threshold and since >= min_gap, or when since >= max_gap, or at
    an episode start. With fixed_k > 0 the gates are ignored: accept when since >= fixed_k
    (w/o Event-Gated Updates ablation).
    """
    since = since.to(torch.long)
    if fixed_k > 0:
        accept = since >= fixed_k
    else:
        evidence = event_evidence(g_t)
        accept = ((evidence >= threshold) & (since >= min_gap)) | (since >= max_gap)
    if is_first is not None:
        accept = accept | is_first.to(torch.bool)
    new_since = torch.where(accept, torch.ones_like(since), since + 1)
    return accept, new_since


def etm_step(
    g_t: Tensor,
    since: Tensor,
    is_first: Tensor | None = None,
    *,
    threshold: float,
    max_len: int,
) -> tuple[Tensor, Tensor]:
    """One step of the ETM rule: (g_t [B, d], since [B]) -> (accept [B] bool, since' [B]).

    Accept when sum_i g_{t,i} >= threshold (no minimum gap: THICK places a boundary whenever a
    gate opens), when a segment would exceed max_len steps, or at an episode start.
    """
    since = since.to(torch.long)
    accept = (event_evidence(g_t) >= threshold) | (since >= max_len)
    if is_first is not None:
        accept = accept | is_first.to(torch.bool)
    new_since = torch.where(accept, torch.ones_like(since), since + 1)
    return accept, new_since


def _scan(step, g: Tensor, is_first: Tensor | None, since0: Tensor, extra: Tensor | None):
    B, T = g.shape[:2]
    since = since0
    out = []
    for t in range(T):
        first = None if is_first is None else is_first[:, t]
        if extra is not None:
            first = extra[:, t] if first is None else (first.bool() | extra[:, t].bool())
        accept, since = step(g[:, t], since, first)
        out.append(accept)
    return torch.stack(out, 1) if out else torch.zeros(B, 0, dtype=torch.bool, device=g.device)


def _since0(since0: int | Tensor, B: int, device) -> Tensor:
    if isinstance(since0, Tensor):
        return since0.to(device=device, dtype=torch.long)
    return torch.full((B,), int(since0), dtype=torch.long, device=device)


def accept_manager(
    g: Tensor,
    is_first: Tensor | None,
    min_gap: int,
    max_gap: int,
    threshold: float,
    fixed_k: int = 0,
    since0: int | Tensor | None = None,
) -> Tensor:
    """Manager update points: g [B, T, d], is_first [B, T] -> [B, T] bool (docs/design.md §3)."""
    B = g.shape[0]
    start = min_gap if fixed_k <= 0 else fixed_k
    s0 = _since0(start if since0 is None else since0, B, g.device)

    def step(g_t, since, first):
        return manager_step(
            g_t,
            since,
            first,
            min_gap=min_gap,
            max_gap=max_gap,
            threshold=threshold,
            fixed_k=fixed_k,
        )

    return _scan(step, g, is_first, s0, None)


def accept_etm(
    g: Tensor,
    is_first: Tensor | None,
    threshold: float,
    max_len: int,
    is_last: Tensor | None = None,
    since0: int | Tensor = 1,
) -> Tensor:
    """ETM segment boundaries: g [B, T, d], is_first [B, T] -> [B, T] bool (docs/design.md §3).

    With `is_last` given, episode ends are boundaries too (THICK's option), so the segment that
    collects a terminal reward ends inside its own episode instead of at the next reset.
    """
    B = g.shape[0]
    s0 = _since0(since0, B, g.device)

    def step(g_t, since, first):
        return etm_step(g_t, since, first, threshold=threshold, max_len=max_len)

    return _scan(step, g, is_first, s0, is_last)


class ManagerSchedule:
    """Stepwise manager rule bound to an `EventsConfig`, for acting and imagination."""

    def __init__(self, events_cfg):
        self.cfg = events_cfg

    def __call__(
        self, g_t: Tensor, since: Tensor, is_first: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        c = self.cfg
        return manager_step(
            g_t,
            since,
            is_first,
            min_gap=c.manager_min_gap,
            max_gap=c.manager_max_gap,
            threshold=c.manager_threshold,
            fixed_k=c.fixed_k,
        )

    def sequence(self, g: Tensor, is_first: Tensor | None) -> Tensor:
        c = self.cfg
        return accept_manager(
            g, is_first, c.manager_min_gap, c.manager_max_gap, c.manager_threshold, c.fixed_k
        )


def segment_lengths(boundary: Tensor) -> Tensor:
    """Mean gap between consecutive accepted boundaries, [B, T] bool -> scalar (nan if none)."""
    gaps = []
    for row in boundary:
        idx = torch.nonzero(row).flatten()
        if idx.numel() > 1:
            gaps.append((idx[1:] - idx[:-1]).float())
    if not gaps:
        return torch.tensor(float("nan"), device=boundary.device)
    return torch.cat(gaps).mean()
