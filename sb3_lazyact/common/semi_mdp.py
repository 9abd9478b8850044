"""What a lazy decision is worth and spans: its constraint cost, the bootstrap of a decision cut by truncation, and
the conversion of rollout sizes from primitive steps to decisions.

Pure functions shared by every lazy algorithm (:class:`sb3_lazyact.LazyPPO`, :class:`sb3_lazyact.LazyMAPPO`); the
cost and bootstrap work elementwise on floats and numpy arrays alike and keep the caller's dtypes (no conversion
happens here).
"""

from collections.abc import Mapping
from typing import Any, TypeVar

import numpy as np

Numeric = TypeVar("Numeric", float, np.ndarray, np.floating)


def decision_cost(inference_cost: Numeric, primitive_steps: Numeric, cost_type: str, target_skip_ratio: float) -> Numeric:
    """
    The constraint cost of a decision.

    ``"ratio"``: ``c = inference_cost - (1 - eps) * n``, which is zero on average exactly when the skip ratio is
    the target eps (with one inference per decision, ``sum(1 - (1 - eps) n) = 0`` iff
    ``sum(n - 1) / sum(n) = eps``) and so leaves episode length neutral. ``"constant"``: ``c = inference_cost``
    (the LazyAct authors' charge per decision).

    :param inference_cost: Inferences the decision spent (1 per decision)
    :param primitive_steps: n, the primitive steps the decision ran
    :param cost_type: ``"ratio"`` or ``"constant"``
    :param target_skip_ratio: eps, the skip ratio the constraint asks for
    :return: The cost, of the type of ``inference_cost - (1 - eps) * primitive_steps``
    """
    if cost_type == "ratio":
        return inference_cost - (1.0 - target_skip_ratio) * primitive_steps
    return inference_cost


def bootstrap_truncation(
    reward: Numeric, cost: Numeric, discount: Numeric, value: float, cost_value: float, cost_horizon: str
) -> tuple[Numeric, Numeric]:
    """
    Complete the reward and cost of a decision whose episode was truncated (not terminated) at its end, with
    the values of the state it reached: ``R + gamma^n V(s_T)`` and, for ``cost_horizon="discounted"``,
    ``c + gamma^n C(s_T)``. A myopic cost critic charges each decision only its own cost, so there is nothing
    to bootstrap: the cost is returned as it is.

    :param reward: ``sum_i gamma^i r_{t+i}`` over the decision's n primitive steps
    :param cost: The decision's cost (see :func:`decision_cost`)
    :param discount: ``gamma^n``
    :param value: V of the state the truncation left the agent in
    :param cost_value: C of that state
    :param cost_horizon: ``"discounted"`` or ``"myopic"``
    :return: The bootstrapped reward and cost
    """
    reward = reward + discount * value
    if cost_horizon == "discounted":
        cost = cost + discount * cost_value
    return reward, cost


def decisions_per_rollout(primitive_steps: int, target_skip_ratio: float) -> int:
    """
    Convert a rollout length given in primitive steps (a PPO's or a MAPPO's ``n_steps``, where one step is one
    decision) to the ``n_steps`` of a lazy algorithm, which counts decisions: at the target a decision spans
    ``1 / (1 - eps)`` primitive steps, so ``max(1, round(primitive_steps * (1 - eps)))`` decisions span about
    ``primitive_steps`` once the policy skips at the target.

    :param primitive_steps: Rollout length in primitive steps (per env; for LazyMAPPO per agent of each env copy)
    :param target_skip_ratio: eps
    :return: ``n_steps`` in decisions
    """
    return max(1, round(primitive_steps * (1.0 - target_skip_ratio)))


def epochs_at_target(n_epochs: int, target_skip_ratio: float) -> int:
    """
    Convert the epochs per rollout of a policy that decides at every primitive step (a MAPPO's) to those of a lazy
    algorithm that keeps its mini-batch size: a rollout of the same primitive span holds ``1 - eps`` as many
    decisions at the target, so ``1 - eps`` as many mini-batches per epoch, and ``max(1, round(n_epochs / (1 - eps)))``
    epochs keep the number of gradient steps per primitive step (at an equal primitive budget, fewer updates were
    most of a lazy agent's score gap in a prototype measured here).

    :param n_epochs: Epochs per rollout of the policy that skips nothing
    :param target_skip_ratio: eps
    :return: ``n_epochs`` of the lazy algorithm
    """
    return max(1, round(n_epochs / (1.0 - target_skip_ratio)))


