"""Argument checks shared by LazyPPO and LazyMAPPO: each names the parameter, the value and what is allowed."""

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

# Choices of the constructor arguments that LazyPPO and LazyMAPPO share
COST_TYPES = ("ratio", "constant")
COST_HORIZONS = ("myopic", "discounted")
TRAINABLE_CHOICES = ("all", "heads")


def check_choice(name: str, value: Any, choices: Sequence[str]) -> str:
    """
    Check that ``value`` is one of ``choices``.

    :param name: Parameter name, used in the error message
    :param value: Value given by the user
    :param choices: Allowed values
    :return: ``value``
    """
    if value not in choices:
        raise ValueError(f"{name} must be one of {tuple(choices)}, got {value!r}")
    return value


# What each learning-rate decay anneals, for its error message
LR_DECAY_RATES = {"skip_lr_decay": "the skip head's learning rate", "lr_decay": "the learning rate of every parameter"}


def check_lr_decay(name: str, value: Any) -> float:
    """
    Check a decay fraction (``skip_lr_decay``, ``lr_decay``): the last fraction of the constrained phase over which
    a learning rate falls linearly to 0, a float in ``[0, 1]``; ``False`` is 0 (a constant rate) and ``True`` is 1
    (the whole phase). Strings (``"False"``), None and NaN are refused.

    :param name: Name of the parameter, a key of ``LR_DECAY_RATES``
    :param value: Value given by the user
    :return: The fraction as a float
    """
    if isinstance(value, bool | np.bool_):
        return 1.0 if value else 0.0
    if isinstance(value, int | float | np.integer | np.floating) and 0.0 <= float(value) <= 1.0:
        return float(value)
    raise ValueError(
        f"{name} must be True, False or a float in [0, 1] (the last fraction of the constrained phase over "
        f"which {LR_DECAY_RATES[name]} falls linearly to 0; False is 0, True is 1), got {value!r}"
    )


def check_int_at_least(name: str, value: Any, minimum: int, meaning: str = "") -> int:
    """
    Check that ``value`` is an int (not a bool) no smaller than ``minimum``.

    :param name: Parameter name, used in the error message
    :param value: Value given by the user
    :param minimum: Smallest allowed value
    :param meaning: What the parameter counts, added to the message in parentheses
    :return: ``value``
    """
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        note = f" ({meaning})" if meaning else ""
        raise ValueError(f"{name} must be an int >= {minimum}{note}, got {value!r}")
    return value


def check_positive_float(name: str, value: Any) -> float:
    """
    Check that ``value`` is a real number (not a bool) greater than zero.

    :param name: Parameter name, used in the error message
    :param value: Value given by the user
    :return: ``value`` as a float
    """
    if not _is_finite_real(value) or not value > 0:
        raise ValueError(f"{name} must be a finite float > 0, got {value!r}")
    return float(value)


def check_non_negative_float(name: str, value: Any, meaning: str = "") -> float:
    """
    Check that ``value`` is a finite real number (not a bool) no smaller than zero.

    :param name: Parameter name, used in the error message
    :param value: Value given by the user
    :param meaning: What the parameter is, added to the message in parentheses
    :return: ``value`` as a float
    """
    if not _is_finite_real(value) or not value >= 0:
        note = f" ({meaning})" if meaning else ""
        raise ValueError(f"{name} must be a finite float >= 0{note}, got {value!r}")
    return float(value)


def check_skip_ent_coef(value: Any) -> float | Callable[[float], float]:
    """
    Check the skip entropy coefficient: a finite float of either sign (a positive one rewards the entropy of
    ``pi_k``, as SB3's ``ent_coef`` does for the action; a negative one penalises it, so that ``pi_k`` concentrates
    on one skip length per state), or a schedule (a callable of the progress remaining, such as SB3's
    ``LinearSchedule``), whose values are checked each time it is evaluated (:func:`skip_ent_coef_value`).

    :param value: Value given by the user
    :return: ``value`` as a float, or the schedule
    """
    if callable(value):
        return value
    if not _is_finite_real(value):
        raise ValueError(
            f"skip_ent_coef must be a finite float (> 0 rewards the skip entropy, < 0 penalises it) or a schedule "
            f"(a callable of the progress remaining, e.g. stable_baselines3.common.utils.LinearSchedule), got {value!r}"
        )
    return float(value)


def skip_ent_coef_value(skip_ent_coef: float | Callable[[float], float], progress_remaining: float) -> float:
    """
    :param skip_ent_coef: A coefficient checked by :func:`check_skip_ent_coef`
    :param progress_remaining: SB3's progress remaining (1 at the start of ``learn``, 0 at its end)
    :return: The coefficient at ``progress_remaining``
    :raises ValueError: naming ``skip_ent_coef`` if a schedule returns something other than a finite float
    """
    if not callable(skip_ent_coef):
        return float(skip_ent_coef)
    value = skip_ent_coef(progress_remaining)
    if not _is_finite_real(value):
        raise ValueError(
            f"the skip_ent_coef schedule {skip_ent_coef!r} returned {value!r} at progress remaining "
            f"{progress_remaining}: it must return a finite float"
        )
    return float(value)


