"""LazyIMPALA's actors: each steps its own lazy envs with a (quantised) copy of the learner's policy and returns
trajectories of decisions. :class:`LazyRolloutWorker` is plain Python (testable without Ray); LazyIMPALA runs it
as a Ray actor (:func:`make_remote_worker`)."""

import copy
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.utils import obs_as_tensor
from stable_baselines3.common.vec_env import VecEnv

from sb3_lazyact.common.deploy import quantize_linear_layers
from sb3_lazyact.common.policies import LazyActorCriticPolicy
from sb3_lazyact.common.wrappers import LAZYACT_INFO_KEY

Observation = np.ndarray | dict[str, np.ndarray]

# The per-decision arrays of a trajectory, each of shape (unroll_length, n_envs, ...)
TRAJECTORY_FIELDS = (
    "observations",
    "actions",
    "rewards",
    "episode_starts",
    "primitive_steps",
    "inference_costs",
    "behaviour_skip_log_probs",
    "behaviour_action_log_probs",
    "deployed_skips",
)


def stack_observations(observations: list[Observation], axis: int = 0) -> Observation:
    """
    :param observations: Observations of a VecEnv (arrays, or dicts of arrays for ``Dict`` spaces)
    :param axis: The new axis
    :return: Them stacked along ``axis`` (per key for dicts)
    """
    if isinstance(observations[0], dict):
        return {key: np.stack([obs[key] for obs in observations], axis=axis) for key in observations[0]}  # type: ignore[index]
    return np.stack(observations, axis=axis)  # type: ignore[arg-type]


def concatenate_observations(observations: list[Observation], axis: int) -> Observation:
    """
    :param observations: Batches of observations (arrays, or dicts of arrays)
    :param axis: The axis to join them along
    :return: The joined batch
    """
    if isinstance(observations[0], dict):
        return {key: np.concatenate([obs[key] for obs in observations], axis=axis) for key in observations[0]}  # type: ignore[index]
    return np.concatenate(observations, axis=axis)  # type: ignore[arg-type]


def flatten_leading(observations: Observation, n_leading: int = 2) -> Observation:
    """
    :param observations: A batch with ``n_leading`` leading axes (e.g. decisions x envs)
    :param n_leading: Leading axes to merge into one
    :return: The batch with those axes merged
    """
    if isinstance(observations, dict):
        return {key: flatten_leading(value, n_leading) for key, value in observations.items()}  # type: ignore[misc]
    return observations.reshape((-1, *observations.shape[n_leading:]))


def select_observations(observations: Observation, index: Any) -> Observation:
    """
    :param observations: A batch (array or dict of arrays)
    :param index: A numpy index into the leading axes
    :return: The selected entries
    """
    if isinstance(observations, dict):
        return {key: value[index] for key, value in observations.items()}
    return observations[index]


