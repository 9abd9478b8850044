"""The losses of the lazy algorithms: the factored clipped policy loss LazyPPO and LazyMAPPO share, LazyIMPALA's
policy-gradient loss on V-trace advantages; two entropies and two value losses in each."""

from typing import NamedTuple, Protocol

import torch as th
from torch.nn import functional as F


def standardize(values: th.Tensor) -> th.Tensor:
    """
    :param values: A batch of advantages
    :return: ``(values - mean) / (std + 1e-8)``; unchanged for a batch of one
    """
    if len(values) < 2:
        return values
    return (values - values.mean()) / (values.std() + 1e-8)


LAGRANGIAN_SCALES = ("reward", "both", "none")


def lagrangian_advantage(
    reward_advantages: th.Tensor, cost_advantages: th.Tensor, alpha: float, scale: str = "none"
) -> th.Tensor:
    """
    ``(A_R - alpha * A_C) / (1 + |alpha|)``: the Lagrangian advantage, scaled to keep its size while alpha moves
    (alpha is negative only under a band constraint, see :class:`sb3_lazyact.LagrangianCallback`).

    ``scale`` sets the units in which alpha weighs the cost against the reward:

    - ``"reward"``: A_R is standardised over the batch, A_C is left in the cost's own units (inferences, see
      :func:`sb3_lazyact.common.semi_mdp.decision_cost`). alpha is then the price of one inference in standard
      deviations of the reward advantage, the same on every task whatever the scale of its rewards, and the cost
      term keeps its true size when the skip lengths barely vary.
    - ``"both"``: A_R and A_C are both standardised. The cost term is then blown up to unit size even when the
      skip lengths differ little between decisions, so a small alpha pushes every state to skip more (measured on
      CartPole-v1 at eps 0.8: the skip ratio reached the target and the score collapsed to a normalised 0.1).
    - ``"none"``: raw advantages: alpha is in reward units and the value that holds a target depends on the task
      (from 2 on CartPole to 17 on LunarLander).

    :param reward_advantages: A_R
    :param cost_advantages: A_C
    :param alpha: The Lagrange multiplier
    :param scale: ``"reward"``, ``"both"`` or ``"none"`` (see above)
    :return: The combined advantage
    """
    if scale not in LAGRANGIAN_SCALES:
        raise ValueError(f"lagrangian_scale must be one of {LAGRANGIAN_SCALES}, got {scale!r}")
    if scale in ("reward", "both"):
        reward_advantages = standardize(reward_advantages)
    if scale == "both":
        cost_advantages = standardize(cost_advantages)
    return (reward_advantages - alpha * cost_advantages) / (1.0 + abs(alpha))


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


class LazySamples(Protocol):
    """What :func:`lazy_ppo_loss` reads from a mini-batch (the rollout buffers' samples of both algorithms have it)."""

    old_values: th.Tensor
    old_cost_values: th.Tensor
    old_skip_log_prob: th.Tensor
    advantages: th.Tensor
    returns: th.Tensor
    cost_advantages: th.Tensor
    cost_returns: th.Tensor


class LossCoefficients(NamedTuple):
    """
    The settings of :func:`lazy_ppo_loss`.

    :param clip_range: PPO's clipping range of the probability ratios
    :param ent_coef: Weight of the action factor's entropy
    :param skip_ent_coef: Weight of the skip factor's entropy
    :param vf_coef: Weight of the reward value loss
    :param cost_vf_coef: Weight of the cost value loss
    :param normalize_advantage: Standardise each policy term's advantages over the mini-batch
    :param factored: Clip the skip and action factors separately (see :func:`lazy_ppo_loss`); False: one joint term
    :param lagrangian_scale: The units of alpha: ``"reward"``, ``"both"`` or ``"none"`` (see
        :func:`lagrangian_advantage`)
    :param clip_range_vf: Clip both value predictions to ``old +- clip_range_vf`` (None: no clipping)
    """

    clip_range: float
    ent_coef: float
    skip_ent_coef: float
    vf_coef: float
    cost_vf_coef: float
    normalize_advantage: bool = True
    factored: bool = True
    lagrangian_scale: str = "none"
    clip_range_vf: float | None = None


class LazyLoss(NamedTuple):
    """The loss of one mini-batch and its parts (tensors), with the clip fraction of each policy term."""

    loss: th.Tensor
    policy_loss: th.Tensor
    value_loss: th.Tensor
    cost_value_loss: th.Tensor
    entropy_loss: th.Tensor
    skip_entropy_loss: th.Tensor
    clip_fractions: list[float]