def check_cost_settings(cost_type: Any, cost_horizon: Any) -> tuple[str, str]:
    """
    Check the decision-cost settings and their combination.

    ``cost_type="constant"`` (1 per decision) with ``cost_horizon="myopic"`` is refused: the myopic cost
    advantage is then ``1 - C(s)``, a function of the state alone, whose expected gradient on the skip
    head is zero, so the multiplier would climb for ever without moving the skip ratio. The authors'
    constant cost works only with a cost critic that sums future decision costs (``"discounted"``).

    :param cost_type: ``"ratio"`` or ``"constant"``
    :param cost_horizon: ``"myopic"`` or ``"discounted"``
    :return: ``(cost_type, cost_horizon)``
    """
    check_choice("cost_type", cost_type, COST_TYPES)
    check_choice("cost_horizon", cost_horizon, COST_HORIZONS)
    if cost_type == "constant" and cost_horizon == "myopic":
        raise ValueError(
            "cost_type='constant' with cost_horizon='myopic' gives a cost advantage 1 - C(s) that does not depend "
            "on the skip length, so the constraint could not move the skip ratio: use cost_type='constant' with "
            "cost_horizon='discounted' (the authors' form), or cost_type='ratio' (the default)"
        )
    return cost_type, cost_horizon


def check_lazy_settings(cost_type: Any, cost_horizon: Any, trainable: Any, skip_lr_scale: Any) -> tuple[str, str, str, float]:
    """
    Check the settings every lazy algorithm has: what a decision costs (see :func:`check_cost_settings`), what
    trains and how fast the skip head learns.

    :param cost_type: ``"ratio"`` or ``"constant"``
    :param cost_horizon: ``"myopic"`` or ``"discounted"``
    :param trainable: ``"all"`` or ``"heads"``
    :param skip_lr_scale: Finite > 0, the factor of the skip head's learning rate
    :return: ``(cost_type, cost_horizon, trainable, skip_lr_scale)``
    """
    cost_type, cost_horizon = check_cost_settings(cost_type, cost_horizon)
    trainable = check_choice("trainable", trainable, TRAINABLE_CHOICES)
    return cost_type, cost_horizon, trainable, check_positive_float("skip_lr_scale", skip_lr_scale)


def _is_real(value: Any) -> bool:
    return not isinstance(value, (bool, np.bool_)) and isinstance(value, (int, float, np.integer, np.floating))


def _is_finite_real(value: Any) -> bool:
    return _is_real(value) and math.isfinite(value)


def check_ppo_arguments(
    learning_rate: Any,
    n_epochs: Any,
    gae_lambda: Any,
    clip_range: Any,
    ent_coef: Any,
    skip_ent_coef: Any,
    vf_coef: Any,
    cost_vf_coef: Any,
    max_grad_norm: Any,
    clip_range_vf: Any = None,
    target_kl: Any = None,
) -> None:
    """
    Check the PPO settings that LazyPPO and LazyMAPPO share, before any env or network is built, so that a
    bad value fails at construction with its name instead of deep inside torch (``n_epochs=0`` would leave
    ``train()`` without a loss, an infinite coefficient would turn the weights into NaN).

    ``learning_rate``, ``clip_range``, ``clip_range_vf`` and ``skip_ent_coef`` may also be schedules (callables of
    the progress remaining), which are not checked here.

    :param learning_rate: Finite >= 0, or a schedule
    :param n_epochs: int >= 1
    :param gae_lambda: Float in [0, 1]
    :param clip_range: Finite > 0, or a schedule
    :param ent_coef: Finite >= 0
    :param skip_ent_coef: Finite, of either sign, or a schedule (see :func:`check_skip_ent_coef`)
    :param vf_coef: Finite >= 0
    :param cost_vf_coef: Finite >= 0
    :param max_grad_norm: Finite > 0
    :param clip_range_vf: None, finite > 0, or a schedule
    :param target_kl: None or finite > 0
    """
    if not callable(learning_rate):
        check_non_negative_float("learning_rate", learning_rate, "0 freezes the weights")
    for name, value in (("clip_range", clip_range), ("clip_range_vf", clip_range_vf)):
        if value is not None and not callable(value):
            check_positive_float(name, value)
    check_int_at_least("n_epochs", n_epochs, 1, "passes over each rollout")
    if not _is_real(gae_lambda) or not 0.0 <= gae_lambda <= 1.0:
        raise ValueError(f"gae_lambda must be a float in [0, 1], got {gae_lambda!r}")
    for name, value in (("ent_coef", ent_coef), ("vf_coef", vf_coef), ("cost_vf_coef", cost_vf_coef)):
        check_non_negative_float(name, value, "a loss coefficient")
    check_skip_ent_coef(skip_ent_coef)
    check_positive_float("max_grad_norm", max_grad_norm)
    if target_kl is not None:
        check_positive_float("target_kl", target_kl)


def check_finite_step(observations: Any, rewards: Any, num_timesteps: int, wrap_hint: str) -> None:
    """
    Refuse non-finite observations or rewards from a training env before they reach the network, where they
    would surface as torch's "invalid logits" error far from their cause.

    :param observations: The env's observations (an array, or a dict of arrays)
    :param rewards: The env's rewards
    :param num_timesteps: Primitive steps so far, for the message
    :param wrap_hint: How to find the step that produced them (e.g. SB3's ``VecCheckNan``), for the message
    :raises ValueError: naming what was not finite
    """
    arrays = list(observations.values()) if isinstance(observations, dict) else [observations]
    for name, values in [("observation", array) for array in arrays] + [("reward", rewards)]:
        values = np.asarray(values)
        if np.issubdtype(values.dtype, np.floating) and not np.all(np.isfinite(values)):
            raise ValueError(
                f"the env returned a non-finite {name} (NaN or inf) near primitive step {num_timesteps}. To find "
                f"the step and action that produced it, {wrap_hint}"
            )
