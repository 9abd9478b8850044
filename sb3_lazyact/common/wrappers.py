"""Gymnasium wrapper that turns an environment into the semi-MDP that LazyAct acts in."""

from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3.common.env_util import is_wrapped
from stable_baselines3.common.monitor import Monitor

from sb3_lazyact.common.masks import (
    STOP_ACTION_MASKED,
    STOP_REPEAT_DONE,
    STOP_TERMINATED,
    STOP_TRUNCATED,
    action_mask_size,
    env_action_masks,
    is_action_allowed,
    is_masking_supported,
)

LAZYACT_INFO_KEY = "lazyact"

SUPPORTED_INNER_ACTION_SPACES = (spaces.Discrete, spaces.MultiDiscrete, spaces.MultiBinary, spaces.Box)


def check_max_skip(max_skip: Any) -> int:
    """
    Validate the ``max_skip`` parameter (the largest skip length K).

    :param max_skip: Value given by the user
    :return: The value as a Python ``int``
    :raises TypeError: if it is not an integer
    :raises ValueError: if it is negative
    """
    if isinstance(max_skip, bool) or not isinstance(max_skip, (int, np.integer)):
        raise TypeError(f"max_skip must be an int >= 0 (the largest number of skipped states), got {max_skip!r}")
    if max_skip < 0:
        raise ValueError(f"max_skip must be an int >= 0 (the largest number of skipped states), got {max_skip}")
    return int(max_skip)


def check_gamma(gamma: Any) -> float:
    """
    Validate a discount factor.

    :param gamma: Value given by the user
    :return: The value as a Python ``float``
    :raises ValueError: if it is not in (0, 1]
    """
    if isinstance(gamma, bool) or not isinstance(gamma, (int, float, np.floating)) or not 0.0 < gamma <= 1.0:
        raise ValueError(f"gamma must be a float in (0, 1], got {gamma!r}")
    return float(gamma)


def composite_action_space(inner: spaces.Space, max_skip: int) -> spaces.Space:
    """
    The flat action space of a :class:`LazyActWrapper`: the skip length first, then the inner action.

    - ``Discrete(n)`` -> ``MultiDiscrete([K + 1, n])``
    - ``MultiDiscrete(nvec)`` -> ``MultiDiscrete([K + 1, *nvec])`` (1-d ``nvec`` only)
    - ``MultiBinary(n)`` -> ``MultiDiscrete([K + 1, 2, ..., 2])``
    - ``Box(low, high)`` -> ``Box([0, *low], [K, *high])`` (float32, flattened). A flat action must lie in
      these bounds, as the actions SB3 sends do (it clips them to the action space before stepping): the skip
      coordinate must be in ``[0, K]`` and is then rounded to the nearest integer (``np.rint``, ties to even;
      with K = 3, 0.4 gives k = 0 and 2.6 gives k = 3, while -0.4 and 3.6 are rejected), and the inner
      coordinates must be in ``[low, high]``.

    Non-zero ``start`` of discrete spaces is handled by the wrapper: the flat space always starts at 0.

    :param inner: Action space of the wrapped environment
    :param max_skip: Largest skip length K
    :return: The composite action space
    """
    if isinstance(inner, spaces.Discrete):
        return spaces.MultiDiscrete(np.array([max_skip + 1, int(inner.n)], dtype=np.int64))
    if isinstance(inner, spaces.MultiDiscrete):
        if inner.nvec.ndim != 1:
            raise ValueError(f"inner action space MultiDiscrete must have a 1-d nvec, got nvec of shape {inner.nvec.shape}")
        return spaces.MultiDiscrete(np.concatenate([[max_skip + 1], inner.nvec]).astype(np.int64))
    if isinstance(inner, spaces.MultiBinary):
        n_bits = int(np.prod(inner.shape))
        return spaces.MultiDiscrete(np.array([max_skip + 1] + [2] * n_bits, dtype=np.int64))
    if isinstance(inner, spaces.Box):
        if not (np.all(np.isfinite(inner.low)) and np.all(np.isfinite(inner.high))):
            raise ValueError("inner action space Box must have finite bounds (SB3 clips actions to them)")
        low = np.concatenate([[0.0], inner.low.reshape(-1)]).astype(np.float32)
        high = np.concatenate([[float(max_skip)], inner.high.reshape(-1)]).astype(np.float32)
        return spaces.Box(low=low, high=high, dtype=np.float32)
    raise TypeError(
        f"Unsupported inner action space {inner!r}: LazyAct supports "
        f"{', '.join(cls.__name__ for cls in SUPPORTED_INNER_ACTION_SPACES)}"
    )


