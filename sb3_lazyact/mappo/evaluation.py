"""Deployment of a LazyMAPPO policy: per-agent action queues on a raw ParallelEnv, with inference accounting."""

from collections.abc import Callable
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces

from sb3_lazyact.common.lagrangian import skip_ratio
from sb3_lazyact.common.wrappers import decode_inner_action
from sb3_lazyact.mappo.mappo import LazyMAPPO
from sb3_lazyact.mappo.vec_env import ParallelEnvPool


def evaluate_lazy_mappo(
    model: LazyMAPPO,
    env_fn: Callable[[], Any],
    n_eval_episodes: int = 10,
    deterministic: bool = True,
    seed: int | None = None,
) -> dict[str, Any]:
    """
    Run a LazyMAPPO policy for whole episodes the way it would be deployed: each agent has an action queue;
    at each primitive step the agents whose queue is empty (or whose queued action the env's action mask now
    rules out) are batched into one actor forward; the others repeat their queued action. The critic never runs.

    :param model: The trained model
    :param env_fn: Returns a new ParallelEnv of the kind the model was trained on
    :param n_eval_episodes: Episodes to run (one after the other, in one env)
    :param deterministic: Modes of the skip and action distributions instead of samples
    :param seed: Seed of the first reset (the following resets get ``seed + i``)
    :return: ``mean_reward`` and ``std_reward`` (episode reward summed over agents), ``episode_rewards``,
        ``episode_lengths``, ``skip_ratio`` (over the agents' decisions), ``inferences`` (actor rows),
        ``forward_calls`` and ``agent_steps`` (primitive steps summed over live agents)
    """
    if isinstance(n_eval_episodes, bool) or not isinstance(n_eval_episodes, int) or n_eval_episodes < 1:
        raise ValueError(f"n_eval_episodes must be an int >= 1, got {n_eval_episodes!r}")
    pool = ParallelEnvPool(env_fn, 1)
    if pool.obs_dim != model.env.obs_dim or pool.action_space != model.env.action_space:
        raise ValueError(
            f"env mismatch: the model acts on observations of size {model.env.obs_dim} in {model.env.action_space}, "
            f"the env has {pool.obs_dim} and {pool.action_space}"
        )
    policy = model.policy
    action_space = pool.action_space
    discrete = isinstance(action_space, spaces.Discrete)
    episode_rewards: list[float] = []
    episode_lengths: list[int] = []
    decision_steps: list[int] = []
    inferences = forward_calls = agent_steps = 0
    for episode in range(n_eval_episodes):
        pool.reset(0, seed=None if seed is None else seed + episode)
        queues: dict[str, tuple[Any, int, int]] = {}  # agent -> (env action, remaining steps, steps so far)
        total_reward, length = 0.0, 0
        while pool.alive[0]:
            alive = [agent for agent in pool.possible_agents if agent in pool.alive[0]]
            for agent in list(queues):
                mask = pool.last_masks[0].get(agent)
                if discrete and mask is not None and not mask[int(queues[agent][0]) - int(action_space.start)]:  # type: ignore[attr-defined]
                    decision_steps.append(queues.pop(agent)[2])
            deciders = [agent for agent in alive if agent not in queues]
            if deciders:
                indices = [pool.agent_index[agent] for agent in deciders]
                masks_list = [pool.last_masks[0].get(agent) for agent in deciders]
                masks = None
                if discrete and any(m is not None for m in masks_list):
                    n_actions = int(action_space.n)  # type: ignore[attr-defined]
                    masks = th.as_tensor(
                        np.stack([m if m is not None else np.ones(n_actions, dtype=bool) for m in masks_list])
                    )
                with th.no_grad():
                    observations = th.as_tensor(pool.last_obs[0, indices], device=model.device)
                    actions, _, _ = policy.act(observations, masks, deterministic=deterministic)
                forward_calls += 1
                inferences += len(deciders)
                for agent, flat in zip(deciders, actions.cpu().numpy(), strict=True):
                    env_action = decode_inner_action(flat[1:], action_space)
                    if isinstance(action_space, spaces.Box):
                        env_action = np.clip(env_action, action_space.low, action_space.high)
                    queues[agent] = (env_action, round(float(flat[0])) + 1, 0)
            _, rewards, terminations, truncations, _ = pool.step(0, {agent: queues[agent][0] for agent in alive})
            length += 1
            agent_steps += len(alive)
            present = set(pool.envs[0].agents)
            for agent in alive:
                total_reward += float(rewards.get(agent, 0.0))
                env_action, remaining, steps = queues[agent]
                queues[agent] = (env_action, remaining - 1, steps + 1)
                done = terminations.get(agent, False) or truncations.get(agent, False) or agent not in present
                if done or remaining - 1 == 0:
                    decision_steps.append(queues.pop(agent)[2])
                if done:
                    pool.mark_dead(0, agent)
        episode_rewards.append(total_reward)
        episode_lengths.append(length)
    pool.close()
    return {
        "mean_reward": float(np.mean(episode_rewards)),
        "std_reward": float(np.std(episode_rewards)),
        "episode_rewards": episode_rewards,
        "episode_lengths": episode_lengths,
        "skip_ratio": skip_ratio(decision_steps),
        "inferences": inferences,
        "forward_calls": forward_calls,
        "agent_steps": agent_steps,
    }
