"""Gymnasium wrapper that turns an environment into the semi-MDP that LazyAct acts in."""

from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3.common.env_util import is_wrapped
from stable_baselines3.common.monitor import Monitor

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
    - ``Box(low, high)`` -> ``Box([0, *low], [K, *high])`` (float32, flattened); the skip coordinate
      is rounded to the nearest integer when decoded.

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


class LazyActWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """
    Executes a composite action ``(k, a)``: the inner action ``a`` is repeated for ``k + 1`` primitive
    steps (fewer if the episode terminates or is truncated first). The ``k`` states in between are
    skipped: the agent sees only the observation after the last executed step.

    The reward is the discounted sum ``sum_i gamma^i r_i`` over the executed steps, so that the next
    decision is discounted by ``gamma^n`` (semi-MDP). ``info["lazyact"]`` holds ``steps`` (n, the number
    of primitive steps executed), ``cost`` (1.0: the inference spent on this decision; the algorithm turns
    it into its constraint cost) and ``undiscounted_reward`` (``sum_i r_i``), beside the inner env's last
    info. Put ``Monitor`` *inside* this wrapper so that episode statistics count primitive steps and raw
    rewards (see :func:`sb3_lazyact.make_lazy_env`).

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

    def decode_action(self, action: Any) -> tuple[int, Any]:
        """
        Split a composite action into the skip length and the inner action.

        :param action: A tuple ``(k, a)`` or a flat array ``[k, *a]`` in the form of ``self.action_space``
        :return: ``(k, inner_action)``
        """
        if isinstance(action, tuple):
            if len(action) != 2:
                raise ValueError(f"a tuple action must be (k, a), got a tuple of length {len(action)}")
            skip, inner_action = action
            skip = self._check_skip(skip, allow_rounding=False)
            if not self.inner_action_space.contains(self._as_inner_type(inner_action)):
                raise ValueError(f"inner action {inner_action!r} is not in {self.inner_action_space}")
            return skip, self._as_inner_type(inner_action)
        flat = np.asarray(action)
        if flat.shape != self.action_space.shape:
            raise ValueError(
                f"a flat action must have shape {self.action_space.shape} (skip length first), got shape {flat.shape}"
            )
        skip = self._check_skip(flat[0], allow_rounding=isinstance(self.inner_action_space, spaces.Box))
        inner_action = decode_inner_action(flat[1:], self.inner_action_space)
        if not isinstance(self.inner_action_space, spaces.Box) and not self.inner_action_space.contains(inner_action):
            raise ValueError(f"inner action {inner_action!r} (decoded from {flat!r}) is not in {self.inner_action_space}")
        return skip, inner_action

    def _as_inner_type(self, inner_action: Any) -> Any:
        inner = self.inner_action_space
        if isinstance(inner, spaces.Discrete):
            return int(inner_action)
        return np.asarray(inner_action, dtype=inner.dtype).reshape(inner.shape)

    def _check_skip(self, skip: Any, allow_rounding: bool) -> int:
        value = float(skip)
        if not np.isfinite(value) or (not allow_rounding and not value.is_integer()):
            raise ValueError(f"skip length k must be an integer in {{0, ..., {self.max_skip}}}, got {skip!r}")
        rounded = int(np.rint(value))
        if not 0 <= rounded <= self.max_skip:
            raise ValueError(f"skip length k must be an integer in {{0, ..., {self.max_skip}}}, got {skip!r}")
        return rounded

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """
        Repeat the inner action ``k + 1`` times.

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
        for _ in range(skip + 1):
            obs, reward, terminated, truncated, info = self.env.step(inner_action)
            discounted_reward += discount * float(reward)
            undiscounted_reward += float(reward)
            discount *= self.gamma
            steps += 1
            if terminated or truncated:
                break
        info = dict(info)
        info[LAZYACT_INFO_KEY] = {
            "steps": steps,
            "skip": skip,
            "cost": 1.0,
            "undiscounted_reward": undiscounted_reward,
        }
        return obs, discounted_reward, terminated, truncated, info
