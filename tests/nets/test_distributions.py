import math

import pytest
import torch

from s2hwm.nets.distributions import (
    TwoHot,
    categorical_kl,
    cdf_sample,
    exp_noise,
    race_sample,
    straight_through,
    symexp,
    symlog,
    twohot_bins,
    twohot_encode,
    twohot_expectation,
    twohot_nll,
    unimix_logp,
    unimix_probs,
)


def test_symlog_values_and_round_trip():
    x = torch.tensor([-1e6, -10.0, -1.0, 0.0, 0.5, 3.0, 1e6], dtype=torch.float64)
    assert torch.allclose(symlog(x), torch.sign(x) * torch.log(1 + x.abs()))
    assert torch.allclose(symexp(symlog(x)), x, rtol=1e-10)
    assert symlog(torch.tensor(math.e - 1)).item() == pytest.approx(1.0)


def test_twohot_weights_sum_to_one_and_give_the_mean():
    y = torch.linspace(-25, 25, 1001)
    enc = twohot_encode(y, 255)
    assert torch.allclose(enc.sum(-1), torch.ones_like(y))
    assert ((enc > 0).sum(-1) <= 2).all()
    mean = enc @ twohot_bins(255)
    assert torch.allclose(mean, y.clamp(-20, 20), atol=1e-4)


def test_twohot_clips_out_of_range_targets():
    enc = twohot_encode(torch.tensor([100.0, -100.0]), 255)
    assert enc[0, -1] == 1 and enc[1, 0] == 1
    assert enc[0, :-1].sum() == 0 and enc[1, 1:].sum() == 0


def test_twohot_nll_matches_dense_cross_entropy():
    torch.manual_seed(0)
    logits = torch.randn(7, 255)
    y = torch.randn(7) * 5
    dense = -(twohot_encode(y, 255) * torch.log_softmax(logits, -1)).sum(-1)
    assert torch.allclose(twohot_nll(logits, y), dense, atol=1e-5)


def test_twohot_gradient_is_that_of_two_gathers():
    """The critic's two twohot terms on one log-softmax (return target + slow-critic
    regulariser): the loss and the logits' gradient bit for bit those of plain gathers,
    targets at and beyond the bin range included."""
    from s2hwm.nets.distributions import twohot_index, twohot_nll_logp

    def reference(logp, y):
        k, w = twohot_index(y, logp.shape[-1])
        lo = logp.gather(-1, k.unsqueeze(-1)).squeeze(-1)
        hi = logp.gather(-1, (k + 1).unsqueeze(-1)).squeeze(-1)
        return -((1 - w) * lo + w * hi)

    torch.manual_seed(1)
    logits = torch.randn(5, 64, 255, requires_grad=True)
    y1 = torch.randn(5, 64) * 8
    y1[0, :4] = torch.tensor([-20.0, 20.0, 100.0, -100.0])
    y2 = y1 + torch.randn(5, 64) * 0.01  # mostly the same bins as y1
    grads = []
    for nll in (twohot_nll_logp, reference):
        logp = torch.log_softmax(logits, -1)
        loss = (nll(logp, y1) + 0.3 * nll(logp, y2)).mean()
        grads.append((loss, *torch.autograd.grad(loss, logits)))
    assert torch.equal(grads[0][0], grads[1][0]) and torch.equal(grads[0][1], grads[1][1])


def test_twohot_head_mean_in_symexp_space_and_zero_at_uniform():
    assert TwoHot(torch.zeros(3, 255)).mean.abs().max() < 1e-5
    target = torch.tensor([2.5, -300.0])
    logits = torch.log(twohot_encode(symlog(target), 255) + 1e-12)
    assert torch.allclose(TwoHot(logits).mean, target, rtol=1e-3)
    assert torch.allclose(twohot_expectation(logits), symlog(target), atol=1e-4)


