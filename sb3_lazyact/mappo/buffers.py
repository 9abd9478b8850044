"""Rollout storage for LazyMAPPO: one semi-MDP decision stream per (env, agent)."""

from collections.abc import Generator
from typing import NamedTuple

import numpy as np
import torch as th

from sb3_lazyact.common.buffers import semi_mdp_gae


class MAPPOSamples(NamedTuple):
    observations: th.Tensor
    critic_observations: dict[str, th.Tensor]
    actions: th.Tensor
    masks: th.Tensor | None
    old_values: th.Tensor
    old_cost_values: th.Tensor
    old_skip_log_prob: th.Tensor
    old_action_log_prob: th.Tensor
    advantages: th.Tensor
    returns: th.Tensor
    cost_advantages: th.Tensor
    cost_returns: th.Tensor


def stack_masks(masks: list[np.ndarray | None]) -> np.ndarray | None:
    """
    The action masks of a rollout's decisions as one array. A decision made without a mask was made with every
    action allowed (the actor's unmasked distribution is the one under an all-true mask), so when any decision
    has a mask the others get an all-true one: training then evaluates every decision under the mask it was
    acted with, whether the env gave masks on every step or only on some.

    :param masks: The mask of each decision (``(n_actions,)`` booleans), or None where it had none
    :return: ``(n_decisions, n_actions)`` booleans, or None if no decision has a mask
    :raises ValueError: if the masks do not all have the same shape
    """
    present = [np.asarray(mask, dtype=bool) for mask in masks if mask is not None]
    if not present:
        return None
    shape = present[0].shape
    shapes = {mask.shape for mask in present}
    if len(shapes) > 1:
        raise ValueError(
            f"action masks must all have the shape of the Discrete action space, got masks of shapes {sorted(shapes)}"
        )
    return np.stack([np.ones(shape, dtype=bool) if mask is None else np.asarray(mask, dtype=bool) for mask in masks])