def _clipped_value(values: th.Tensor, old_values: th.Tensor, clip_range_vf: float | None) -> th.Tensor:
    if clip_range_vf is None:
        return values
    return old_values + th.clamp(values - old_values, -clip_range_vf, clip_range_vf)


def weighted_loss(
    policy_loss: th.Tensor,
    value_loss: th.Tensor,
    cost_value_loss: th.Tensor,
    action_entropy: th.Tensor,
    skip_entropy: th.Tensor,
    coefficients: LossCoefficients,
    clip_fractions: list[float],
) -> LazyLoss:
    """
    ``L = L_pi + ent_coef * (-H_a) + skip_ent_coef * (-H_k) + vf_coef * L_V + cost_vf_coef * L_C``, the total of
    every lazy loss.

    :param policy_loss: L_pi
    :param value_loss: The reward critic's loss
    :param cost_value_loss: The cost critic's loss
    :param action_entropy: Entropy of the action factor, per decision
    :param skip_entropy: Entropy of the skip factor, per decision
    :param coefficients: The weights
    :param clip_fractions: Clip fraction of each policy term (empty where nothing is clipped)
    :return: The loss and its parts
    """
    entropy_loss = -th.mean(action_entropy)
    skip_entropy_loss = -th.mean(skip_entropy)
    loss = (
        policy_loss
        + coefficients.ent_coef * entropy_loss
        + coefficients.skip_ent_coef * skip_entropy_loss
        + coefficients.vf_coef * value_loss
        + coefficients.cost_vf_coef * cost_value_loss
    )
    return LazyLoss(loss, policy_loss, value_loss, cost_value_loss, entropy_loss, skip_entropy_loss, clip_fractions)


def lazy_ppo_loss(
    samples: LazySamples,
    old_action_log_prob: th.Tensor,
    skip_log_prob: th.Tensor,
    action_log_prob: th.Tensor,
    skip_entropy: th.Tensor,
    action_entropy: th.Tensor,
    values: th.Tensor,
    cost_values: th.Tensor,
    alpha: float,
    coefficients: LossCoefficients,
    old_log_prob: th.Tensor | None = None,
) -> LazyLoss:
    """
    The LazyAct PPO loss of one mini-batch of decisions:

    ``L = L_pi + ent_coef * (-H_a) + skip_ent_coef * (-H_k) + vf_coef * MSE(R, V) + cost_vf_coef * MSE(C_ret, C)``.

    Factored (``coefficients.factored``): ``L_pi`` is the clipped surrogate of the skip factor ``pi_k(k | s)``
    with the Lagrangian advantage ``(A_R - alpha A_C) / (1 + alpha)`` plus that of the action factor
    ``pi_a(a | s, k)`` with ``A_R`` alone (the decision cost depends on k only, so its advantage would only add
    variance to the action's gradient); otherwise one clipped ratio of the joint probability with the
    Lagrangian advantage (the LazyAct paper's form).

    :param samples: The mini-batch: old values, old skip log-probability, advantages and returns of both critics
    :param old_action_log_prob: ``log pi_a(a | s, k)`` when the decision was made
    :param skip_log_prob: ``log pi_k(k | s)`` under the current policy
    :param action_log_prob: ``log pi_a(a | s, k)`` under the current policy
    :param skip_entropy: Entropy of the skip factor, per decision
    :param action_entropy: Entropy of the action factor, per decision
    :param values: V under the current critic, shape ``(batch,)``
    :param cost_values: C under the current critic, shape ``(batch,)``
    :param alpha: The Lagrange multiplier
    :param coefficients: Clipping and loss weights
    :param old_log_prob: ``log pi(k, a | s)`` when the decision was made, for the joint term; default
        ``old_skip_log_prob + old_action_log_prob``
    :return: The loss and its parts
    """
    reward_advantages = samples.advantages
    lagrangian_advantages = lagrangian_advantage(
        reward_advantages, samples.cost_advantages, alpha, coefficients.lagrangian_scale
    )
    if coefficients.factored:
        terms = [
            (skip_log_prob - samples.old_skip_log_prob, lagrangian_advantages),
            (action_log_prob - old_action_log_prob, reward_advantages),
        ]
    else:
        if old_log_prob is None:
            old_log_prob = samples.old_skip_log_prob + old_action_log_prob
        terms = [(skip_log_prob + action_log_prob - old_log_prob, lagrangian_advantages)]
    policy_loss, clip_fractions = clipped_surrogate_loss(terms, coefficients.clip_range, coefficients.normalize_advantage)
    values_pred = _clipped_value(values, samples.old_values, coefficients.clip_range_vf)
    cost_values_pred = _clipped_value(cost_values, samples.old_cost_values, coefficients.clip_range_vf)
    value_loss = F.mse_loss(samples.returns, values_pred)
    cost_value_loss = F.mse_loss(samples.cost_returns, cost_values_pred)
    return weighted_loss(policy_loss, value_loss, cost_value_loss, action_entropy, skip_entropy, coefficients, clip_fractions)


