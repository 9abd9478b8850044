"""Rollout buffers for semi-MDP decisions: cost, cost value and a per-decision discount gamma^n."""

from collections.abc import Generator
from typing import Any, NamedTuple

import numpy as np
import torch as th
from stable_baselines3.common.buffers import DictRolloutBuffer, RolloutBuffer
from stable_baselines3.common.type_aliases import TensorDict
from stable_baselines3.common.vec_env import VecNormalize


class LazyRolloutBufferSamples(NamedTuple):
    observations: th.Tensor
    actions: th.Tensor
    old_values: th.Tensor
    old_log_prob: th.Tensor
    advantages: th.Tensor
    returns: th.Tensor
    old_cost_values: th.Tensor
    cost_advantages: th.Tensor
    cost_returns: th.Tensor
    old_skip_log_prob: th.Tensor
    action_masks: th.Tensor | None = None


class LazyDictRolloutBufferSamples(NamedTuple):
    observations: TensorDict
    actions: th.Tensor
    old_values: th.Tensor
    old_log_prob: th.Tensor
    advantages: th.Tensor
    returns: th.Tensor
    old_cost_values: th.Tensor
    cost_advantages: th.Tensor
    cost_returns: th.Tensor
    old_skip_log_prob: th.Tensor
    action_masks: th.Tensor | None = None


def semi_mdp_gae(
    rewards: np.ndarray,
    values: np.ndarray,
    episode_starts: np.ndarray,
    discounts: np.ndarray,
    last_values: np.ndarray,
    dones: np.ndarray,
    gae_lambda: float,
) -> tuple[np.ndarray, np.ndarray]:
    """
    GAE(lambda) over decisions with a per-decision discount (``gamma^{n_t}``, n_t primitive steps):

    ``delta_t = R_t + d_t * V_{t+1} * (1 - done_{t+1}) - V_t``,
    ``A_t = delta_t + d_t * lambda * (1 - done_{t+1}) * A_{t+1}``, returns ``A_t + V_t``.

    :param rewards: Decision rewards (already discounted inside each decision), shape (n_steps, n_envs)
    :param values: Value estimates at decision states, shape (n_steps, n_envs)
    :param episode_starts: 1 where a decision starts an episode, shape (n_steps, n_envs)
    :param discounts: ``gamma^{n_t}`` of each decision, shape (n_steps, n_envs)
    :param last_values: Value of the state after the last decision, shape (n_envs,)
    :param dones: Whether the last decision ended its episode, shape (n_envs,)
    :param gae_lambda: Lambda of GAE
    :return: advantages and returns, each of shape (n_steps, n_envs)
    """
    n_steps = rewards.shape[0]
    advantages = np.zeros_like(rewards, dtype=np.float32)
    last_gae_lam = np.zeros_like(last_values, dtype=np.float32)
    for step in reversed(range(n_steps)):
        if step == n_steps - 1:
            next_non_terminal = 1.0 - dones.astype(np.float32)
            next_values = last_values
        else:
            next_non_terminal = 1.0 - episode_starts[step + 1]
            next_values = values[step + 1]
        delta = rewards[step] + discounts[step] * next_values * next_non_terminal - values[step]
        last_gae_lam = delta + discounts[step] * gae_lambda * next_non_terminal * last_gae_lam
        advantages[step] = last_gae_lam
    return advantages, advantages + values


