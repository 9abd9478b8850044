"""Deployment of a lazy policy: an action-queue runner and inference / FLOPs / time accounting."""

import time
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecMonitor, is_vecenv_wrapped
from torch.utils.flop_counter import FlopCounterMode

from sb3_lazyact.common.distributions import split_composite_space
from sb3_lazyact.common.policies import LazyActorCriticPolicy
from sb3_lazyact.common.wrappers import LazyActWrapper, composite_action_space, decode_inner_action


def _policy_of(model: BaseAlgorithm | ActorCriticPolicy) -> ActorCriticPolicy:
    policy = model.policy if isinstance(model, BaseAlgorithm) else model
    if not isinstance(policy, ActorCriticPolicy):
        raise TypeError(f"model must be a LazyPPO or PPO model (or an actor-critic policy), got {type(model).__name__}")
    return policy


class LazyRunner:
    """
    Runs a trained policy on raw (not LazyAct-wrapped) environments, calling the network only when needed.

    One action queue per env: at each primitive step, the envs whose queue is empty are batched into one
    forward pass; a LazyAct policy's decision ``(k, a)`` fills the queue with ``k + 1`` copies of ``a``, and
    every env then takes the first action of its queue. An episode start clears that env's queue. A plain
    SB3 policy (PPO) is run the same way with k = 0, so it infers at every step.

    Usage::

        runner = LazyRunner(model, n_envs=env.num_envs)
        obs = env.reset()
        while ...:
            obs, rewards, dones, infos = env.step(runner.act(obs))
            runner.reset(dones)

    :param model: A LazyPPO or PPO model, or its policy
    :param n_envs: Number of environments the runner acts in
    :param deterministic: Use the mode of the policy instead of sampling
    :param acting_policy: Optional replacement of the policy used for the forward pass (e.g. a quantised
        copy); it must take the same inputs and give the same outputs
    """

    def __init__(
        self,
        model: BaseAlgorithm | ActorCriticPolicy,
        n_envs: int = 1,
        deterministic: bool = True,
        acting_policy: ActorCriticPolicy | None = None,
    ) -> None:
        if isinstance(n_envs, bool) or not isinstance(n_envs, int) or n_envs < 1:
            raise ValueError(f"n_envs must be an int >= 1, got {n_envs!r}")
        self.policy = _policy_of(model)
        self.acting_policy = acting_policy if acting_policy is not None else self.policy
        self.n_envs = n_envs
        self.deterministic = deterministic
        self.is_lazy = isinstance(self.policy, LazyActorCriticPolicy)
        if self.is_lazy:
            self.max_skip, _ = split_composite_space(self.policy.action_space)
            self.inner_action_space = self.policy.inner_action_space
            self.raw_action_space = None
        else:
            self.max_skip = 0
            self.raw_action_space = self.policy.action_space
        self._queues: list[list[Any]] = [[] for _ in range(n_envs)]
        self.inferences = 0
        self.forward_calls = 0
        self.steps = 0
        self.inference_seconds = 0.0

    def reset(self, episode_starts: np.ndarray | list[bool] | None = None) -> None:
        """
        Clear the queues of the envs whose episode (re)starts.

        :param episode_starts: One bool per env (e.g. the ``dones`` of ``VecEnv.step``); None clears all
        """
        if episode_starts is None:
            self._queues = [[] for _ in range(self.n_envs)]
            return
        for index, start in enumerate(np.asarray(episode_starts).reshape(-1)):
            if start:
                self._queues[index] = []

    def queue_lengths(self) -> list[int]:
        """:return: The number of queued actions of each env"""
        return [len(queue) for queue in self._queues]

    def _decide(self, observations: Any) -> list[tuple[int, Any]]:
        start = time.perf_counter()
        with th.no_grad():
            obs_tensor, _ = self.acting_policy.obs_to_tensor(observations)
            actions = self.acting_policy._predict(obs_tensor, deterministic=self.deterministic).cpu().numpy()
        self.inference_seconds += time.perf_counter() - start
        self.forward_calls += 1
        self.inferences += len(actions)
        decisions = []
        for flat in actions:
            if self.is_lazy:
                skip = int(np.rint(flat[0]))
                inner = flat[1:]
                if isinstance(self.inner_action_space, spaces.Box):
                    inner = np.clip(inner, self.inner_action_space.low, self.inner_action_space.high)
                decisions.append((skip, inner))
            else:
                raw = flat
                if isinstance(self.raw_action_space, spaces.Box):
                    raw = np.clip(flat, self.raw_action_space.low, self.raw_action_space.high)
                decisions.append((0, raw))
        return decisions

    def act(self, observations: Any) -> np.ndarray:
        """
        One primitive action per env; the network runs only for envs whose queue is empty.

        :param observations: Batched observations of the ``n_envs`` envs (as a VecEnv returns them)
        :return: Batched raw actions, ready for ``VecEnv.step``
        """
        empty = [index for index, queue in enumerate(self._queues) if not queue]
        if empty:
            if isinstance(observations, dict):
                subset: Any = {key: np.asarray(value)[empty] for key, value in observations.items()}
            else:
                subset = np.asarray(observations)[empty]
            for index, (skip, inner) in zip(empty, self._decide(subset), strict=False):
                self._queues[index] = [inner] * (skip + 1)
        self.steps += self.n_envs
        chosen = [queue.pop(0) for queue in self._queues]
        return np.stack([np.asarray(action) for action in chosen])

    def to_env_action(self, flat_inner: np.ndarray, env_action_space: spaces.Space) -> Any:
        """
        Decode the flat inner action of one env into the raw env's action format.

        :param flat_inner: Inner action as queued
        :param env_action_space: The raw env's action space
        :return: The action in the raw env's format
        """
        return decode_inner_action(flat_inner, env_action_space)

    @property
    def skip_ratio(self) -> float:
        """Fraction of primitive steps at which no network ran."""
        return 0.0 if self.steps == 0 else 1.0 - self.inferences / self.steps