def decode_inner_action(flat_inner: np.ndarray, inner: spaces.Space) -> Any:
    """
    Turn the inner part of a flat composite action back into an action of the inner space.

    :param flat_inner: The flat action without its skip coordinate
    :param inner: The inner action space
    :return: An action in the form ``inner`` expects (``int`` for ``Discrete``)
    """
    flat_inner = np.asarray(flat_inner)
    if isinstance(inner, spaces.Discrete):
        return int(flat_inner.reshape(-1)[0]) + int(inner.start)
    if isinstance(inner, spaces.MultiDiscrete):
        return flat_inner.astype(inner.dtype) + inner.start
    return flat_inner.astype(inner.dtype).reshape(inner.shape)


def _numeric_array(value: Any, what: str) -> np.ndarray:
    # np.asarray of a number (bool and integer included) or of an array of numbers; anything else is refused
    try:
        array = np.asarray(value)
    except (TypeError, ValueError) as error:  # ragged sequences
        raise ValueError(f"{what} must be a number or an array of numbers, got {value!r}") from error
    if not (np.issubdtype(array.dtype, np.number) or np.issubdtype(array.dtype, np.bool_)) or np.iscomplexobj(array):
        raise ValueError(f"{what} must be a number or an array of numbers, got {value!r}")
    return array


def _is_whole(values: np.ndarray) -> bool:
    # every entry finite and a whole number (an integer or bool array always is)
    if not np.issubdtype(values.dtype, np.floating):
        return True
    return bool(np.all(np.isfinite(values)) and np.all(values == np.round(values)))


def _box_hint(space: spaces.Space) -> str:
    if not isinstance(space, spaces.Box):
        return ""
    return (
        f" (low={space.low.tolist()}, high={space.high.tolist()}); clip the action to the space first, as SB3 does "
        "with np.clip(action, low, high) before env.step"
    )


class LazyActWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """
    Executes a composite action ``(k, a)``: the inner action ``a`` is repeated for ``k + 1`` primitive
    steps (fewer if the episode terminates or is truncated first). The ``k`` states in between are
    skipped: the agent sees only the observation after the last executed step.

    The reward is the discounted sum ``sum_i gamma^i r_i`` over the executed steps, so that the next
    decision is discounted by ``gamma^n`` (semi-MDP). ``info["lazyact"]`` holds ``steps`` (n, the number
    of primitive steps executed), ``cost`` (1.0: the inference spent on this decision; the algorithm turns
    it into its constraint cost), ``undiscounted_reward`` (``sum_i r_i``) and ``stop`` (why the repeat ended:
    ``"repeat_done"``, ``"terminated"``, ``"truncated"`` or ``"action_masked"``), beside the inner env's last
    info. Put ``Monitor`` *inside* this wrapper so that episode statistics count primitive steps and raw
    rewards (see :func:`sb3_lazyact.make_lazy_env`).

    Action masks (sb3-contrib's convention): if the wrapped env has an ``action_masks()`` method (its own, or
    ``sb3_contrib.common.wrappers.ActionMasker`` inside this wrapper), the queued action is checked against the
    current mask before each *repeated* primitive step; once the mask rules it out the repeat stops there (``stop``
    is ``"action_masked"``, ``steps`` the steps actually run), so the policy decides again at that state and the
    invalid action never reaches the env. The first step of a decision is the policy's own (masked) choice and
    is not checked. ``action_masks()`` of the wrapped env stays reachable through this wrapper (gymnasium's
    ``get_wrapper_attr``, which sb3-contrib's ``get_action_masks`` uses).

    :param env: Environment to wrap
    :param max_skip: Largest skip length K (k is in ``{0, ..., K}``)
    :param gamma: Discount factor used for the reward sum inside one decision; it must equal the
        algorithm's ``gamma``
    """

    def __init__(self, env: gym.Env, max_skip: int = 9, gamma: float = 0.99) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, max_skip=max_skip, gamma=gamma)
        gym.Wrapper.__init__(self, env)
        self.max_skip = check_max_skip(max_skip)
        self.gamma = check_gamma(gamma)
        self.inner_action_space = env.action_space
        self.action_space = composite_action_space(env.action_space, self.max_skip)
        # Whether a Monitor sits inside this wrapper (episode statistics in primitive steps and raw rewards)
        self.monitor_inside = is_wrapped(env, Monitor)
        # Whether the wrapped env gives action masks, checked before each repeated primitive step
        self.uses_action_masks = is_masking_supported(env)
        if self.uses_action_masks:
            try:
                action_mask_size(env.action_space)
            except ValueError as error:
                raise ValueError(f"LazyActWrapper: the wrapped env has action_masks() but {error}") from error

    def decode_action(self, action: Any) -> tuple[int, Any]:
        """
        Split a composite action into the skip length and the inner action, checking both.

        - Tuple form ``(k, a)``: ``k`` must be a whole number in ``{0, ..., K}``; ``a`` is an action of the inner
          space. For ``Discrete`` it must be an integer scalar (an int, or a 0-d integer array); for
          ``MultiDiscrete`` / ``MultiBinary`` an array of whole numbers with the space's number of entries; for
          ``Box`` an array inside the bounds. Whole-number floats (``1.0``) count as integers, as they do for ``k``;
          fractional values are rejected, never truncated.
        - Flat form ``[k, *a]`` (the form of ``self.action_space``, which SB3 sends): for discrete inner spaces
          every coordinate must be a whole number inside ``self.action_space``; for ``Box`` the action must lie
          inside the composite Box's bounds, the skip coordinate in ``[0, K]`` (then rounded to the nearest
          integer, see :func:`composite_action_space`) and the inner coordinates in the inner Box's bounds.

        :param action: A tuple ``(k, a)`` or a flat array ``[k, *a]`` in the form of ``self.action_space``
        :return: ``(k, inner_action)``
        :raises ValueError: naming the value and the space, for an action outside the space
        """
        inner_space = self.inner_action_space
        if isinstance(action, tuple):
            if len(action) != 2:
                raise ValueError(f"a tuple action must be (k, a), got a tuple of length {len(action)}")
            skip, inner_action = action
            skip = self._check_skip(skip, flat_box=False)
            return skip, self._inner_action_from_tuple(inner_action)
        flat = _numeric_array(action, "a flat action")
        if flat.shape != self.action_space.shape:
            raise ValueError(
                f"a flat action must have shape {self.action_space.shape} (skip length first), got shape {flat.shape}"
            )
        is_box = isinstance(inner_space, spaces.Box)
        skip = self._check_skip(flat[0], flat_box=is_box)
        if not is_box and not _is_whole(flat[1:]):
            raise ValueError(
                f"flat action {flat!r}: the inner action of {inner_space} must be whole numbers (the flat space is "
                f"{self.action_space}), got {flat[1:]!r}; a fractional action is not truncated"
            )
        inner_action = decode_inner_action(flat[1:], inner_space)
        if not inner_space.contains(inner_action):
            raise ValueError(
                f"inner action {inner_action!r} (decoded from the flat action {flat!r}) is not in {inner_space}"
                + _box_hint(inner_space)
            )
        return skip, inner_action

    def _inner_action_from_tuple(self, inner_action: Any) -> Any:
        inner = self.inner_action_space
        values = _numeric_array(inner_action, f"the inner action of {inner}")
        if isinstance(inner, spaces.Discrete):
            if values.ndim != 0:
                raise ValueError(
                    f"the inner action of {inner} must be an integer scalar (an int, or a 0-d integer array), got "
                    f"{inner_action!r} of shape {values.shape}; pass int(a) or a[0] instead"
                )
        elif values.size != int(np.prod(inner.shape)):
            raise ValueError(
                f"the inner action of {inner} must have shape {inner.shape}, got {inner_action!r} of shape {values.shape}"
            )
        if not isinstance(inner, spaces.Box) and not _is_whole(values):
            raise ValueError(
                f"the inner action of {inner} must be an integer (an int, or an integer array), got {inner_action!r}; "
                "a fractional action is not truncated"
            )
        if isinstance(inner, spaces.Discrete):
            converted: Any = int(values)
        else:
            converted = values.astype(inner.dtype).reshape(inner.shape)
        if not inner.contains(converted):
            raise ValueError(f"inner action {inner_action!r} is not in {inner}" + _box_hint(inner))
        return converted

    def _check_skip(self, skip: Any, flat_box: bool) -> int:
        allowed = f"an integer in {{0, ..., {self.max_skip}}}"
        array = _numeric_array(skip, "the skip length k")
        if array.ndim != 0:
            raise ValueError(f"skip length k must be {allowed} (a scalar), got {skip!r}")
        value = float(array)
        if flat_box:
            # the flat Box form: the skip coordinate must be in the composite Box's bounds [0, K], then it is rounded
            if not 0.0 <= value <= self.max_skip:
                raise ValueError(
                    f"the skip coordinate of a flat Box action must be in [0, {self.max_skip}] (the bounds of "
                    f"{self.action_space}; it is then rounded to the nearest integer), got {skip!r}; clip the action "
                    "to the action space first, as SB3 does before env.step"
                )
            return int(np.rint(value))
        if not np.isfinite(value) or not value.is_integer() or not 0 <= value <= self.max_skip:
            raise ValueError(f"skip length k must be {allowed}, got {skip!r}")
        return int(value)

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """
        Repeat the inner action ``k + 1`` times (fewer if the episode ends or the env's action mask rules the
        action out first).

        :param action: Composite action ``(k, a)`` or its flat array form
        :return: last observation, discounted reward sum, terminated, truncated, info
        """
        skip, inner_action = self.decode_action(action)
        discounted_reward = 0.0
        undiscounted_reward = 0.0
        discount = 1.0
        steps = 0
        terminated = truncated = False
        info: dict[str, Any] = {}
        obs = None
        stop = STOP_REPEAT_DONE
        for _ in range(skip + 1):
            if steps > 0 and self.uses_action_masks:
                mask = env_action_masks(self.env)
                if mask is not None and not is_action_allowed(mask, inner_action, self.inner_action_space):
                    stop = STOP_ACTION_MASKED
                    break
            obs, reward, terminated, truncated, info = self.env.step(inner_action)
            discounted_reward += discount * float(reward)
            undiscounted_reward += float(reward)
            discount *= self.gamma
            steps += 1
            if terminated or truncated:
                stop = STOP_TERMINATED if terminated else STOP_TRUNCATED
                break
        info = dict(info)
        info[LAZYACT_INFO_KEY] = {
            "steps": steps,
            "skip": skip,
            "cost": 1.0,
            "undiscounted_reward": undiscounted_reward,
            "stop": stop,
        }
        return obs, discounted_reward, terminated, truncated, info