class _LazyBufferMixin:
    """
    The fields and computations the two LazyAct rollout buffers add to SB3's, and the action masks of the
    decisions (as in sb3-contrib's ``MaskableRolloutBuffer``): with ``action_mask_size`` set, each decision's mask
    of its inner action is stored (all True where ``add`` gets none) and returned as ``action_masks`` by ``get``,
    so that ``train()`` recomputes the log-probabilities under the masks the actions were chosen with.
    """

    _extra_names = ("cost_values", "cost_advantages", "cost_returns", "skip_log_probs")
    buffer_size: int
    n_envs: int
    pos: int
    generator_ready: bool
    action_mask_size: int | None = None
    has_action_masks: bool = False

    def __init__(self, *args: Any, action_mask_size: int | None = None, **kwargs: Any) -> None:
        """
        :param action_mask_size: Entries of one action mask of the inner action (see
            :func:`sb3_lazyact.common.masks.action_mask_size`); None stores no masks
        (the other parameters are those of SB3's buffer)
        """
        self.action_mask_size = action_mask_size
        super().__init__(*args, **kwargs)

    def _reset_lazy(self) -> None:
        shape = (self.buffer_size, self.n_envs)
        self.costs = np.zeros(shape, dtype=np.float32)
        self.cost_values = np.zeros(shape, dtype=np.float32)
        self.cost_advantages = np.zeros(shape, dtype=np.float32)
        self.cost_returns = np.zeros(shape, dtype=np.float32)
        self.discounts = np.zeros(shape, dtype=np.float32)
        self.primitive_steps = np.zeros(shape, dtype=np.int64)
        self.skip_log_probs = np.zeros(shape, dtype=np.float32)
        if self.action_mask_size is not None:
            self.action_masks = np.ones((*shape, self.action_mask_size), dtype=bool)
        self.has_action_masks = False

    def _add_lazy(
        self,
        cost: np.ndarray,
        cost_value: th.Tensor,
        discount: np.ndarray,
        primitive_steps: np.ndarray,
        skip_log_prob: th.Tensor | None,
        action_masks: np.ndarray | None = None,
    ) -> None:
        # Called after the parent's add(), which advanced self.pos
        index = self.pos - 1
        if action_masks is not None:
            if self.action_mask_size is None:
                raise ValueError(
                    "action_masks given to a rollout buffer built without action_mask_size (a Box inner action "
                    "cannot be masked)"
                )
            self.action_masks[index] = np.asarray(action_masks, dtype=bool).reshape(self.n_envs, self.action_mask_size)
            self.has_action_masks = True
        if skip_log_prob is not None:
            self.skip_log_probs[index] = skip_log_prob.clone().cpu().numpy().flatten()
        self.costs[index] = np.asarray(cost)
        self.cost_values[index] = cost_value.clone().cpu().numpy().flatten()
        self.discounts[index] = np.asarray(discount)
        self.primitive_steps[index] = np.asarray(primitive_steps)

    def compute_returns_and_advantage(  # type: ignore[override]
        self,
        last_values: th.Tensor,
        dones: np.ndarray,
        last_cost_values: th.Tensor | None = None,
        myopic_cost: bool = False,
    ) -> None:
        """
        Semi-MDP GAE for the reward critic and for the cost critic (see :func:`semi_mdp_gae`).

        :param last_values: Reward value of the state after the last decision (one per env)
        :param dones: Whether the last decision ended its episode (one per env)
        :param last_cost_values: Cost value of that state (one per env)
        :param myopic_cost: Give the cost critic a zero discount: the cost advantage is then
            ``c_t - C(s_t)``, the decision's own cost against its expectation
        """
        assert last_cost_values is not None, "LazyAct buffers need last_cost_values"
        last_v = last_values.clone().cpu().numpy().flatten()
        last_c = last_cost_values.clone().cpu().numpy().flatten()
        self.advantages, self.returns = semi_mdp_gae(
            self.rewards,
            self.values,
            self.episode_starts,
            self.discounts,
            last_v,
            dones,
            self.gae_lambda,  # type: ignore[attr-defined]
        )
        cost_discounts = np.zeros_like(self.discounts) if myopic_cost else self.discounts
        self.cost_advantages, self.cost_returns = semi_mdp_gae(
            self.costs,
            self.cost_values,
            self.episode_starts,
            cost_discounts,
            last_c,
            dones,
            self.gae_lambda,  # type: ignore[attr-defined]
        )

    def _flatten_lazy(self) -> None:
        if not self.generator_ready:
            for name in self._extra_names:
                self.__dict__[name] = self.swap_and_flatten(self.__dict__[name])  # type: ignore[attr-defined]
            if self.action_mask_size is not None:
                self.action_masks = self.swap_and_flatten(self.action_masks)  # type: ignore[attr-defined]

    def _lazy_tensors(self, batch_inds: np.ndarray) -> list[th.Tensor | None]:
        tensors: list[th.Tensor | None] = [
            self.to_torch(self.__dict__[name][batch_inds].flatten())  # type: ignore[attr-defined]
            for name in self._extra_names
        ]
        masks = None
        if self.has_action_masks:
            masks = th.as_tensor(self.action_masks[batch_inds].reshape(-1, self.action_mask_size), device=self.device)  # type: ignore[attr-defined]
        return [*tensors, masks]