def count_inference_flops(model: BaseAlgorithm | ActorCriticPolicy, observation_space: spaces.Space | None = None) -> int:
    """
    FLOPs of one deterministic acting forward pass (batch of one), counted by ``torch.utils.flop_counter``.

    :param model: A LazyPPO or PPO model, or its policy
    :param observation_space: Space to sample the observation from (default: the policy's)
    :return: FLOPs per inference
    """
    policy = _policy_of(model)
    space = observation_space or policy.observation_space
    observation = space.sample()
    with th.no_grad():
        obs_tensor, _ = policy.obs_to_tensor(observation)
        counter = FlopCounterMode(display=False)
        with counter:
            policy._predict(obs_tensor, deterministic=True)
    return int(counter.get_total_flops())


def _as_raw_vec_env(env: gym.Env | VecEnv | str) -> VecEnv:
    if isinstance(env, str):
        env = gym.make(env)
    if not isinstance(env, VecEnv):
        if not isinstance(env, gym.Env):
            raise TypeError(f"env must be an env id, a gymnasium.Env or a VecEnv, got {type(env).__name__}")
        if not isinstance(env, Monitor) and not _is_wrapped(env, Monitor):
            env = Monitor(env)
        single_env = env
        env = DummyVecEnv([lambda: single_env])
    if any(env.env_is_wrapped(LazyActWrapper)):
        raise ValueError(
            "env is LazyAct-wrapped: evaluate_lazy_policy runs the policy on the raw env (the runner repeats "
            "actions itself). Build it with make_lazy_vec_env(..., lazy_wrapper=False) or pass the plain env"
        )
    return env


def _is_wrapped(env: gym.Env, wrapper: type[gym.Wrapper]) -> bool:
    while isinstance(env, gym.Wrapper):
        if isinstance(env, wrapper):
            return True
        env = env.env
    return False


def check_env_matches_model(policy: ActorCriticPolicy, env: VecEnv) -> None:
    """
    Check that a raw env's spaces fit the policy.

    :param policy: LazyAct or plain actor-critic policy
    :param env: The raw VecEnv
    :raises ValueError: naming the mismatched space
    """
    if env.observation_space != policy.observation_space:
        raise ValueError(
            f"observation_space mismatch: the model expects {policy.observation_space}, the env has {env.observation_space}"
        )
    if isinstance(policy, LazyActorCriticPolicy):
        max_skip, _ = split_composite_space(policy.action_space)
        try:
            expected = composite_action_space(env.action_space, max_skip)
        except (TypeError, ValueError) as error:
            raise ValueError(f"action_space mismatch: {error}") from error
        if expected != policy.action_space:
            raise ValueError(
                f"action_space mismatch: the model acts in {policy.action_space} (skip length first), "
                f"the env's action space {env.action_space} gives {expected}"
            )
    elif env.action_space != policy.action_space:
        raise ValueError(f"action_space mismatch: the model acts in {policy.action_space}, the env in {env.action_space}")


