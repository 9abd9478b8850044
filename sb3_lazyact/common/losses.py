"""The policy loss LazyPPO and LazyMAPPO share."""

import torch as th


def lagrangian_advantage(reward_advantages: th.Tensor, cost_advantages: th.Tensor, alpha: float) -> th.Tensor:
    """
    ``(A_R - alpha * A_C) / (1 + alpha)``: the Lagrangian advantage, scaled to keep its size while alpha moves.

    :param reward_advantages: A_R
    :param cost_advantages: A_C
    :param alpha: The Lagrange multiplier
    :return: The combined advantage
    """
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
        if normalize_advantage and len(advantages) > 1:
            advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
        ratio = th.exp(log_ratio)
        clipped = th.clamp(ratio, 1 - clip_range, 1 + clip_range)
        loss = loss - th.min(advantages * ratio, advantages * clipped).mean()
        clip_fractions.append(th.mean((th.abs(ratio - 1) > clip_range).float()).item())
    return loss, clip_fractions