def lazy_policy_gradient_loss(
    skip_log_prob: th.Tensor,
    action_log_prob: th.Tensor,
    skip_entropy: th.Tensor,
    action_entropy: th.Tensor,
    values: th.Tensor,
    cost_values: th.Tensor,
    advantages: th.Tensor,
    cost_advantages: th.Tensor,
    value_targets: th.Tensor,
    cost_value_targets: th.Tensor,
    alpha: float,
    coefficients: LossCoefficients,
) -> LazyLoss:
    """
    The LazyAct actor-critic loss of one batch of off-policy-corrected decisions (LazyIMPALA's, with V-trace
    advantages and targets, see :func:`sb3_lazyact.common.buffers.semi_mdp_vtrace`):

    ``L = L_pi + ent_coef * (-H_a) + skip_ent_coef * (-H_k) + vf_coef * MSE(vs, V) + cost_vf_coef * MSE(vs_C, C)``.

    Factored (``coefficients.factored``): ``L_pi = -mean(log pi_k(k | s) A_L) - mean(log pi_a(a | s, k) A_R)``,
    ``A_L`` the Lagrangian advantage of :func:`lagrangian_advantage` (the skip factor carries the constraint, the
    action factor the reward alone, as in :func:`lazy_ppo_loss`); otherwise ``-mean(log pi(k, a | s) A_L)``. With
    ``normalize_advantage`` the reward advantage of the action factor is standardised over the batch
    (``lagrangian_scale`` decides the units of ``A_L``). The advantages and targets carry no gradient.
    ``coefficients.clip_range`` is unused (no ratio is clipped: V-trace truncates the importance weights).

    :param skip_log_prob: ``log pi_k(k | s)`` under the current policy
    :param action_log_prob: ``log pi_a(a | s, k)`` under the current policy
    :param skip_entropy: Entropy of the skip factor, per decision
    :param action_entropy: Entropy of the action factor, per decision
    :param values: V under the current critic, shape ``(batch,)``
    :param cost_values: C under the current critic, shape ``(batch,)``
    :param advantages: Policy-gradient advantages of the reward, A_R
    :param cost_advantages: Policy-gradient advantages of the cost, A_C (in inferences)
    :param value_targets: Targets of the reward critic (V-trace's vs)
    :param cost_value_targets: Targets of the cost critic
    :param alpha: The Lagrange multiplier
    :param coefficients: Loss weights and the units of alpha
    :return: The loss and its parts (no clip fractions)
    """
    advantages = advantages.detach()
    cost_advantages = cost_advantages.detach()
    lagrangian_advantages = lagrangian_advantage(advantages, cost_advantages, alpha, coefficients.lagrangian_scale)
    if coefficients.factored:
        reward_advantages = standardize(advantages) if coefficients.normalize_advantage else advantages
        policy_loss = -(skip_log_prob * lagrangian_advantages).mean() - (action_log_prob * reward_advantages).mean()
    else:
        policy_loss = -((skip_log_prob + action_log_prob) * lagrangian_advantages).mean()
    value_loss = F.mse_loss(value_targets.detach(), values)
    cost_value_loss = F.mse_loss(cost_value_targets.detach(), cost_values)
    return weighted_loss(policy_loss, value_loss, cost_value_loss, action_entropy, skip_entropy, coefficients, [])


class LossLog:
    """The parts of :class:`LazyLoss` over the mini-batches of one ``train()`` call, as floats, for logging."""

    def __init__(self) -> None:
        self.policy_losses: list[float] = []
        self.value_losses: list[float] = []
        self.cost_value_losses: list[float] = []
        self.entropy_losses: list[float] = []
        self.skip_entropy_losses: list[float] = []
        self.clip_fractions: list[float] = []

    def add(self, loss: LazyLoss) -> None:
        """
        :param loss: One mini-batch's loss
        """
        self.policy_losses.append(loss.policy_loss.item())
        self.value_losses.append(loss.value_loss.item())
        self.cost_value_losses.append(loss.cost_value_loss.item())
        self.entropy_losses.append(loss.entropy_loss.item())
        self.skip_entropy_losses.append(loss.skip_entropy_loss.item())
        self.clip_fractions.extend(loss.clip_fractions)
