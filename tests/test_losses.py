from typing import NamedTuple

import pytest
import torch as th

from sb3_lazyact.common.losses import (
    LazyLoss,
    LossCoefficients,
    LossLog,
    clipped_surrogate_loss,
    lagrangian_advantage,
    lazy_ppo_loss,
)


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


@pytest.mark.parametrize("scale", ["reward", "both"])
def test_scaled_lagrangian_advantage_does_not_depend_on_the_reward_scale(scale):
    reward = th.tensor([1.0, -2.0, 0.5, 3.0])
    cost = th.tensor([0.5, 1.5, -1.0, -2.0])
    small = lagrangian_advantage(reward, cost, alpha=1.0, scale=scale)
    large = lagrangian_advantage(100.0 * reward, cost, alpha=1.0, scale=scale)
    th.testing.assert_close(small, large)
    # without scaling, the larger reward scale drowns the cost term
    raw = lagrangian_advantage(100.0 * reward, cost, alpha=1.0)
    assert th.corrcoef(th.stack([raw, reward]))[0, 1] > 0.999
    assert th.corrcoef(th.stack([large, reward]))[0, 1] < 0.99


def test_reward_scale_keeps_a_small_cost_term_small():
    # skip lengths that barely differ give cost advantages near 0: "reward" leaves them near 0, "both" blows them
    # up to the size of the reward term
    reward = th.tensor([1.0, -2.0, 0.5, 3.0, -1.0, 0.2])
    cost = 1e-3 * th.tensor([1.0, -1.0, 1.0, -1.0, 1.0, -1.0])
    reward_only = lagrangian_advantage(reward, cost, alpha=1.0, scale="reward")
    both = lagrangian_advantage(reward, cost, alpha=1.0, scale="both")
    assert th.corrcoef(th.stack([reward_only, reward]))[0, 1] > 0.999
    assert th.corrcoef(th.stack([both, reward]))[0, 1] < 0.9


def test_lagrangian_scale_is_checked():
    with pytest.raises(ValueError, match=r"lagrangian_scale must be one of .*got 'rewards'"):
        lagrangian_advantage(th.zeros(2), th.zeros(2), alpha=1.0, scale="rewards")


class Samples(NamedTuple):
    old_values: th.Tensor
    old_cost_values: th.Tensor
    old_skip_log_prob: th.Tensor
    advantages: th.Tensor
    returns: th.Tensor
    cost_advantages: th.Tensor
    cost_returns: th.Tensor


SAMPLES = Samples(
    old_values=th.zeros(2),
    old_cost_values=th.ones(2),
    old_skip_log_prob=th.zeros(2),
    advantages=th.tensor([1.0, -1.0]),
    returns=th.zeros(2),
    cost_advantages=th.ones(2),
    cost_returns=th.ones(2),
)


def hand_case_loss(**options) -> LazyLoss:
    # alpha 1: Lagrangian advantage ((1 - 1) / 2, (-1 - 1) / 2) = (0, -1); skip ratios (e^0.5, 1), action ratios 1
    coefficients = LossCoefficients(0.2, 0.1, 0.2, 0.5, 2.0, normalize_advantage=False, **options)
    return lazy_ppo_loss(
        SAMPLES,
        old_action_log_prob=th.zeros(2),
        skip_log_prob=th.tensor([0.5, 0.0]),
        action_log_prob=th.zeros(2),
        skip_entropy=th.tensor([0.5, 0.5]),
        action_entropy=th.tensor([1.0, 3.0]),
        values=th.tensor([1.0, 2.0]),
        cost_values=th.tensor([0.0, 1.0]),
        alpha=1.0,
        coefficients=coefficients,
    )


@pytest.mark.parametrize("factored, clip_fractions", [(True, [0.5, 0.0]), (False, [0.5])])
def test_lazy_ppo_loss_by_hand(factored, clip_fractions):
    parts = hand_case_loss(factored=factored)
    # skip term -mean(0 * 1.2, -1 * 1) = 0.5; action term -mean(1, -1) = 0 (joint term: the skip term's ratios)
    assert parts.policy_loss.item() == pytest.approx(0.5)
    assert parts.clip_fractions == clip_fractions
    assert parts.value_loss.item() == pytest.approx((1.0 + 4.0) / 2)
    assert parts.cost_value_loss.item() == pytest.approx((1.0 + 0.0) / 2)
    assert (parts.entropy_loss.item(), parts.skip_entropy_loss.item()) == (-2.0, -0.5)
    # 0.5 + 0.1 * -2 + 0.2 * -0.5 + 0.5 * 2.5 + 2 * 0.5
    assert parts.loss.item() == pytest.approx(2.45)


def test_lazy_ppo_loss_clips_both_value_predictions():
    parts = hand_case_loss(clip_range_vf=0.5)
    # V (1, 2) clipped to 0 +- 0.5: (0.5, 0.5); C (0, 1) clipped to 1 +- 0.5: (0.5, 1)
    assert parts.value_loss.item() == pytest.approx(0.25)
    assert parts.cost_value_loss.item() == pytest.approx(0.125)


def test_loss_log_collects_the_parts():
    log = LossLog()
    log.add(hand_case_loss())
    log.add(hand_case_loss(factored=False))
    assert log.policy_losses == [pytest.approx(0.5)] * 2
    assert log.clip_fractions == [0.5, 0.0, 0.5]
    assert log.entropy_losses == [-2.0, -2.0] and log.cost_value_losses == [0.5, 0.5]