def test_unimix_floor_and_normalisation():
    torch.manual_seed(0)
    logits = torch.randn(5, 32, 32) * 20
    p = unimix_probs(logits, 0.01)
    assert (p >= 0.01 / 32 - 1e-9).all()
    assert torch.allclose(p.sum(-1), torch.ones(5, 32))
    assert torch.allclose(unimix_logp(logits, 0.01).exp(), p, atol=1e-6)
    assert torch.isfinite(unimix_logp(logits, 0.01)).all()


def test_race_sample_is_one_hot_with_the_right_frequencies():
    torch.manual_seed(0)
    probs = torch.tensor([0.1, 0.2, 0.3, 0.4]).expand(40000, 4)
    s = race_sample(probs, exp_noise(probs.shape))
    assert (s.sum(-1) == 1).all()
    assert torch.allclose(s.mean(0), probs[0], atol=0.01)


def test_cdf_sample_is_one_hot_with_the_right_frequencies():
    torch.manual_seed(0)
    probs = torch.tensor([0.1, 0.2, 0.3, 0.4]).expand(40000, 4)
    s = cdf_sample(probs, torch.rand(40000))
    assert (s.sum(-1) == 1).all()
    assert torch.allclose(s.mean(0), probs[0], atol=0.01)
    edge = cdf_sample(torch.tensor([[0.5, 0.5]]), torch.tensor([0.9999999]))
    assert edge.tolist() == [[0.0, 1.0]]  # u above a rounded-down total still picks a class


def test_straight_through_gradient_is_identity():
    probs = torch.tensor([0.2, 0.8], requires_grad=True)
    hard = torch.tensor([1.0, 0.0])
    out = straight_through(hard, probs)
    assert torch.equal(out.detach(), hard)
    (out * torch.tensor([3.0, 5.0])).sum().backward()
    assert torch.equal(probs.grad, torch.tensor([3.0, 5.0]))


def test_categorical_kl_known_value():
    p = torch.log(torch.tensor([0.5, 0.5]))
    q = torch.log(torch.tensor([0.25, 0.75]))
    expected = 0.5 * math.log(2.0) + 0.5 * math.log(0.5 / 0.75)
    assert categorical_kl(p, q).item() == pytest.approx(expected, rel=1e-6)
    assert categorical_kl(p, p).item() == pytest.approx(0.0, abs=1e-7)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_twohot_mean_without_autograd_leaves_log_prob_its_gradient(dtype):
    """TwoHot.mean under no_grad (the critic's value) and then log_prob with autograd (its
    loss): the loss still reaches the logits."""
    raw = torch.randn(4, 255).to(dtype).requires_grad_()
    dist = TwoHot(raw)
    with torch.no_grad():
        mean = dist.mean
    torch.testing.assert_close(mean, TwoHot(raw.detach()).mean)
    (grad,) = torch.autograd.grad(-dist.log_prob(torch.ones(4)).sum(), raw)
    assert grad.abs().sum() > 0


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_onehot_categorical_log_prob_and_entropy_are_unimix_logps(dtype):
    """OneHotCategorical takes log p from its unimix probabilities (one softmax): the REINFORCE
    loss and its gradient bit for bit those of unimix_logp's own softmax."""
    from s2hwm.nets.distributions import OneHotCategorical, categorical_entropy

    torch.manual_seed(0)
    raw = torch.randn(15, 64, 9).to(dtype).requires_grad_()
    a = torch.nn.functional.one_hot(torch.randint(0, 9, (15, 64)), 9).float()
    adv = torch.randn(15, 64)
    dist = OneHotCategorical(raw, 0.01)
    got = -(dist.log_prob(a) * adv + 3e-4 * dist.entropy()).mean()
    logp = unimix_logp(raw, 0.01)
    want = -((logp * a).sum(-1) * adv + 3e-4 * categorical_entropy(logp)).mean()
    (g_got,) = torch.autograd.grad(got, raw)
    (g_want,) = torch.autograd.grad(want, raw)
    assert torch.equal(got, want) and torch.equal(g_got, g_want)