def evaluate_lazy_policy(
    model: BaseAlgorithm | ActorCriticPolicy,
    env: gym.Env | VecEnv | str,
    n_eval_episodes: int = 10,
    deterministic: bool = True,
    count_flops: bool = True,
    acting_policy: ActorCriticPolicy | None = None,
    return_episode_rewards: bool = False,
) -> dict[str, Any]:
    """
    Evaluate a LazyPPO (or a plain PPO, every step an inference) on a raw env with :class:`LazyRunner`,
    in the spirit of SB3's ``evaluate_policy``: episodes are split evenly across the envs of a VecEnv, and
    the ``Monitor`` statistics (raw rewards, primitive lengths) are used where the env has a Monitor.

    :param model: A LazyPPO or PPO model, or its policy
    :param env: Raw env id, gymnasium env or VecEnv (without LazyActWrapper)
    :param n_eval_episodes: Episodes to run (>= 1)
    :param deterministic: Use the mode of the policy
    :param count_flops: Count the FLOPs of one inference with ``torch.utils.flop_counter``
    :param acting_policy: Optional replacement policy for the forward pass (e.g. quantised)
    :param return_episode_rewards: Also return the per-episode rewards and lengths
    :return: ``mean_reward``, ``std_reward`` (undiscounted primitive returns), ``mean_length``,
        ``skip_ratio``, ``inferences``, ``forward_calls``, ``steps`` (primitive), ``flops_per_inference``,
        ``flops``, ``inference_seconds``, ``torch_threads`` (and ``episode_rewards``, ``episode_lengths``)
    """
    if isinstance(n_eval_episodes, bool) or not isinstance(n_eval_episodes, int) or n_eval_episodes < 1:
        raise ValueError(f"n_eval_episodes must be an int >= 1, got {n_eval_episodes!r}")
    policy = _policy_of(model)
    vec_env = _as_raw_vec_env(env)
    check_env_matches_model(policy, vec_env)
    is_monitored = is_vecenv_wrapped(vec_env, VecMonitor) or vec_env.env_is_wrapped(Monitor)[0]

    n_envs = vec_env.num_envs
    runner = LazyRunner(policy, n_envs=n_envs, deterministic=deterministic, acting_policy=acting_policy)
    episode_rewards: list[float] = []
    episode_lengths: list[int] = []
    episode_counts = np.zeros(n_envs, dtype=int)
    episode_count_targets = np.array([(n_eval_episodes + i) // n_envs for i in range(n_envs)], dtype=int)
    current_rewards = np.zeros(n_envs)
    current_lengths = np.zeros(n_envs, dtype=int)
    env_action_space = vec_env.action_space
    observations = vec_env.reset()
    while (episode_counts < episode_count_targets).any():
        queued = runner.act(observations)
        actions = [runner.to_env_action(action, env_action_space) for action in queued]
        observations, rewards, dones, infos = vec_env.step(np.stack([np.asarray(a) for a in actions]))
        current_rewards += rewards
        current_lengths += 1
        for index in range(n_envs):
            if not dones[index] or episode_counts[index] >= episode_count_targets[index]:
                continue
            info = infos[index]
            if is_monitored:
                if "episode" in info:
                    episode_rewards.append(float(info["episode"]["r"]))
                    episode_lengths.append(int(info["episode"]["l"]))
                    episode_counts[index] += 1
            else:
                episode_rewards.append(float(current_rewards[index]))
                episode_lengths.append(int(current_lengths[index]))
                episode_counts[index] += 1
        current_rewards[dones] = 0
        current_lengths[dones] = 0
        runner.reset(dones)

    flops_per_inference = count_inference_flops(policy) if count_flops else None
    result: dict[str, Any] = {
        "mean_reward": float(np.mean(episode_rewards)),
        "std_reward": float(np.std(episode_rewards)),
        "mean_length": float(np.mean(episode_lengths)),
        "episodes": len(episode_rewards),
        "skip_ratio": runner.skip_ratio,
        "inferences": runner.inferences,
        "forward_calls": runner.forward_calls,
        "steps": runner.steps,
        "flops_per_inference": flops_per_inference,
        "flops": None if flops_per_inference is None else flops_per_inference * runner.inferences,
        "inference_seconds": runner.inference_seconds,
        "torch_threads": th.get_num_threads(),
    }
    if return_episode_rewards:
        result["episode_rewards"] = episode_rewards
        result["episode_lengths"] = episode_lengths
    return result
