import math

import pytest
import torch

from s2hwm.world_model.losses import (
    kl_balanced,
    kl_dyn_rep,
    sparsity_loss,
)

P = [0.5, 0.5]
Q = [0.25, 0.75]
KL1 = 0.5 * math.log(2.0) + 0.5 * math.log(0.5 / 0.75)  # KL(P || Q), one latent


def logp(rows, requires_grad=True):
    return torch.log(torch.tensor(rows)).requires_grad_(requires_grad)


def test_free_bits_clip_below_one_nat():
    post, prior = logp([P]), logp([Q])
    loss, dyn, rep = kl_dyn_rep(post, prior, free_bits=1.0, dyn_scale=0.5, rep_scale=0.1)
    assert dyn.item() == pytest.approx(KL1) and rep.item() == pytest.approx(KL1)
    assert loss.item() == pytest.approx(0.6)  # both terms clipped to 1 nat
    loss.backward()
    assert post.grad.abs().max() == 0 and prior.grad.abs().max() == 0


def test_no_free_bits_gives_scaled_kl():
    loss, _, _ = kl_dyn_rep(logp([P]), logp([Q]), free_bits=0.0, dyn_scale=0.5, rep_scale=0.1)
    assert loss.item() == pytest.approx(0.6 * KL1)


def test_free_bits_apply_after_summing_over_latents():
    # 8 latents of KL1 each: the sum (1.15 nats) exceeds 1, although each latent is below.
    post, prior = logp([P] * 8), logp([Q] * 8)
    loss, dyn, _ = kl_dyn_rep(post, prior, free_bits=1.0, dyn_scale=0.5, rep_scale=0.1)
    assert dyn.item() == pytest.approx(8 * KL1)
    assert loss.item() == pytest.approx(0.6 * 8 * KL1)
    loss.backward()
    assert post.grad.abs().sum() > 0


def test_dyn_trains_prior_and_rep_trains_posterior():
    post, prior = logp([P]), logp([Q])
    loss, _, _ = kl_dyn_rep(post, prior, free_bits=0.0, dyn_scale=1.0, rep_scale=0.0)
    loss.backward()
    assert post.grad.abs().max() == 0 and prior.grad.abs().max() > 0
    post, prior = logp([P]), logp([Q])
    loss, _, _ = kl_dyn_rep(post, prior, free_bits=0.0, dyn_scale=0.0, rep_scale=1.0)
    loss.backward()
    assert post.grad.abs().max() > 0 and prior.grad.abs().max() == 0


def test_dreamerv2_balancing_value():
    loss, _, _ = kl_balanced(logp([P]), logp([Q]), alpha=0.8, scale=2.0, free_bits=0.0)
    assert loss.item() == pytest.approx(2.0 * KL1)


def test_sparsity_is_mean_gate():
    assert sparsity_loss(torch.tensor([[1.0, 0.0], [1.0, 1.0]])).item() == 0.75


def test_sparsity_free_changes_per_sequence():
    # g [T=4, B=2, M=2]: sequence 0 opens one dim at one step (0.5 changes), sequence 1 opens
    # both dims at two steps (2 changes).
    g = torch.zeros(4, 2, 2)
    g[1, 0, 0] = 1.0
    g[0, 1] = g[3, 1] = 1.0
    assert sparsity_loss(g, free=0.0).item() == pytest.approx(g.mean().item())
    # free 1: sequence 0 is charged the free amount (1, no gradient), sequence 1 its 2 changes.
    assert sparsity_loss(g, free=1.0).item() == pytest.approx((1.0 + 2.0) / 2 / 4)
    gg = g.clone().requires_grad_(True)
    sparsity_loss(gg, free=1.0).backward()
    assert gg.grad[:, 0].abs().sum() == 0 and (gg.grad[:, 1] > 0).all()


def test_sparsity_per_step_charges_an_event_once():
    # g [T=2, B=1, M=4]: step 0 opens one dim, step 1 all four: per gate 5/8, per step 1.
    g = torch.zeros(2, 1, 4)
    g[0, 0, 1] = 1.0
    g[1, 0] = 1.0
    assert sparsity_loss(g).item() == pytest.approx(5 / 8)
    assert sparsity_loss(g, unit="step").item() == pytest.approx(1.0)
    assert sparsity_loss(g, free=1.0, unit="step").item() == pytest.approx(2 / 2)
    gg = g.clone().requires_grad_(True)
    sparsity_loss(gg, unit="step").backward()
    assert gg.grad[0, 0].tolist() == [0.0, 0.5, 0.0, 0.0]  # the one open dim of step 0
    assert gg.grad[1, 0].sum().item() == pytest.approx(0.5)  # one of step 1's tied dims
    with pytest.raises(ValueError, match="'dims'"):
        sparsity_loss(g, unit="dims")


def test_dual_ascent_step_direction_size_and_clip():
    from s2hwm.world_model.losses import dual_ascent_log_weight

    def step(rate: float) -> float:
        return float(dual_ascent_log_weight(torch.tensor(0.0), torch.tensor(rate), 0.1, 0.05))

    assert step(0.2) == pytest.approx(0.05) and step(0.15) == pytest.approx(0.025)
    assert step(0.05) == pytest.approx(-0.025) and step(0.0) == pytest.approx(-0.05)
    assert step(0.9) == pytest.approx(0.05)  # clipped at +-1 relative error
    assert step(0.1) == 0.0


def test_discounted_returns_stop_at_terminals_new_episodes_and_the_sequence_end():
    from s2hwm.world_model.losses import discounted_returns

    # one column, T = 6: episode A = steps 0-2 (terminal at 2), episode B = steps 3-5 (cut)
    reward = torch.tensor([[0.0], [0.0], [1.0], [0.0], [2.0], [0.0]])
    cont = torch.tensor([[1.0], [1.0], [0.0], [1.0], [1.0], [1.0]])
    first = torch.tensor([[True], [False], [False], [True], [False], [False]])
    g = discounted_returns(reward, cont, first, 0.5)[:, 0]
    assert g.tolist() == pytest.approx([0.25, 0.5, 1.0, 1.0, 2.0, 0.0])
    # a new episode without a terminal before it (a truncation) also stops the sum
    cont_trunc = torch.ones(6, 1)
    g = discounted_returns(reward, cont_trunc, first, 0.5)[:, 0]
    assert g[2].item() == 1.0 and g[0].item() == pytest.approx(0.25)
    # discount 0 is the reward itself
    assert torch.equal(discounted_returns(reward, cont, first, 0.0), reward)
