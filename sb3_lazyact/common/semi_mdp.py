"""What a lazy decision is worth: its constraint cost and the bootstrap of a decision cut by truncation.

Pure functions shared by every lazy algorithm (:class:`sb3_lazyact.LazyPPO`, :class:`sb3_lazyact.LazyMAPPO`); they
work elementwise on floats and numpy arrays alike and keep the caller's dtypes (no conversion happens here).
"""

from typing import TypeVar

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
