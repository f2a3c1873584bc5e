import pytest
import torch

from s2hwm.agents.returns import (
    ReturnNormalizer,
    discount_weights,
    ema,
    lambda_returns,
    percentiles,
    return_scale,
)


def naive_lambda_returns(reward, cont, value, gamma, lam):
    H = reward.shape[0]
    out = torch.zeros_like(reward)
    nxt = value[H]
    for t in reversed(range(H)):
        nxt = reward[t] + gamma * cont[t] * ((1 - lam) * value[t + 1] + lam * nxt)
        out[t] = nxt
    return out


def test_lambda_returns_hand_computed():
    # H = 2, one trajectory: r = (1, 2), c = (1, 0.5), v = (0, 10, 20), gamma 0.9, lam 0.5.
    reward = torch.tensor([[1.0], [2.0]])
    cont = torch.tensor([[1.0], [0.5]])
    value = torch.tensor([[0.0], [10.0], [20.0]])
    # R_1 = 2 + 0.9 * 0.5 * 20 = 11;  R_0 = 1 + 0.9 * (0.5 * 10 + 0.5 * 11) = 10.45
    out = lambda_returns(reward, cont, value, 0.9, 0.5)
    assert out[:, 0].tolist() == pytest.approx([10.45, 11.0])


def test_lambda_returns_against_naive_loop_and_limits():
    torch.manual_seed(0)
    H, N = 15, 7
    reward, cont, value = torch.randn(H, N), torch.rand(H, N), torch.randn(H + 1, N)
    for lam in (0.0, 0.95, 1.0):
        got = lambda_returns(reward, cont, value, 0.997, lam)
        assert torch.allclose(got, naive_lambda_returns(reward, cont, value, 0.997, lam), atol=1e-5)
    td0 = lambda_returns(reward, cont, value, 0.9, 0.0)
    assert torch.allclose(td0, reward + 0.9 * cont * value[1:], atol=1e-6)


def test_discount_weights_stop_after_terminal():
    cont = torch.tensor([[1.0], [1.0], [0.0], [1.0]])
    w = discount_weights(cont, 0.5)[:, 0]
    assert w.tolist() == pytest.approx([1.0, 0.5, 0.0, 0.0])


def test_percentiles_ema_and_limit():
    x = torch.arange(101, dtype=torch.float32)  # 0..100
    lo, hi = percentiles(x, 0.05, 0.95)
    assert lo.item() == pytest.approx(5.0) and hi.item() == pytest.approx(95.0)
    assert ema(torch.tensor(0.0), torch.tensor(10.0), 0.99).item() == pytest.approx(0.1)
    assert return_scale(torch.tensor(0.0), torch.tensor(0.3), 1.0).item() == 1.0
    assert return_scale(torch.tensor(1.0), torch.tensor(4.0), 1.0).item() == 3.0


def test_return_normalizer_tracks_the_range():
    norm = ReturnNormalizer(decay=0.99, low=0.05, high=0.95, limit=1.0)
    x = torch.arange(101, dtype=torch.float32)
    scale = norm.update(x)
    assert norm.lo.item() == pytest.approx(0.05) and norm.hi.item() == pytest.approx(0.95)
    assert scale.item() == 1.0  # range 0.9 < limit
    for _ in range(2000):
        scale = norm.update(x)
    assert scale.item() == pytest.approx(90.0, rel=1e-3)
    assert set(norm.state_dict()) == {"lo", "hi"}