class MAPPODecisionBuffer:
    """
    The decisions of one rollout. Each agent of each env is its own stream of semi-MDP decisions (its action
    queue empties at its own primitive steps), so decisions are stored as flat lists tagged with their stream;
    :meth:`compute_returns_and_advantage` runs :func:`sb3_lazyact.common.buffers.semi_mdp_gae` on each stream.

    A decision holds the actor input (in the networks' layout and dtype, e.g. uint8 images), the critic observation
    (a dict, see :func:`sb3_lazyact.mappo.policies.critic_observation_space`), the flat action ``[k, *a]``, both
    log-probability factors, V and C (real, not normalised, values) at the decision state, the reward
    ``sum_i gamma^i r_i`` over its n primitive steps (plus ``gamma^n V(s_end)`` if the episode was truncated), its
    cost, ``gamma^n`` and n, whether it ended the agent's episode (``done``) and whether it started one (``episode_start``).

    A decision is stored when it finishes, which can be a later rollout than the one it started in (pending
    decisions carry over from one rollout to the next, see :class:`sb3_lazyact.mappo.LazyMAPPO`); a stream's
    decisions are put in the order of their ``start_time`` (the env's primitive-step count when they were made)
    before GAE. A stream whose agent is alive at the end of the rollout needs :meth:`set_last_values`: V and C
    of the start state of its next decision (the one in flight, if any).

    Only the decisions of live agents are stored: an agent that died (terminated) mid-episode has a last decision
    with ``done=True`` and no decision after it until its env resets, so it is out of every loss from then on.
    """

    _fields = (
        "observations",
        "critic_observations",
        "actions",
        "masks",
        "values",
        "cost_values",
        "skip_log_probs",
        "action_log_probs",
        "rewards",
        "costs",
        "discounts",
        "primitive_steps",
        "dones",
        "episode_starts",
        "env_indices",
        "agent_indices",
        "start_times",
    )

    def __init__(self, gamma: float, gae_lambda: float, device: th.device | str = "cpu") -> None:
        self.gamma = gamma
        self.gae_lambda = gae_lambda
        self.device = th.device(device)
        self.reset()

    def reset(self) -> None:
        """Empty the buffer."""
        self._rows: dict[str, list] = {name: [] for name in self._fields}
        self.data: dict[str, np.ndarray] = {}
        self.critic_data: dict[str, np.ndarray] = {}
        self.last_values: dict[tuple[int, int], tuple[float, float]] = {}

    def __len__(self) -> int:
        return len(self._rows["rewards"]) if not self.data else len(self.data["rewards"])

    def add(
        self,
        *,
        observation: np.ndarray,
        critic_observation: dict[str, np.ndarray],
        action: np.ndarray,
        mask: np.ndarray | None,
        value: float,
        cost_value: float,
        skip_log_prob: float,
        action_log_prob: float,
        reward: float,
        cost: float,
        primitive_steps: int,
        done: bool,
        episode_start: bool,
        env_index: int,
        agent_index: int,
        start_time: int,
    ) -> None:
        """Store one finished decision (see the class docstring for the fields)."""
        row = dict(
            observations=observation,
            critic_observations=critic_observation,
            actions=action,
            masks=mask,
            values=value,
            cost_values=cost_value,
            skip_log_probs=skip_log_prob,
            action_log_probs=action_log_prob,
            rewards=reward,
            costs=cost,
            discounts=self.gamma**primitive_steps,
            primitive_steps=primitive_steps,
            dones=done,
            episode_starts=episode_start,
            env_indices=env_index,
            agent_indices=agent_index,
            start_times=start_time,
        )
        for name, value_ in row.items():
            self._rows[name].append(value_)

    def set_last_values(self, env_index: int, agent_index: int, value: float, cost_value: float) -> None:
        """
        V and C that the GAE of a stream bootstraps with at the end of the rollout (its agent alive, its episode
        going on): those of the start state of the stream's next decision, i.e. of the decision in flight (pending,
        to be stored in a later rollout) if there is one, else of the state the agent stands in.

        :param env_index: The env
        :param agent_index: The agent
        :param value: Real (not normalised) V
        :param cost_value: C
        """
        self.last_values[(env_index, agent_index)] = (value, cost_value)

    def finalize(self) -> None:
        """Turn the stored rows into arrays."""
        rows = self._rows
        data: dict[str, np.ndarray] = {}
        for name in self._fields:
            if name in ("masks", "critic_observations", "observations"):
                continue
            data[name] = np.asarray(rows[name])
        for name in ("values", "cost_values", "skip_log_probs", "action_log_probs", "rewards", "costs", "discounts"):
            data[name] = data[name].astype(np.float32)
        data["observations"] = np.stack(rows["observations"]) if rows["observations"] else np.zeros((0, 1), np.float32)
        critic_rows = rows["critic_observations"]
        self.critic_data = {key: np.stack([row[key] for row in critic_rows]) for key in critic_rows[0]} if critic_rows else {}
        data["actions"] = data["actions"].reshape(len(data["rewards"]), -1)
        masks = stack_masks(rows["masks"])
        if masks is not None:
            data["masks"] = masks
        self.data = data

    def compute_returns_and_advantage(self, myopic_cost: bool = True) -> None:
        """
        Semi-MDP GAE per (env, agent) stream for the reward critic and the cost critic.

        :param myopic_cost: Give the cost critic a zero discount (cost advantage ``c_t - C(s_t)``)
        """
        if not self.data:
            self.finalize()
        data = self.data
        size = len(data["rewards"])
        for name in ("advantages", "returns", "cost_advantages", "cost_returns"):
            data[name] = np.zeros(size, dtype=np.float32)
        streams: dict[tuple[int, int], list[int]] = {}
        for row, key in enumerate(zip(data["env_indices"].tolist(), data["agent_indices"].tolist(), strict=True)):
            streams.setdefault(key, []).append(row)
        for key, rows_list in streams.items():
            rows = np.asarray(rows_list)
            rows = rows[np.argsort(data["start_times"][rows], kind="stable")]
            last_done = bool(data["dones"][rows[-1]])
            if not last_done and key not in self.last_values:
                raise RuntimeError(f"stream {key} ends mid-episode without a last value")
            last_v, last_c = self.last_values.get(key, (0.0, 0.0))
            episode_starts = data["episode_starts"][rows].astype(np.float32)
            # semi_mdp_gae reads episode_starts[t + 1] as "decision t ended its episode"; the stream's own
            # done flags say it directly (an agent's episode can end while its env goes on)
            starts = np.zeros_like(episode_starts)
            starts[1:] = data["dones"][rows[:-1]].astype(np.float32)
            discounts = data["discounts"][rows].reshape(-1, 1)
            for prefix, rewards, values, last, stream_discounts in (
                ("", data["rewards"], data["values"], last_v, discounts),
                ("cost_", data["costs"], data["cost_values"], last_c, np.zeros_like(discounts) if myopic_cost else discounts),
            ):
                advantages, returns = semi_mdp_gae(
                    rewards[rows].reshape(-1, 1),
                    values[rows].reshape(-1, 1),
                    starts.reshape(-1, 1),
                    stream_discounts,
                    np.array([last], dtype=np.float32),
                    np.array([last_done]),
                    self.gae_lambda,
                )
                data[f"{prefix}advantages"][rows] = advantages[:, 0]
                data[f"{prefix}returns"][rows] = returns[:, 0]

    def get(self, batch_size: int, value_scale: tuple[float, float] | None = None) -> Generator[MAPPOSamples, None, None]:
        """
        Shuffled mini-batches over all decisions.

        :param batch_size: Decisions per mini-batch
        :param value_scale: ``(mean, std)`` of the value normaliser: ``old_values`` and ``returns`` are then given
            normalised, as the critic's reward head predicts them
        :return: Mini-batches
        """
        data = self.data
        size = len(data["rewards"])
        indices = np.random.permutation(size)
        values, returns = data["values"], data["returns"]
        if value_scale is not None:
            mean, std = value_scale
            values = (values - mean) / std
            returns = (returns - mean) / std
        for start in range(0, size, batch_size):
            idx = indices[start : start + batch_size]

            def tensor(array: np.ndarray, idx: np.ndarray = idx) -> th.Tensor:
                return th.as_tensor(array[idx], device=self.device)

            masks = tensor(data["masks"]) if "masks" in data else None
            yield MAPPOSamples(
                observations=tensor(data["observations"]),
                critic_observations={key: tensor(array) for key, array in self.critic_data.items()},
                actions=tensor(data["actions"]),
                masks=masks,
                old_values=tensor(values.astype(np.float32)),
                old_cost_values=tensor(data["cost_values"]),
                old_skip_log_prob=tensor(data["skip_log_probs"]),
                old_action_log_prob=tensor(data["action_log_probs"]),
                advantages=tensor(data["advantages"]),
                returns=tensor(returns.astype(np.float32)),
                cost_advantages=tensor(data["cost_advantages"]),
                cost_returns=tensor(data["cost_returns"]),
            )
