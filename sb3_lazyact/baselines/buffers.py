"""Replay buffer of TempoDQN's skip-connection transitions."""

from typing import NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import BaseBuffer
from stable_baselines3.common.vec_env import VecNormalize


class SkipReplayBufferSamples(NamedTuple):
    """A batch of skip-connection transitions (all tensors have a leading batch dimension)."""

    observations: th.Tensor
    actions: th.Tensor
    skips: th.Tensor
    next_observations: th.Tensor
    dones: th.Tensor
    rewards: th.Tensor
    discounts: th.Tensor


class SkipReplayBuffer(BaseBuffer):
    """
    Replay buffer of skip-connection transitions ``(s, a, j, s', R, d, gamma^n)``: from start state ``s``, action
    ``a`` was executed ``n = j + 1`` times, ending in ``s'`` with the discounted reward sum
    ``R = sum_{i<n} gamma^i r_i``; ``d`` is 1 if the episode terminated at ``s'`` (a truncation is stored with
    ``d = 0``, so that it is bootstrapped). A flat circular buffer: one repeat of length ``m`` adds
    ``m (m + 1) / 2`` rows, a variable number per env and step, so rows are added in batches of any size.

    :param buffer_size: Max number of transitions
    :param observation_space: Observation space (not ``Dict``)
    :param action_space: The env's ``Discrete`` action space
    :param device: PyTorch device
    """

    observations: np.ndarray
    next_observations: np.ndarray
    actions: np.ndarray
    skips: np.ndarray
    rewards: np.ndarray
    dones: np.ndarray
    discounts: np.ndarray

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str = "auto",
    ) -> None:
        if isinstance(observation_space, spaces.Dict):
            raise TypeError("SkipReplayBuffer does not support Dict observation spaces")
        if isinstance(buffer_size, bool) or not isinstance(buffer_size, (int, np.integer)) or buffer_size < 1:
            raise ValueError(f"skip_buffer_size must be an int >= 1, got {buffer_size!r}")
        super().__init__(int(buffer_size), observation_space, action_space, device, n_envs=1)
        self.observations = np.zeros((self.buffer_size, *self.obs_shape), dtype=observation_space.dtype)
        self.next_observations = np.zeros((self.buffer_size, *self.obs_shape), dtype=observation_space.dtype)
        self.actions = np.zeros((self.buffer_size, 1), dtype=np.int64)
        self.skips = np.zeros((self.buffer_size, 1), dtype=np.int64)
        self.rewards = np.zeros(self.buffer_size, dtype=np.float32)
        self.dones = np.zeros(self.buffer_size, dtype=np.float32)
        self.discounts = np.zeros(self.buffer_size, dtype=np.float32)

    def add(  # type: ignore[override]
        self,
        obs: np.ndarray,
        next_obs: np.ndarray,
        action: np.ndarray,
        skip: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        discount: np.ndarray,
    ) -> None:
        """
        Add a batch of ``N`` transitions (oldest rows are overwritten when the buffer is full).

        :param obs: Start observations, shape ``(N, *obs_shape)``
        :param next_obs: Observations after the repeats, shape ``(N, *obs_shape)``
        :param action: Behaviour actions, shape ``(N,)``
        :param skip: Skip lengths ``j = n - 1``, shape ``(N,)``
        :param reward: Discounted reward sums, shape ``(N,)``
        :param done: Termination flags (not truncation), shape ``(N,)``
        :param discount: ``gamma^n``, shape ``(N,)``
        """
        n_rows = len(skip)
        if n_rows == 0:
            return
        if n_rows > self.buffer_size:
            raise ValueError(f"cannot add {n_rows} transitions at once to a buffer of size {self.buffer_size}")
        indices = (self.pos + np.arange(n_rows)) % self.buffer_size
        self.observations[indices] = np.asarray(obs).reshape((n_rows, *self.obs_shape))
        self.next_observations[indices] = np.asarray(next_obs).reshape((n_rows, *self.obs_shape))
        self.actions[indices, 0] = np.asarray(action).reshape(-1)
        self.skips[indices, 0] = np.asarray(skip).reshape(-1)
        self.rewards[indices] = np.asarray(reward).reshape(-1)
        self.dones[indices] = np.asarray(done).reshape(-1)
        self.discounts[indices] = np.asarray(discount).reshape(-1)
        if self.pos + n_rows >= self.buffer_size:
            self.full = True
        self.pos = (self.pos + n_rows) % self.buffer_size

    def sample(self, batch_size: int, env: VecNormalize | None = None) -> SkipReplayBufferSamples:  # type: ignore[override]
        """
        :param batch_size: Number of transitions to sample (uniformly, with replacement)
        :param env: VecNormalize to normalise the observations and rewards with, if any
        :return: A batch of transitions
        """
        return super().sample(batch_size, env=env)

    def _get_samples(self, batch_inds: np.ndarray, env: VecNormalize | None = None) -> SkipReplayBufferSamples:  # type: ignore[override]
        data = (
            self._normalize_obs(self.observations[batch_inds], env),
            self.actions[batch_inds],
            self.skips[batch_inds],
            self._normalize_obs(self.next_observations[batch_inds], env),
            self.dones[batch_inds].reshape(-1, 1),
            self._normalize_reward(self.rewards[batch_inds].reshape(-1, 1), env),
            self.discounts[batch_inds].reshape(-1, 1),
        )
        return SkipReplayBufferSamples(*tuple(map(self.to_torch, data)))


__all__ = ["SkipReplayBuffer", "SkipReplayBufferSamples"]
