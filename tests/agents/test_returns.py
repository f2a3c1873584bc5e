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


def test_replay_returns_hand_computed_across_terminal_truncation_and_reset():
    from s2hwm.agents.returns import replay_returns

    # One replayed window, T = 6: s0 s1 s2(terminal, last) | s3(first) s4(truncated, last)
    # | s5(first). reward[t] arrives at s_t; boot[t] = 10 t; gamma 0.5, lam 0.5.
    reward = torch.tensor([0.0, 1.0, 2.0, 0.0, 4.0, 0.0])[:, None]
    term = torch.tensor([0, 0, 1, 0, 0, 0], dtype=torch.bool)[:, None]
    last = torch.tensor([0, 0, 1, 0, 1, 0], dtype=torch.bool)[:, None]
    boot = torch.arange(6.0)[:, None] * 10
    got = replay_returns(reward, term, last, boot, 0.5, 0.5)[:, 0]
    # R_4 is s4's own (last) return: it reaches into the next episode and is weighted 0 by
    # the caller; R_3 = r_4 + g boot_4 (truncated: bootstrap, no recursion past the end);
    # R_2: weighted 0; R_1 = r_2 (terminal: no bootstrap);
    # R_0 = r_1 + g ((1 - l) boot_1 + l R_1) = 1 + 0.5 (0.5 * 10 + 0.5 * 2) = 4.
    R4 = 0.0 + 0.5 * (0.5 * 50 + 0.5 * 50)
    R3 = 4.0 + 0.5 * 40
    R2 = 0.0 + 0.5 * (0.5 * 30 + 0.5 * R3)
    assert got.tolist() == pytest.approx([4.0, 2.0, R2, R3, R4])


def test_replay_returns_without_episode_ends_are_lambda_returns():
    from s2hwm.agents.returns import replay_returns

    torch.manual_seed(0)
    T, B = 9, 4
    reward, boot = torch.randn(T, B), torch.randn(T, B)
    flags = torch.zeros(T, B, dtype=torch.bool)
    got = replay_returns(reward, flags, flags, boot, 0.99, 0.9)
    want = lambda_returns(reward[1:], torch.ones(T - 1, B), boot, 0.99, 0.9)
    assert torch.allclose(got, want, atol=1e-5)


def test_replay_targets_bootstrap_from_imagination_where_it_started():
    from s2hwm.agents.returns import replay_targets

    B, T = 2, 3
    batch = {
        "reward": torch.zeros(B, T),
        "is_terminal": torch.zeros(B, T, dtype=torch.bool),
        "is_last": torch.zeros(B, T, dtype=torch.bool),
    }
    batch["is_last"][1, 0] = True
    slow = torch.full((T, B), 1.0)
    # Imagination started at flattened positions 2 (b 0, t 2) and 4 (b 1, t 1).
    index, start_return = torch.tensor([2, 4]), torch.tensor([5.0, 7.0])
    ret, weight = replay_targets(slow, batch, index, start_return, 1.0, 0.0)
    # lam 0, gamma 1: R_t = r_{t+1} + boot_{t+1}.
    assert ret[:, 0].tolist() == pytest.approx([1.0, 5.0])
    assert ret[:, 1].tolist() == pytest.approx([7.0, 1.0])
    assert weight[:, 0].tolist() == [1.0, 1.0] and weight[:, 1].tolist() == [0.0, 1.0]
