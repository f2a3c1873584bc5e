"""Returns of the hierarchical policy (docs/design.md §5): pure functions on time-major tensors.

Imagination indexing (time-major, N starts): states t = 0..H; transition t leads from state t
to state t + 1. `reward[t]` and `cont[t]` belong to transition t (reward on arriving at t + 1,
continue probability of state t + 1); `update[t]` marks a manager decision at state t
(update[0] is always a decision).
"""

from __future__ import annotations

import torch
from torch import Tensor


def maxcos(goal: Tensor, state: Tensor, eps: float = 1e-8) -> Tensor:
    """Director's max-cosine goal reward: g.s / max(|g|, |s|)^2, [..., D] x [..., D] -> [...]."""
    norm = torch.maximum(goal.norm(dim=-1), state.norm(dim=-1)).clamp(min=eps)
    return (goal * state).sum(-1) / norm**2


def worker_returns(
    reward: Tensor,
    cont: Tensor,
    value_next: Tensor,
    switch: Tensor,
    gamma: float,
    lam: float,
) -> Tensor:
    """Worker lambda-returns cut at goal switches.

    reward, cont: [H, N] per transition t. value_next: [H, N] = V_W(f_{t+1}, eta_t), the next
    state's value under the goal active during transition t. switch: [H, N] bool = u_{t+1}.
    Where the manager switches goals at t + 1 the target bootstraps from the old goal's value
    and lambda does not carry the new goal's return back across the switch:
      R_t = r_t + gamma c_t V_W(f_{t+1}, eta_t)                                 if u_{t+1}
      R_t = r_t + gamma c_t ((1 - lam) V_W(f_{t+1}, eta_t) + lam R_{t+1})       otherwise
    with R_{H-1} bootstrapping from value_next[H-1]. Returns [H, N], targets for V_W(f_t, eta_t).
    """
    H = reward.shape[0]
    out = [None] * H
    nxt = value_next[-1]
    for t in reversed(range(H)):
        if t == H - 1:
            tail = value_next[t]
        else:
            mixed = (1 - lam) * value_next[t] + lam * nxt
            tail = torch.where(switch[t].bool(), value_next[t], mixed)
        nxt = reward[t] + gamma * cont[t] * tail
        out[t] = nxt
    return torch.stack(out)


def manager_returns(
    reward: Tensor,
    cont: Tensor,
    value: Tensor,
    update: Tensor,
    bootstrap: Tensor,
    gamma: float,
    lam: float,
) -> Tensor:
    """Semi-MDP lambda-returns of the manager over its decision points t_0 = 0 < t_1 < ... <= H.

    reward, cont: [H, N] per transition. value: [H + 1, N] = V_M(f_t). update: [H + 1, N] bool.
    bootstrap: [N] = B_M at H (Eq. manager-bootstrap). Returns G [H, N] for every t; at a
    decision point t_j it equals the segment lambda-return
      G_j = R^M_j + Gamma_j ((1 - lam) V_M(f_{t_{j+1}}) + lam G_{j+1}),  G_last = R^M + Gamma B_M,
      R^M_j = sum_{t=t_j}^{t_{j+1}-1} gamma^{t - t_j} (prod of conts) r^M_t,
      Gamma_j = gamma^{t_{j+1} - t_j} (prod of conts);
    between decision points G_t is the same quantity from t to the segment's end.
    """
    H = reward.shape[0]
    out = [None] * H
    g_next = None
    for t in reversed(range(H)):
        if t == H - 1:
            tail = bootstrap
        else:
            at_decision = (1 - lam) * value[t + 1] + lam * g_next
            tail = torch.where(update[t + 1].bool(), at_decision, g_next)
        g_next = reward[t] + gamma * cont[t] * tail
        out[t] = g_next
    return torch.stack(out)


def event_bootstrap(
    seg_reward: Tensor,
    duration: Tensor,
    final_value: Tensor,
    gamma: float,
    seg_cont: Tensor | None = None,
) -> Tensor:
    """Event-level continuation B_event from K chained ETM steps (docs/design.md §6).

    seg_reward, duration: [K, N] = (R^_j, Delta^_j), j = 1..K; final_value: [N] = V_M at the
    K-th predicted event state. D_j = D_{j-1} + Delta^_j, D_0 = 0:
      B_event = sum_j gamma^{D_{j-1}} C_{j-1} R^_j + gamma^{D_K} C_K V_M.
    seg_cont [K, N] (optional) is the ETM's probability that segment j does not end the episode;
    C_j = prod_{l <= j} seg_cont_l, C_0 = 1 (all ones is exactly the recursion of
    docs/design.md §6).
    """
    K = seg_reward.shape[0]
    D = torch.zeros_like(final_value)
    C = torch.ones_like(final_value)
    total = torch.zeros_like(final_value)
    for j in range(K):
        total = total + gamma**D * C * seg_reward[j]
        D = D + duration[j]
        if seg_cont is not None:
            C = C * seg_cont[j]
    return total + gamma**D * C * final_value


def manager_bootstrap(b_short: Tensor, b_event: Tensor | None, omega: float) -> Tensor:
    """Eq. (manager-bootstrap): B_M = (1 - omega) B_short + omega B_event, no gradient."""
    if b_event is None or omega == 0.0:
        return b_short.detach()
    return ((1.0 - omega) * b_short + omega * b_event).detach()
