"""Argument checks shared by LazyPPO and LazyMAPPO: each names the parameter, the value and what is allowed."""

from collections.abc import Sequence
from typing import Any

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
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
        raise ValueError(f"{name} must be a float > 0, got {value!r}")
    return float(value)
