"""The entropy controller (agents/entropy.py) and the policies' normalised entropies."""

from __future__ import annotations

import math

import pytest
import torch

from s2hwm.agents.entropy import EntropyScale, adapt_scale
from s2hwm.nets.distributions import BoundedNormal, OneHotCategorical


def test_scale_rises_below_the_target_falls_above_and_holds_inside_the_band():
    assert adapt_scale(1.0, 0.2, 0.5) == pytest.approx(1.1)
    assert adapt_scale(1.0, 0.8, 0.5) == pytest.approx(1 / 1.1)
    assert adapt_scale(1.0, 0.5, 0.5) == 1.0
    assert adapt_scale(1.0, 0.52, 0.5) == 1.0  # inside the 10% band
    assert adapt_scale(1e2, 0.0, 0.5) == 1e2  # clipped at the top
    assert adapt_scale(1e-5, 1.0, 0.5) == 1e-5  # and at the bottom


def test_entropy_scale_is_fixed_without_a_target_and_adapts_with_one():
    fixed = EntropyScale(3e-4, 0.0)
    fixed.update(torch.tensor(0.0))
    assert float(fixed()) == pytest.approx(3e-4)
    held = EntropyScale(3e-4, 0.5)
    for _ in range(10):
        held.update(torch.tensor(0.1))
    assert float(held()) == pytest.approx(3e-4 * 1.1**10)
    assert "scale" in held.state_dict()  # saved with the agent


@pytest.mark.parametrize("target", [-0.1, 1.0, 2.0])
def test_entropy_target_outside_zero_one_is_refused(target):
    with pytest.raises(ValueError, match="entropy target"):
        EntropyScale(1e-3, target)


def test_normalized_entropy_of_the_discrete_policy_spans_zero_to_one():
    uniform = OneHotCategorical(torch.zeros(4, 5))
    assert torch.allclose(uniform.normalized_entropy(), torch.ones(4))
    peaked = OneHotCategorical(torch.tensor([[50.0, 0.0, 0.0]]))
    assert float(peaked.normalized_entropy()) < 1e-3
    assert float(OneHotCategorical(torch.tensor([[1.0, 0.0]])).normalized_entropy()) == (
        pytest.approx(float(OneHotCategorical(torch.tensor([[1.0, 0.0]])).entropy()) / math.log(2))
    )


def test_normalized_entropy_of_the_continuous_policy_is_zero_at_min_std_one_at_max_std():
    mean = torch.zeros(2, 3)
    assert torch.allclose(
        BoundedNormal(mean, torch.full((2, 3), -50.0)).normalized_entropy(),
        torch.zeros(2),
        atol=1e-4,
    )
    assert torch.allclose(
        BoundedNormal(mean, torch.full((2, 3), 50.0)).normalized_entropy(), torch.ones(2), atol=1e-4
    )
