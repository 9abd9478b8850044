import pytest
import torch as th

from sb3_lazyact.common.losses import clipped_surrogate_loss, lagrangian_advantage


def test_lagrangian_advantage():
    combined = lagrangian_advantage(th.tensor([2.0, 0.0]), th.tensor([1.0, -1.0]), alpha=3.0)
    th.testing.assert_close(combined, th.tensor([(2.0 - 3.0) / 4.0, 3.0 / 4.0]))


def test_clipped_surrogate_loss_sums_its_terms_and_clips():
    advantages = th.tensor([1.0, -1.0])
    # ratios e^0.5 ~ 1.65 (clipped to 1.2 for the positive advantage) and 1
    terms = [(th.tensor([0.5, 0.0]), advantages), (th.zeros(2), advantages)]
    loss, clip_fractions = clipped_surrogate_loss(terms, clip_range=0.2, normalize_advantage=False)
    assert loss.item() == pytest.approx(-(1.2 - 1.0) / 2 - 0.0)
    assert clip_fractions == [0.5, 0.0]


def test_standardized_lagrangian_advantage_does_not_depend_on_the_reward_scale():
    reward = th.tensor([1.0, -2.0, 0.5, 3.0])
    cost = th.tensor([0.1, 0.3, -0.2, -0.4])
    small = lagrangian_advantage(reward, cost, alpha=1.0, standardize_terms=True)
    large = lagrangian_advantage(100.0 * reward, cost, alpha=1.0, standardize_terms=True)
    th.testing.assert_close(small, large)
    # without standardising, the larger reward scale drowns the cost term
    raw = lagrangian_advantage(100.0 * reward, cost, alpha=1.0)
    assert th.corrcoef(th.stack([raw, reward]))[0, 1] > 0.999
    assert th.corrcoef(th.stack([large, reward]))[0, 1] < 0.99