def rollout_without_skipping(n_steps: int, n_epochs: int, target_skip_ratio: float) -> tuple[int, int]:
    """
    The inverse of :func:`decisions_per_rollout` and :func:`epochs_at_target`: the rollout length and epochs of a
    phase that decides at every primitive step (LazyMAPPO's unconstrained pre-training, ``k = 0`` throughout) and
    keeps the primitive span per rollout and the gradient steps per primitive step of the lazy settings at the
    target. A rollout of ``n_steps`` decisions spans ``n_steps / (1 - eps)`` primitive steps at the target; without
    skipping that many decisions make ``1 / (1 - eps)`` as many mini-batches, so the epochs scale by ``1 - eps``.
    For LazyMAPPO's settings converted from a MAPPO's (100 steps and 5 epochs give 60 and 8 at eps 0.4), it gives
    the MAPPO's back.

    :param n_steps: Decisions per rollout (per env copy, per agent) of the lazy algorithm
    :param n_epochs: Its epochs per rollout
    :param target_skip_ratio: eps
    :return: ``(max(1, round(n_steps / (1 - eps))), max(1, round(n_epochs * (1 - eps))))``
    """
    return max(1, round(n_steps / (1.0 - target_skip_ratio))), max(1, round(n_epochs * (1.0 - target_skip_ratio)))


def decisions_at_target(primitive_steps: int, batch_size: int, target_skip_ratio: float) -> tuple[int, int]:
    """
    LazyPPO's conversion of a PPO's rollout length and mini-batch size (primitive steps) to decisions: ``n_steps``
    by :func:`decisions_per_rollout`, and the mini-batch scaled by the same factor ``1 - eps`` (at least 2), which
    keeps the number of mini-batches per epoch.

    :param primitive_steps: The PPO's ``n_steps``
    :param batch_size: The PPO's ``batch_size``
    :param target_skip_ratio: eps
    :return: ``(n_steps, batch_size)`` in decisions
    """
    return (
        decisions_per_rollout(primitive_steps, target_skip_ratio),
        max(2, round(batch_size * (1.0 - target_skip_ratio))),
    )


def rollout_batch_size(batch_size: int, n_steps: int, n_streams: int) -> int:
    """
    A converted mini-batch capped at the rollout it is drawn from (rounding in :func:`decisions_at_target` could
    make it larger: CartPole's 256 of 8 envs x 32 steps becomes 51 of 8 x 6 decisions at eps 0.8).

    :param batch_size: Converted mini-batch size (decisions)
    :param n_steps: Decisions per stream per rollout
    :param n_streams: Decision streams of a rollout (envs)
    :return: ``min(batch_size, max(2, n_steps * n_streams))``
    """
    return min(batch_size, max(2, n_steps * n_streams))


def converted_rollout(
    primitive_steps: int, batch_size: int, target_skip_ratio: float, n_streams: int, given: Mapping[str, Any]
) -> tuple[int, int]:
    """
    The rollout and mini-batch ``LazyPPO.from_ppo`` derives from a PPO's: ``n_steps`` and ``batch_size`` as the
    caller gives them (in decisions), else converted by :func:`decisions_at_target`, the converted mini-batch capped
    at the rollout (:func:`rollout_batch_size`, on the ``n_steps`` used).

    :param primitive_steps: The PPO's ``n_steps``
    :param batch_size: The PPO's ``batch_size``
    :param target_skip_ratio: eps
    :param n_streams: Decision streams of a rollout (envs)
    :param given: The caller's settings, which may hold ``n_steps`` and ``batch_size``
    :return: ``(n_steps, batch_size)`` in decisions
    """
    n_steps, converted_batch_size = decisions_at_target(primitive_steps, batch_size, target_skip_ratio)
    n_steps = given.get("n_steps", n_steps)
    if "batch_size" in given:
        return n_steps, given["batch_size"]
    return n_steps, rollout_batch_size(converted_batch_size, n_steps, n_streams)
