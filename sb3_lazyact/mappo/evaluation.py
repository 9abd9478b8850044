"""Deployment of a LazyMAPPO policy: per-agent action queues on a raw ParallelEnv, with inference accounting."""

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from torch.utils.flop_counter import FlopCounterMode

from sb3_lazyact.common.lagrangian import skip_ratio
from sb3_lazyact.common.masks import is_action_allowed
from sb3_lazyact.common.validation import check_int_at_least
from sb3_lazyact.common.wrappers import decode_inner_action
from sb3_lazyact.mappo.mappo import LazyMAPPO
from sb3_lazyact.mappo.vec_env import ParallelEnvPool


def count_actor_flops(model: LazyMAPPO) -> int:
    """
    FLOPs of one agent's deterministic deployment forward (:meth:`LazyMAPPOPolicy.decide`: features extractor, actor
    MLP, skip head and action head; the critic excluded),
    counted by ``torch.utils.flop_counter``.

    :param model: A LazyMAPPO model
    :return: FLOPs per inference (one agent's decision)
    """
    observation = th.zeros((1, *model.observation_space.shape), dtype=th.float32, device=model.device)
    counter = FlopCounterMode(display=False)
    with th.no_grad(), counter:
        model.policy.decide(observation, None, deterministic=True)
    return int(counter.get_total_flops())


