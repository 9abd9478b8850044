"""
Action masks in sb3-contrib's conventions (``env.action_masks()``, ``ActionMasker``, ``get_action_masks``), for
the action a lazy decision repeats.

A mask covers the *inner* action only (the skip length is never masked), in sb3-contrib's layout: one boolean per
choice, ``Discrete(n)``: ``n`` entries; ``MultiDiscrete(nvec)``: ``sum(nvec)`` entries, the choices of each
component after those of the one before; ``MultiBinary(n)``: ``2 n`` entries (value 0, value 1 of each bit).
True means allowed.
"""

from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from sb3_contrib.common.maskable.utils import EXPECTED_METHOD_NAME, get_action_masks, is_masking_supported

MASKABLE_ACTION_SPACES = (spaces.Discrete, spaces.MultiDiscrete, spaces.MultiBinary)
# What info["lazyact"]["stop"] says about why a repeat ended
STOP_REPEAT_DONE = "repeat_done"
STOP_TERMINATED = "terminated"
STOP_TRUNCATED = "truncated"
STOP_ACTION_MASKED = "action_masked"

__all__ = [
    "EXPECTED_METHOD_NAME",
    "MASKABLE_ACTION_SPACES",
    "STOP_ACTION_MASKED",
    "STOP_REPEAT_DONE",
    "STOP_TERMINATED",
    "STOP_TRUNCATED",
    "action_mask_size",
    "check_action_masks",
    "env_action_masks",
    "get_action_masks",
    "is_action_allowed",
    "is_masking_supported",
    "masks_as_tensor",
]


def action_mask_size(action_space: spaces.Space) -> int:
    """
    Number of entries of one action mask of ``action_space`` (sb3-contrib's layout, see the module docstring).

    :param action_space: An env's action space, or the flat inner space of a LazyAct policy (``MultiDiscrete``)
    :return: The mask size
    :raises ValueError: for a space masks do not apply to (``Box``, ...), naming it
    """
    if isinstance(action_space, spaces.Discrete):
        return int(action_space.n)
    if isinstance(action_space, spaces.MultiDiscrete):
        return int(np.sum(action_space.nvec))
    if isinstance(action_space, spaces.MultiBinary):
        return 2 * int(np.prod(action_space.shape))
    raise ValueError(
        f"action masks apply to Discrete, MultiDiscrete and MultiBinary action spaces, got action space {action_space}; "
        "an env with a continuous action space must not define action_masks() (nor be wrapped in ActionMasker)"
    )


def check_action_masks(masks: Any, action_space: spaces.Space, batch_size: int, parameter: str = "action_masks") -> np.ndarray:
    """
    Check a batch of action masks and return it as booleans of shape ``(batch_size, mask size)``.

    :param masks: One mask per row (or one mask for a batch of one), booleans or 0 / 1
    :param action_space: The action space the masks are for
    :param batch_size: Rows expected (observations in the batch)
    :param parameter: The parameter's name, for the error message
    :return: The masks
    :raises ValueError: for masks on a space they do not apply to, of the wrong size, or with values other than
        booleans / 0 / 1, naming the parameter, what was given and what is allowed
    """
    size = action_mask_size(action_space)
    array = np.asarray(masks.cpu() if isinstance(masks, th.Tensor) else masks)
    if array.dtype == object or array.size != batch_size * size:
        raise ValueError(
            f"{parameter} must hold {size} booleans per observation for action space {action_space} (sb3-contrib's "
            f"layout), i.e. shape ({batch_size}, {size}) for {batch_size} observation(s); got shape {array.shape}"
        )
    if array.dtype != np.bool_:
        if not (np.issubdtype(array.dtype, np.number) and np.isin(array, (0, 1)).all()):
            raise ValueError(f"{parameter} must be booleans (or 0 / 1), got values {np.unique(array)[:8]!r}")
        array = array.astype(bool)
    array = array.reshape(batch_size, size)
    if not array.any(axis=1).all():
        raise ValueError(f"{parameter}: row {int(np.flatnonzero(~array.any(axis=1))[0])} allows no action at all")
    return array


def masks_as_tensor(
    masks: Any, action_space: spaces.Space, batch_size: int, device: th.device | str = "cpu", parameter: str = "action_masks"
) -> th.Tensor:
    """
    :func:`check_action_masks`, as a boolean tensor on ``device``.

    :param masks: The masks
    :param action_space: The action space they are for
    :param batch_size: Rows expected
    :param device: Device of the tensor
    :param parameter: The parameter's name, for error messages
    :return: Boolean tensor of shape ``(batch_size, mask size)``
    """
    return th.as_tensor(check_action_masks(masks, action_space, batch_size, parameter), device=device)


def is_action_allowed(mask: np.ndarray, action: Any, action_space: spaces.Space) -> bool:
    """
    Whether ``mask`` allows ``action``: every component of a ``MultiDiscrete`` / ``MultiBinary`` action must be
    allowed.

    :param mask: One mask of ``action_space`` (:func:`action_mask_size` entries)
    :param action: An action of ``action_space`` (with the space's ``start``, as the env takes it)
    :param action_space: ``Discrete``, ``MultiDiscrete`` or ``MultiBinary``
    :return: True if the action is allowed
    """
    action_mask_size(action_space)  # refuses the spaces masks do not apply to, naming them
    flat_mask = np.asarray(mask, dtype=bool).reshape(-1)
    if isinstance(action_space, spaces.Discrete):
        return bool(flat_mask[int(np.asarray(action).reshape(-1)[0]) - int(action_space.start)])
    values = np.asarray(action).reshape(-1).astype(np.int64)
    if isinstance(action_space, spaces.MultiBinary):
        indices = 2 * np.arange(len(values)) + values
    else:
        nvec = action_space.nvec.reshape(-1)
        offsets = np.concatenate([[0], np.cumsum(nvec)[:-1]])
        indices = offsets + values - action_space.start.reshape(-1)
    return bool(flat_mask[indices].all())


def env_action_masks(env: gym.Env) -> np.ndarray | None:
    """
    The current action mask of a single env, from its ``action_masks()`` method (its own or that of a wrapper
    such as sb3-contrib's ``ActionMasker``), or None where it has none.

    :param env: A gymnasium env
    :return: The mask, or None
    """
    if not is_masking_supported(env):
        return None
    return np.asarray(get_action_masks(env), dtype=bool)
