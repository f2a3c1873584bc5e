"""Acceptance rules on hand-made gate sequences with known answers (docs/design.md §3)."""

import torch

from s2hwm.config import EventsConfig
from s2hwm.events.acceptance import (
    ManagerSchedule,
    accept_etm,
    accept_manager,
    etm_step,
    manager_step,
)


def gates(open_steps, T, d=4, width=1):
    """[1, T, d] gates with `width` dims open at the given steps."""
    g = torch.zeros(1, T, d)
    for t in open_steps:
        g[0, t, :width] = 1.0
    return g


def where(mask):
    return torch.nonzero(mask[0]).flatten().tolist()


def test_manager_min_gap_suppresses_close_events():
    g = gates([0, 1, 2, 5, 6, 9], T=12)
    first = torch.zeros(1, 12, dtype=torch.bool)
    first[0, 0] = True
    out = accept_manager(g, first, min_gap=3, max_gap=100, threshold=1.0)
    # 0 (episode start); 1, 2 too close; 5 (gap 5); 6 too close; 9 (gap 4).
    assert where(out) == [0, 5, 9]


def test_manager_max_gap_forces_update_without_events():
    g = gates([], T=10)
    first = torch.zeros(1, 10, dtype=torch.bool)
    first[0, 0] = True
    out = accept_manager(g, first, min_gap=2, max_gap=4, threshold=1.0)
    assert where(out) == [0, 4, 8]


def test_manager_threshold_counts_open_dims():
    g = torch.zeros(1, 8, 4)
    g[0, 3, :1] = 1.0  # one dim: below threshold 2
    g[0, 5, :2] = 1.0  # two dims: accepted
    first = torch.zeros(1, 8, dtype=torch.bool)
    first[0, 0] = True
    out = accept_manager(g, first, min_gap=1, max_gap=100, threshold=2.0)
    assert where(out) == [0, 5]


def test_manager_episode_start_always_accepted_and_resets_counter():
    g = gates([3, 5], T=8)
    first = torch.zeros(1, 8, dtype=torch.bool)
    first[0, 0] = True
    first[0, 4] = True  # reset inside the sequence
    out = accept_manager(g, first, min_gap=3, max_gap=100, threshold=1.0)
    # 3 accepted (gap 3); 4 is a reset (forced, even though gap 1); 5 too close to 4.
    assert where(out) == [0, 3, 4]


def test_manager_sequence_start_not_forced_without_is_first():
    g = gates([1], T=6)
    out = accept_manager(g, None, min_gap=3, max_gap=100, threshold=1.0)
    # since0 = min_gap: an event at t = 1 may be accepted, t = 0 is not forced.
    assert where(out) == [1]


def test_fixed_k_ignores_gates():
    g = gates([1, 2, 3], T=10)
    first = torch.zeros(1, 10, dtype=torch.bool)
    first[0, 0] = True
    out = accept_manager(g, first, min_gap=1, max_gap=100, threshold=1.0, fixed_k=3)
    assert where(out) == [0, 3, 6, 9]


def test_etm_rule_no_min_gap_and_max_len():
    g = gates([2, 3], T=12)
    first = torch.zeros(1, 12, dtype=torch.bool)
    first[0, 0] = True
    out = accept_etm(g, first, threshold=1.0, max_len=4)
    assert where(out) == [0, 2, 3, 7, 11]


def test_etm_rule_episode_ends_are_boundaries():
    g = gates([], T=8)
    first = torch.zeros(1, 8, dtype=torch.bool)
    last = torch.zeros(1, 8, dtype=torch.bool)
    first[0, 0] = first[0, 5] = True
    last[0, 4] = True
    out = accept_etm(g, first, threshold=1.0, max_len=100, is_last=last)
    assert where(out) == [0, 4, 5]


def test_stepwise_matches_sequence_rules():
    torch.manual_seed(0)
    B, T, d = 5, 40, 3
    g = (torch.rand(B, T, d) < 0.15).float()
    first = torch.rand(B, T) < 0.05
    first[:, 0] = True
    cfg = EventsConfig(manager_min_gap=3, manager_max_gap=9, manager_threshold=1.0)
    sched = ManagerSchedule(cfg)
    seq = sched.sequence(g, first)
    since = torch.full((B,), cfg.manager_min_gap)
    steps = []
    for t in range(T):
        acc, since = sched(g[:, t], since, first[:, t])
        steps.append(acc)
    assert torch.equal(torch.stack(steps, 1), seq)
    seq_etm = accept_etm(g, first, threshold=1.0, max_len=6)
    since = torch.ones(B, dtype=torch.long)
    steps = []
    for t in range(T):
        acc, since = etm_step(g[:, t], since, first[:, t], threshold=1.0, max_len=6)
        steps.append(acc)
    assert torch.equal(torch.stack(steps, 1), seq_etm)
    # Gaps respect the bounds wherever no reset intervenes.
    for b in range(B):
        idx = torch.nonzero(seq[b]).flatten()
        for a, c in zip(idx[:-1].tolist(), idx[1:].tolist()):
            if not first[b, c]:
                assert 3 <= c - a <= 9


def test_manager_step_counter_semantics():
    g = torch.tensor([[1.0, 0.0], [1.0, 0.0], [0.0, 0.0]])
    since = torch.tensor([1, 4, 9])
    acc, new = manager_step(g, since, None, min_gap=4, max_gap=9, threshold=1.0)
    assert acc.tolist() == [False, True, True]
    assert new.tolist() == [2, 1, 1]


def test_straight_through_gates_are_read_without_gradient():
    rho = torch.tensor([[[0.3, 0.0, 0.7]]], requires_grad=True)
    hard = (rho > 0).float()
    g = hard + rho - rho.detach()  # straight-through binarisation as the RSSM emits it
    out = accept_etm(g, None, threshold=2.0, max_len=100)
    assert out.tolist() == [[True]]
    g.sum().backward()
    assert torch.allclose(rho.grad, torch.ones_like(rho))
