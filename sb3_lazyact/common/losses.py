"""The policy loss LazyPPO and LazyMAPPO share."""

import torch as th


def standardize(values: th.Tensor) -> th.Tensor:
    """
    :param values: A batch of advantages
    :return: ``(values - mean) / (std + 1e-8)``; unchanged for a batch of one
    """
    if len(values) < 2:
        return values
    return (values - values.mean()) / (values.std() + 1e-8)


def lagrangian_advantage(
    reward_advantages: th.Tensor, cost_advantages: th.Tensor, alpha: float, standardize_terms: bool = False
) -> th.Tensor:
    """
    ``(A_R - alpha * A_C) / (1 + alpha)``: the Lagrangian advantage, scaled to keep its size while alpha moves.

    With ``standardize_terms`` each advantage is standardised over the batch first, so that alpha weighs the
    constraint against the reward in the same units on every task: ``alpha = 1`` gives both the same weight,
    whatever the scale of the rewards (a reward advantage 100 times larger than the cost advantage would
    otherwise need an alpha 100 times larger to move the skip head as much).

    :param reward_advantages: A_R
    :param cost_advantages: A_C
    :param alpha: The Lagrange multiplier
    :param standardize_terms: Standardise A_R and A_C over the batch before combining them
    :return: The combined advantage
    """
    if standardize_terms:
        reward_advantages, cost_advantages = standardize(reward_advantages), standardize(cost_advantages)
    return (reward_advantages - alpha * cost_advantages) / (1.0 + alpha)


def clipped_surrogate_loss(
    terms: list[tuple[th.Tensor, th.Tensor]], clip_range: float, normalize_advantage: bool = True
) -> tuple[th.Tensor, list[float]]:
    """
    PPO's clipped surrogate, summed over terms that each have their own log-ratio and advantage (the factors
    ``pi_k`` and ``pi_a`` of the factored loss, or one joint term).

    :param terms: ``(log pi_new - log pi_old, advantages)`` pairs
    :param clip_range: PPO's clipping range
    :param normalize_advantage: Standardise each term's advantages over the mini-batch
    :return: The loss and the clip fraction of each term
    """
    loss = th.zeros((), device=terms[0][0].device)
    clip_fractions = []
    for log_ratio, advantages in terms:
        if normalize_advantage:
            advantages = standardize(advantages)
        ratio = th.exp(log_ratio)
        clipped = th.clamp(ratio, 1 - clip_range, 1 + clip_range)
        loss = loss - th.min(advantages * ratio, advantages * clipped).mean()
        clip_fractions.append(th.mean((th.abs(ratio - 1) > clip_range).float()).item())
    return loss, clip_fractions