def evaluate_lazy_mappo(
    model: LazyMAPPO,
    env_fn: Callable[[], Any],
    n_eval_episodes: int = 10,
    deterministic: bool = True,
    seed: int | None = None,
    count_flops: bool = True,
    return_decision_grids: bool = False,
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
    :param count_flops: Count the FLOPs of one agent's actor forward with ``torch.utils.flop_counter``
    :param return_decision_grids: Also return ``decision_grids``: per episode a boolean array of shape
        ``(n_possible_agents, episode_length)``, True where the agent ran inference at that primitive step
        (agents in ``possible_agents`` order; see :func:`plot_decision_grid`)
    :return: ``mean_reward`` and ``std_reward`` (episode reward summed over agents), ``episode_rewards``,
        ``episode_lengths``, ``mean_length`` (primitive steps of the env), ``episodes``, ``skip_ratio`` (over the
        agents' decisions), ``inferences`` (actor rows), ``forward_calls``, ``agent_steps`` and ``steps`` (both:
        primitive steps summed over live agents, the unit of the skip ratio), ``flops_per_inference`` and
        ``flops`` (actor only), ``inference_seconds`` (around the actor forward only), ``torch_threads``,
        ``quantized`` (always False) and ``acting_path`` (``"actor"``)
    """
    check_int_at_least("n_eval_episodes", n_eval_episodes, 1)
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
    forced_decisions = 0
    used_masks = False
    decision_grids: list[np.ndarray] = []
    inferences = forward_calls = agent_steps = 0
    inference_seconds = 0.0
    for episode in range(n_eval_episodes):
        pool.reset(0, seed=None if seed is None else seed + episode)
        queues: dict[str, tuple[Any, int, int]] = {}  # agent -> (env action, remaining steps, steps so far)
        used_masks = used_masks or any(mask is not None for mask in pool.last_masks[0].values())
        total_reward, length = 0.0, 0
        grid_columns: list[np.ndarray] = []
        while pool.alive[0]:
            alive = [agent for agent in pool.possible_agents if agent in pool.alive[0]]
            for agent in list(queues):
                mask = pool.last_masks[0].get(agent)
                if discrete and mask is not None and not is_action_allowed(mask, queues[agent][0], action_space):
                    decision_steps.append(queues.pop(agent)[2])
                    forced_decisions += 1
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
                observations = th.as_tensor(pool.last_obs[0, indices], device=model.device)
                start = time.perf_counter()
                with th.no_grad():
                    actions = policy.decide(observations, masks, deterministic=deterministic)
                inference_seconds += time.perf_counter() - start
                forward_calls += 1
                inferences += len(deciders)
                for agent, flat in zip(deciders, actions.cpu().numpy(), strict=True):
                    env_action = decode_inner_action(flat[1:], action_space)
                    if isinstance(action_space, spaces.Box):
                        env_action = np.clip(env_action, action_space.low, action_space.high)
                    queues[agent] = (env_action, round(float(flat[0])) + 1, 0)
            column = np.zeros(len(pool.possible_agents), dtype=bool)
            column[[pool.agent_index[agent] for agent in deciders]] = True
            grid_columns.append(column)
            _, rewards, terminations, truncations, _ = pool.step(0, {agent: queues[agent][0] for agent in alive})
            length += 1
            agent_steps += len(alive)
            present = pool.present[0]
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
        decision_grids.append(np.stack(grid_columns, axis=1))
    pool.close()
    flops_per_inference = count_actor_flops(model) if count_flops else None
    result: dict[str, Any] = {
        "mean_reward": float(np.mean(episode_rewards)),
        "std_reward": float(np.std(episode_rewards)),
        "episode_rewards": episode_rewards,
        "episode_lengths": episode_lengths,
        "mean_length": float(np.mean(episode_lengths)),
        "episodes": len(episode_rewards),
        "skip_ratio": skip_ratio(decision_steps),
        "inferences": inferences,
        "forward_calls": forward_calls,
        "agent_steps": agent_steps,
        "steps": agent_steps,
        "flops_per_inference": flops_per_inference,
        "flops": None if flops_per_inference is None else flops_per_inference * inferences,
        "inference_seconds": inference_seconds,
        "torch_threads": th.get_num_threads(),
        "quantized": False,
        "acting_path": "actor",
        # as for single-agent models: repeats cut by an agent's action mask, and whether the env had masks
        "forced_decisions": forced_decisions,
        "action_masks": used_masks,
    }
    if return_decision_grids:
        result["decision_grids"] = decision_grids
    return result


def plot_decision_grid(
    grid: np.ndarray,
    path: str | Path,
    agent_names: list[str] | None = None,
    title: str | None = None,
) -> Path:
    """
    Draw a decision grid (the LazyAct paper's Fig 9): agents on the rows, primitive steps on the columns, a
    filled cell where the agent ran inference, and save it as PNG with matplotlib.

    :param grid: Boolean array ``(n_agents, n_steps)``, e.g. one of ``evaluate_lazy_mappo(...,
        return_decision_grids=True)["decision_grids"]``
    :param path: Where to write the PNG
    :param agent_names: Row labels (default ``agent 0``, ``agent 1``, ...)
    :param title: Figure title (default: the share of agent-steps with an inference)
    :return: The path written
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    grid = np.asarray(grid, dtype=bool)
    if grid.ndim != 2 or grid.size == 0:
        raise ValueError(f"grid must be a non-empty 2-D array (agents x steps), got shape {grid.shape}")
    n_agents, n_steps = grid.shape
    names = agent_names if agent_names is not None else [f"agent {i}" for i in range(n_agents)]
    if len(names) != n_agents:
        raise ValueError(f"agent_names has {len(names)} names for a grid of {n_agents} agents")
    figure, axis = plt.subplots(figsize=(max(4.0, 0.25 * n_steps + 1.5), 0.45 * n_agents + 1.2))
    axis.imshow(grid, aspect="auto", cmap="Greys", vmin=0, vmax=1.4, interpolation="nearest")
    axis.set_yticks(range(n_agents), names)
    axis.set_xlabel("primitive step")
    axis.set_xticks(np.arange(-0.5, n_steps, 1), minor=True)
    axis.set_yticks(np.arange(-0.5, n_agents, 1), minor=True)
    axis.grid(which="minor", color="0.8", linewidth=0.5)
    axis.tick_params(which="minor", length=0)
    axis.set_title(title or f"inference (filled) in {grid.mean():.0%} of agent-steps")
    figure.tight_layout()
    path = Path(path)
    figure.savefig(path, dpi=120)
    plt.close(figure)
    return path
