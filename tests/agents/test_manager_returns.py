"""Worker/manager segment returns and the event-extended bootstrap, with hand-computed answers."""

import math

import pytest
import torch

from s2hwm.agents.manager_returns import (
    event_bootstrap,
    manager_bootstrap,
    manager_returns,
    maxcos,
    worker_returns,
)


def col(*xs):
    return torch.tensor(xs, dtype=torch.float32).unsqueeze(-1)


def test_maxcos():
    g = torch.tensor([[1.0, 0.0], [2.0, 0.0], [1.0, 0.0]])
    s = torch.tensor([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    # Equal vectors -> 1; half-length state -> 2/4; orthogonal -> 0.
    assert torch.allclose(maxcos(g, s), torch.tensor([1.0, 0.5, 0.0]))


def test_worker_returns_without_switch_is_lambda_return():
    r, c = col(1.0, 2.0, 3.0), col(1.0, 1.0, 1.0)
    v = col(10.0, 20.0, 30.0)  # V(f_1), V(f_2), V(f_3)
    sw = torch.zeros(3, 1, dtype=torch.bool)
    gamma, lam = 0.9, 0.5
    out = worker_returns(r, c, v, sw, gamma, lam)
    r2 = 3 + 0.9 * 30
    r1 = 2 + 0.9 * (0.5 * 20 + 0.5 * r2)
    r0 = 1 + 0.9 * (0.5 * 10 + 0.5 * r1)
    assert torch.allclose(out[:, 0], torch.tensor([r0, r1, r2]))


def test_worker_returns_cut_at_switch():
    r, c = col(1.0, 2.0, 3.0), col(1.0, 1.0, 1.0)
    v = col(10.0, 20.0, 30.0)
    sw = torch.tensor([[False], [True], [False]])  # new goal at state 2
    out = worker_returns(r, c, v, sw, 0.9, 0.5)
    r2 = 3 + 0.9 * 30
    r1 = 2 + 0.9 * 20  # bootstraps from the old goal's value, no lambda across the switch
    r0 = 1 + 0.9 * (0.5 * 10 + 0.5 * r1)
    assert torch.allclose(out[:, 0], torch.tensor([r0, r1, r2]))
    # The later goal's rewards do not leak back: change r2, r0 and r1 stay.
    r_changed = col(1.0, 2.0, 100.0)
    out2 = worker_returns(r_changed, c, v, sw, 0.9, 0.5)
    assert torch.allclose(out2[:2], out[:2])


def test_manager_returns_semi_mdp_segments():
    H, gamma, lam = 4, 0.9, 0.5
    r = col(1.0, 2.0, 3.0, 4.0)
    c = col(1.0, 1.0, 1.0, 1.0)
    v = col(0.0, 0.0, 7.0, 0.0, 0.0)  # V_M(f_t), t = 0..4
    u = torch.tensor([[True], [False], [True], [False], [False]])
    B = torch.tensor([5.0])
    G = manager_returns(r, c, v, u, B, gamma, lam)
    # Second segment [2, 4): R = 3 + 0.9 * 4, discount 0.9^2, ends at H -> B_M.
    g1 = 3 + 0.9 * 4 + 0.9**2 * 5
    # First segment [0, 2): R = 1 + 0.9 * 2, discount 0.9^2, then lambda-mix at t = 2.
    g0 = 1 + 0.9 * 2 + 0.9**2 * ((1 - lam) * 7 + lam * g1)
    assert G[0, 0].item() == pytest.approx(g0, rel=1e-6)
    assert G[2, 0].item() == pytest.approx(g1, rel=1e-6)
    assert G.shape == (H, 1)


def test_manager_returns_continuation_cuts_terminated_future():
    r = col(1.0, 5.0)
    c = col(0.0, 1.0)  # terminal after transition 0
    v = col(0.0, 100.0, 100.0)
    u = torch.tensor([[True], [True], [False]])
    G = manager_returns(r, c, v, u, torch.tensor([100.0]), 0.9, 0.95)
    assert G[0, 0].item() == pytest.approx(1.0)


def test_event_bootstrap_recursion():
    gamma = 0.9
    R = col(1.0, 2.0, 3.0)
    D = col(2.0, 3.0, 1.0)
    V = torch.tensor([10.0])
    out = event_bootstrap(R, D, V, gamma)
    want = 1.0 + gamma**2 * 2.0 + gamma**5 * 3.0 + gamma**6 * 10.0
    assert out.item() == pytest.approx(want, rel=1e-6)
    # With segment continuation: the episode ends after segment 2 with probability 1.
    cont = col(1.0, 0.0, 1.0)
    out_c = event_bootstrap(R, D, V, gamma, cont)
    assert out_c.item() == pytest.approx(1.0 + gamma**2 * 2.0, rel=1e-6)


def test_manager_bootstrap_omega():
    bs = torch.tensor([1.0, 2.0], requires_grad=True)
    be = torch.tensor([3.0, math.nan])
    assert torch.equal(manager_bootstrap(bs, be, 0.0), bs.detach())  # no ETM: B_short only
    assert torch.equal(manager_bootstrap(bs, None, 0.5), bs.detach())
    be = torch.tensor([3.0, 6.0], requires_grad=True)
    assert torch.allclose(manager_bootstrap(bs, be, 1.0), be.detach())
    out = manager_bootstrap(bs, be, 0.5)
    assert torch.allclose(out, torch.tensor([2.0, 4.0]))
    assert not out.requires_grad  # stop-gradient through B_M