class LazyRolloutWorker:
    """
    One LazyIMPALA actor: ``n_envs`` lazy envs (each a :class:`sb3_lazyact.LazyActWrapper`, which holds the decided
    action for its ``k + 1`` primitive steps: the env's action queue), one batched forward pass of the acting
    policy per decision step over all envs (the network never runs on a skipped state), and the decision
    trajectories that the learner's V-trace needs.

    The acting policy is a copy of the learner's, refreshed by :meth:`rollout` when the learner's weights have a
    new version; with ``quantize`` its ``nn.Linear`` layers are dynamically quantised to int8
    (:func:`sb3_lazyact.common.deploy.quantize_linear_layers`) after each refresh. One torch thread.

    :param env_fn: ``env_fn(seed)`` returns the worker's VecEnv of LazyAct-wrapped envs
    :param policy_class: The learner's policy class
    :param observation_space: The learner's observation space
    :param action_space: The learner's composite action space
    :param policy_kwargs: The learner's ``policy_kwargs``
    :param unroll_length: Decisions per env per trajectory
    :param quantize: Act with an int8 copy of the policy
    :param seed: Seed of the envs and of torch in this worker
    """

    def __init__(
        self,
        env_fn: Callable[[int | None], VecEnv],
        policy_class: type[LazyActorCriticPolicy],
        observation_space: spaces.Space,
        action_space: spaces.Space,
        policy_kwargs: dict[str, Any],
        unroll_length: int,
        quantize: bool,
        seed: int | None,
    ) -> None:
        th.set_num_threads(1)
        if seed is not None:
            th.manual_seed(seed)
        self.env = BaseAlgorithm._wrap_env(env_fn(seed), verbose=0, monitor_wrapper=False)
        if self.env.observation_space != observation_space or self.env.action_space != action_space:
            raise ValueError(
                f"the actor's env has observation space {self.env.observation_space} and action space "
                f"{self.env.action_space}, the learner's are {observation_space} and {action_space}: build both from "
                "the same env id and LazyAct settings"
            )
        self.policy = policy_class(observation_space, action_space, lambda _: 0.0, **policy_kwargs)
        self.policy.set_training_mode(False)
        self.acting_policy: LazyActorCriticPolicy = self.policy
        self.unroll_length = unroll_length
        self.quantize = quantize
        self.policy_version = -1
        self.last_obs = self.env.reset()
        self.last_episode_starts = np.ones(self.env.num_envs, dtype=bool)

    def set_weights(self, state_dict: dict[str, th.Tensor], version: int) -> None:
        """
        Load the learner's weights (and quantise the acting copy).

        :param state_dict: The learner policy's ``state_dict``
        :param version: Its version (the learner's step count when it was published)
        """
        self.policy.load_state_dict(state_dict)
        # The worker's float policy only ever acts under no_grad, so a deep copy of it is safe (and cheaper than
        # rebuilding it from its constructor parameters, as quantize_acting_policy does for a trained policy)
        self.acting_policy = quantize_linear_layers(copy.deepcopy(self.policy)) if self.quantize else self.policy
        self.acting_policy.set_training_mode(False)
        self.policy_version = version

    def rollout(self, weights: list[Any] | None = None, version: int = -1) -> dict[str, Any]:
        """
        Collect ``unroll_length`` decisions in each env, after loading new weights if ``version`` differs from the
        loaded one.

        :param weights: ``[state_dict]`` or ``[ray.ObjectRef]`` of it (in a list, so that Ray hands the reference
            over unresolved and the worker pulls the weights from the object store only when they are new); None
            keeps the loaded weights
        :param version: The weights' version
        :return: The trajectories, arrays of shape ``(unroll_length, n_envs, ...)``: ``observations``, ``actions``,
            ``rewards`` (discounted inside each decision), ``episode_starts``, ``primitive_steps``,
            ``inference_costs`` (``info["lazyact"]["cost"]``), ``behaviour_skip_log_probs`` (``log mu_k(k | s)``),
            ``behaviour_action_log_probs`` (``log mu_a(a | s, k)``),
            ``deployed_skips``; the ``last_observations`` and ``last_dones`` after them; the decisions a truncation
            ended (``truncation_index``, shape (M, 2), and their ``truncation_observations``); the ``episodes``
            that ended (Monitor's ``{"r", "l", "t"}``); and ``policy_version``, ``env_seconds``,
            ``inference_seconds`` and ``primitive_step_count``
        """
        if weights is not None and version != self.policy_version:
            state_dict = weights[0]
            if not isinstance(state_dict, dict):
                import ray

                state_dict = ray.get(state_dict)
            self.set_weights(state_dict, version)
        fields: dict[str, list[Any]] = {name: [] for name in TRAJECTORY_FIELDS}
        truncation_index: list[tuple[int, int]] = []
        truncation_observations: list[Observation] = []
        episodes: list[dict[str, float]] = []
        env_seconds = inference_seconds = 0.0
        dones = np.zeros(self.env.num_envs, dtype=bool)
        for step in range(self.unroll_length):
            start = time.perf_counter()
            with th.no_grad():
                obs_tensor = obs_as_tensor(self.last_obs, th.device("cpu"))  # type: ignore[arg-type]
                actions, _, _, skip_log_probs, action_log_probs, deployed_skips = (
                    self.acting_policy.forward_with_deployed_skip(obs_tensor)
                )
            actions_np = actions.numpy()
            if isinstance(self.env.action_space, spaces.Box):
                actions_np = np.clip(actions_np, self.env.action_space.low, self.env.action_space.high)
            inference_seconds += time.perf_counter() - start
            start = time.perf_counter()
            new_obs, rewards, dones, infos = self.env.step(actions_np)
            env_seconds += time.perf_counter() - start
            fields["observations"].append(self.last_obs)
            fields["actions"].append(actions.numpy())
            fields["rewards"].append(np.asarray(rewards, dtype=np.float32))
            fields["episode_starts"].append(self.last_episode_starts.astype(np.float32))
            fields["primitive_steps"].append(np.array([info[LAZYACT_INFO_KEY]["steps"] for info in infos], dtype=np.int64))
            fields["inference_costs"].append(np.array([info[LAZYACT_INFO_KEY]["cost"] for info in infos], dtype=np.float32))
            fields["behaviour_skip_log_probs"].append(skip_log_probs.numpy().astype(np.float32))
            fields["behaviour_action_log_probs"].append(action_log_probs.numpy().astype(np.float32))
            fields["deployed_skips"].append(deployed_skips.numpy().astype(np.int64))
            for env_index, info in enumerate(infos):
                if "episode" in info:
                    episodes.append({key: float(info["episode"][key]) for key in ("r", "l", "t")})
                if (
                    dones[env_index]
                    and info.get("TimeLimit.truncated", False)
                    and info.get("terminal_observation") is not None
                ):
                    truncation_index.append((step, env_index))
                    truncation_observations.append(info["terminal_observation"])
            self.last_obs = new_obs
            self.last_episode_starts = np.asarray(dones, dtype=bool)
        trajectories: dict[str, Any] = {
            name: (stack_observations(values) if name == "observations" else np.stack(values))
            for name, values in fields.items()
        }
        trajectories["last_observations"] = self.last_obs
        trajectories["last_dones"] = np.asarray(dones, dtype=bool)
        trajectories["truncation_index"] = np.array(truncation_index, dtype=np.int64).reshape(-1, 2)
        trajectories["truncation_observations"] = (
            stack_observations(truncation_observations) if truncation_observations else None
        )
        trajectories["episodes"] = episodes
        trajectories["policy_version"] = self.policy_version
        trajectories["env_seconds"] = env_seconds
        trajectories["inference_seconds"] = inference_seconds
        trajectories["primitive_step_count"] = int(trajectories["primitive_steps"].sum())
        return trajectories

    def close(self) -> None:
        """Close the envs."""
        self.env.close()


def make_remote_worker(num_cpus: float = 1.0) -> Any:
    """
    :param num_cpus: CPUs Ray reserves for each actor
    :return: :class:`LazyRolloutWorker` as a Ray actor class (``ray.remote``); needs the ``distributed`` extra
    """
    import ray

    return ray.remote(num_cpus=num_cpus)(LazyRolloutWorker)
