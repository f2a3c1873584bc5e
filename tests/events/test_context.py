"""Gated context update of the world model's RSSM (paper Eq. sparse-context-update).

The context cell belongs to world_model/rssm.py; these tests pin the equation the events code
relies on: m_t = rho_t * m~_t + (1 - rho_t) * m_{t-1}, g_t = ST(rho_t).
"""

import torch

from s2hwm.config import make_config
from s2hwm.world_model.rssm import RSSM, binary_gate


def test_binary_gate_forward_is_binary_and_gradient_is_identity():
    rho = torch.tensor([0.0, 0.2, 0.9, 0.0], requires_grad=True)
    g = binary_gate(rho)
    assert g.tolist() == [0.0, 1.0, 1.0, 0.0]
    (g * torch.tensor([1.0, 2.0, 3.0, 4.0])).sum().backward()
    assert rho.grad.tolist() == [1.0, 2.0, 3.0, 4.0]


def test_context_update_keeps_closed_dims_and_mixes_open_ones():
    cfg = make_config("s2hwm", "debug").world_model
    rssm = RSSM(cfg, embed_size=8, action_size=2).eval()
    M = rssm.msize
    with torch.no_grad():
        rssm.ctx.weight.zero_()
        cand = torch.linspace(-0.9, 0.9, M)
        gate_pre = torch.full((M,), -1.0)  # closed: ReLU(tanh(-1)) = 0
        gate_pre[:3] = torch.tensor([0.2, 0.5, 3.0])  # open with known rho
        rssm.ctx.bias.copy_(torch.cat([torch.atanh(cand), gate_pre]))
    prev = rssm.initial(2)
    prev["context"] = torch.randn(2, M)
    out = rssm._core(prev, torch.zeros(2, 2))
    m, rho, g, m_prev = out["context"], out["rho"], out["gate"], prev["context"]
    want_rho = torch.relu(torch.tanh(gate_pre)).expand(2, M)
    assert torch.allclose(rho, want_rho)
    assert torch.allclose(m, want_rho * cand + (1 - want_rho) * m_prev, atol=1e-6)
    assert torch.equal(m[:, 3:], m_prev[:, 3:])  # closed gates leave the context unchanged
    assert g[:, :3].eq(1).all() and g[:, 3:].eq(0).all()


def test_gate_noise_only_in_training():
    """Gate noise flips some near-zero gates in training mode; eval mode is deterministic."""
    cfg = make_config("s2hwm", "debug", {"world_model": {"gate_noise": 1.0}}).world_model
    rssm = RSSM(cfg, embed_size=8, action_size=2)
    with torch.no_grad():
        rssm.ctx.weight.zero_()
        rssm.ctx.bias.zero_()  # gate pre-activation 0: open exactly where the noise is > 0
    prev = rssm.initial(256)
    action = torch.zeros(256, 2)
    torch.manual_seed(0)
    train = rssm.train()._core(prev, action)["gate"]
    evals = [rssm.eval()._core(prev, action)["gate"] for _ in range(2)]
    assert 0.3 < train.mean() < 0.7
    assert torch.equal(evals[0], evals[1]) and evals[0].sum() == 0