class LazyRolloutBuffer(_LazyBufferMixin, RolloutBuffer):
    """
    SB3's ``RolloutBuffer`` plus the decision cost, the cost value, ``gamma^n`` per decision and the
    number of primitive steps per decision. GAE uses the per-decision discount for both critics.
    """

    def reset(self) -> None:
        super().reset()
        self._reset_lazy()

    def add(  # type: ignore[override]
        self,
        obs: np.ndarray,
        action: np.ndarray,
        reward: np.ndarray,
        episode_start: np.ndarray,
        value: th.Tensor,
        log_prob: th.Tensor,
        *,
        cost: np.ndarray,
        cost_value: th.Tensor,
        discount: np.ndarray,
        primitive_steps: np.ndarray,
        skip_log_prob: th.Tensor | None = None,
        action_masks: np.ndarray | None = None,
    ) -> None:
        """
        ``log_prob`` is the joint log-probability of ``(k, a)``; ``skip_log_prob`` its skip factor.

        :param cost: Constraint cost of each decision
        :param cost_value: Cost value of the decision state
        :param discount: ``gamma^n`` of each decision
        :param primitive_steps: n, the number of primitive steps each decision executed
        :param skip_log_prob: ``log pi_k(k | s)`` of each decision
        :param action_masks: The masks of the inner action the decisions were made under, ``(n_envs, mask size)``
            (needs ``action_mask_size``), or None
        (the other parameters are those of SB3's ``RolloutBuffer.add``)
        """
        super().add(obs, action, reward, episode_start, value, log_prob)
        self._add_lazy(cost, cost_value, discount, primitive_steps, skip_log_prob, action_masks)

    def get(self, batch_size: int | None = None) -> Generator[LazyRolloutBufferSamples, None, None]:  # type: ignore[override]
        self._flatten_lazy()
        yield from super().get(batch_size)  # type: ignore[misc]

    def _get_samples(self, batch_inds: np.ndarray, env: VecNormalize | None = None) -> LazyRolloutBufferSamples:  # type: ignore[override]
        return LazyRolloutBufferSamples(*super()._get_samples(batch_inds, env), *self._lazy_tensors(batch_inds))


class LazyDictRolloutBuffer(_LazyBufferMixin, DictRolloutBuffer):
    """:class:`LazyRolloutBuffer` for Dict observations."""

    def reset(self) -> None:
        super().reset()
        self._reset_lazy()

    def add(  # type: ignore[override]
        self,
        obs: dict[str, np.ndarray],
        action: np.ndarray,
        reward: np.ndarray,
        episode_start: np.ndarray,
        value: th.Tensor,
        log_prob: th.Tensor,
        *,
        cost: np.ndarray,
        cost_value: th.Tensor,
        discount: np.ndarray,
        primitive_steps: np.ndarray,
        skip_log_prob: th.Tensor | None = None,
        action_masks: np.ndarray | None = None,
    ) -> None:
        """See :meth:`LazyRolloutBuffer.add`."""
        super().add(obs, action, reward, episode_start, value, log_prob)
        self._add_lazy(cost, cost_value, discount, primitive_steps, skip_log_prob, action_masks)

    def get(self, batch_size: int | None = None) -> Generator[LazyDictRolloutBufferSamples, None, None]:  # type: ignore[override]
        self._flatten_lazy()
        yield from super().get(batch_size)  # type: ignore[misc]

    def _get_samples(self, batch_inds: np.ndarray, env: VecNormalize | None = None) -> LazyDictRolloutBufferSamples:  # type: ignore[override]
        return LazyDictRolloutBufferSamples(*super()._get_samples(batch_inds, env), *self._lazy_tensors(batch_inds))
