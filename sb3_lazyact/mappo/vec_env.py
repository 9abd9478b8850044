"""A small vectoriser over copies of a PettingZoo ParallelEnv whose agents act on their own schedules."""

from collections.abc import Callable
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo.utils.env import AECEnv, ParallelEnv

from sb3_lazyact.common.validation import check_int_at_least

ACTION_MASK_KEY = "action_mask"


def check_env_fn(env_fn: Any) -> Callable[[], Any]:
    """
    Check that ``env_fn`` is a function (or class) that returns a new env, not an env instance.

    :param env_fn: What the user passed as ``env_fn``
    :return: ``env_fn``
    :raises TypeError: if ``env_fn`` is an env, or anything else that cannot be called
    """
    if isinstance(env_fn, (ParallelEnv, AECEnv)) or not callable(env_fn):
        kind = "an env instance" if isinstance(env_fn, (ParallelEnv, AECEnv)) else "not callable"
        raise TypeError(
            f"env_fn must be a function that returns a new PettingZoo ParallelEnv (it is called once per env copy), "
            f"got {type(env_fn).__name__} ({kind}); pass e.g. env_fn=lambda: simple_spread_v3.parallel_env(N=3) "
            "instead of the env itself"
        )
    return env_fn


def check_parallel_env(env: Any) -> ParallelEnv:
    """
    Check that ``env`` is a PettingZoo ParallelEnv whose possible agents all share one observation space and
    one action space (parameter sharing needs it).

    :param env: What ``env_fn`` returned
    :return: The env
    :raises TypeError: for an AEC env or anything that is not a ParallelEnv
    :raises ValueError: for heterogeneous agents, naming the agents and their spaces
    """
    if isinstance(env, AECEnv):
        raise TypeError(
            f"env_fn returned an AEC env ({type(env).__name__}); LazyMAPPO needs a PettingZoo ParallelEnv. Convert it "
            "with pettingzoo.utils.conversions.aec_to_parallel(env), or use the env's parallel_env() constructor"
        )
    if not isinstance(env, ParallelEnv):
        raise TypeError(
            f"env_fn must return a PettingZoo ParallelEnv, env_fn() returned {type(env).__name__}; make env_fn return "
            "a new ParallelEnv each call, e.g. env_fn=lambda: simple_spread_v3.parallel_env(N=3)"
        )
    agents = list(env.possible_agents)
    if not agents:
        raise ValueError("the ParallelEnv has no possible_agents")
    for kind in ("observation", "action"):
        get_space = getattr(env, f"{kind}_space")
        reference = get_space(agents[0])
        different = {agent: get_space(agent) for agent in agents if get_space(agent) != reference}
        if different:
            names = ", ".join(f"{agent}: {space}" for agent, space in different.items())
            wrapper = "pad_observations_v0" if kind == "observation" else "pad_action_space_v0"
            raise ValueError(
                f"LazyMAPPO shares one policy between agents, so all agents need the same {kind} space; "
                f"{agents[0]} has {reference} but {names}. Make them homogeneous first, e.g. with "
                f"supersuit.{wrapper}(env)"
            )
    return env


def actor_observation_space(observation_space: spaces.Space) -> spaces.Box:
    """
    The part of an agent's observation that the actor sees.

    :param observation_space: The agent's observation space: a ``Box``, or a ``Dict`` with an ``"observation"``
        ``Box`` (and optionally an ``"action_mask"``)
    :return: The ``Box`` of the actor's input
    """
    if isinstance(observation_space, spaces.Dict):
        inner = observation_space.spaces.get("observation")
        if not isinstance(inner, spaces.Box):
            raise ValueError(
                f"a Dict observation space needs an 'observation' Box (and optionally 'action_mask'), got {observation_space}"
            )
        return inner
    if not isinstance(observation_space, spaces.Box):
        raise ValueError(f"LazyMAPPO supports Box observations (or Dict with 'observation'), got {observation_space}")
    return observation_space


class ParallelEnvPool:
    """
    ``n_envs`` copies of a PettingZoo ParallelEnv, stepped one after the other.

    Unlike SuperSuit's ``MarkovVectorEnv`` it keeps the agents as dictionaries (LazyMAPPO's agents decide at
    different primitive steps, so an "all agents act every step" vector view does not fit), it leaves episode
    ends to the caller (terminated and truncated agents stay apart, so truncation can be bootstrapped) and it
    resets an env only when the caller asks, once all its agents are done.

    :param env_fn: Returns a new ParallelEnv
    :param n_envs: Number of copies
    """

    def __init__(self, env_fn: Callable[[], Any], n_envs: int) -> None:
        check_int_at_least("n_envs", n_envs, 1)
        check_env_fn(env_fn)
        self.envs: list[ParallelEnv] = [check_parallel_env(env_fn()) for _ in range(n_envs)]
        first = self.envs[0]
        self.possible_agents: list[str] = list(first.possible_agents)
        for env in self.envs[1:]:
            if list(env.possible_agents) != self.possible_agents:
                raise ValueError("env_fn returned envs with different possible_agents")
        self.agent_index = {agent: i for i, agent in enumerate(self.possible_agents)}
        self.n_envs = n_envs
        self.n_agents = len(self.possible_agents)
        self.observation_space = first.observation_space(self.possible_agents[0])
        self.action_space = first.action_space(self.possible_agents[0])
        self.actor_space = actor_observation_space(self.observation_space)
        self.obs_dim = int(np.prod(self.actor_space.shape))
        self.has_state = self._has_state(first)
        self.state_dim = self._state_dim(first)
        # Latest actor observation of each agent (zeros once it is dead), per env: (n_envs, n_agents, obs_dim)
        self.last_obs = np.zeros((n_envs, self.n_agents, self.obs_dim), dtype=np.float32)
        self.last_masks: list[dict[str, np.ndarray | None]] = [{} for _ in range(n_envs)]
        self.alive: list[set[str]] = [set() for _ in range(n_envs)]

    @staticmethod
    def _has_state(env: ParallelEnv) -> bool:
        if not callable(getattr(env, "state", None)):
            return False
        try:
            env.reset(seed=None)
            env.state()
        except NotImplementedError:
            return False
        return True

    def _state_dim(self, env: ParallelEnv) -> int:
        if not self.has_state:
            return self.n_agents * self.obs_dim
        state_space = getattr(env, "state_space", None)
        if isinstance(state_space, spaces.Box):
            return int(np.prod(state_space.shape))
        return int(np.asarray(env.state()).size)

    def actor_obs(self, observation: Any) -> np.ndarray:
        """
        :param observation: One agent's observation
        :return: The actor's input, flat float32
        """
        if isinstance(observation, dict):
            observation = observation["observation"]
        return np.asarray(observation, dtype=np.float32).reshape(-1)

    @staticmethod
    def action_mask(observation: Any, info: dict[str, Any] | None) -> np.ndarray | None:
        """
        :param observation: One agent's observation
        :param info: Its info
        :return: Its action mask (from the observation dict, else from the info), or None
        """
        if isinstance(observation, dict) and ACTION_MASK_KEY in observation:
            return np.asarray(observation[ACTION_MASK_KEY], dtype=bool)
        if info and ACTION_MASK_KEY in info:
            return np.asarray(info[ACTION_MASK_KEY], dtype=bool)
        return None

    def _store(self, env_idx: int, observations: dict[str, Any], infos: dict[str, Any]) -> None:
        for agent, observation in observations.items():
            if agent not in self.agent_index:
                continue
            self.last_obs[env_idx, self.agent_index[agent]] = self.actor_obs(observation)
            self.last_masks[env_idx][agent] = self.action_mask(observation, infos.get(agent))

    def reset(self, env_idx: int, seed: int | None = None) -> None:
        """
        Reset one env and record its agents and their first observations.

        :param env_idx: Which env
        :param seed: Seed of the reset
        """
        observations, infos = self.envs[env_idx].reset(seed=seed)
        unknown = set(observations) - set(self.agent_index)
        if unknown:
            raise RuntimeError(f"reset() returned observations of agents {sorted(unknown)} not in possible_agents")
        self.last_obs[env_idx] = 0.0
        self.last_masks[env_idx] = {}
        self.alive[env_idx] = set(self.envs[env_idx].agents)
        self._store(env_idx, observations, infos)

    def step(self, env_idx: int, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        """
        Step one env. Agents that were not alive after the previous reset / step may not appear: LazyMAPPO
        does not support agents that join mid-episode.

        :param env_idx: Which env
        :param actions: An action per alive agent
        :return: PettingZoo's ``(observations, rewards, terminations, truncations, infos)``
        :raises RuntimeError: if an agent appears mid-episode
        """
        observations, rewards, terminations, truncations, infos = self.envs[env_idx].step(actions)
        newcomers = (set(observations) | set(rewards)) - self.alive[env_idx]
        if newcomers:
            raise RuntimeError(
                f"agents {sorted(newcomers)} appeared mid-episode in env {env_idx}; LazyMAPPO supports agents that "
                "leave (die) mid-episode but not agents that join: every agent must be present from reset()"
            )
        self._store(env_idx, observations, infos)
        return observations, rewards, terminations, truncations, infos

    def mark_dead(self, env_idx: int, agent: str) -> None:
        """
        Forget an agent that is done: it no longer acts and its slot of the fallback global state is zero.

        :param env_idx: Which env
        :param agent: The agent
        """
        self.alive[env_idx].discard(agent)
        self.last_obs[env_idx, self.agent_index[agent]] = 0.0
        self.last_masks[env_idx].pop(agent, None)

    def global_state(self, env_idx: int) -> np.ndarray:
        """
        :param env_idx: Which env
        :return: ``env.state()`` if the env has one, else all agents' latest observations concatenated in
            ``possible_agents`` order, zeros for dead agents
        """
        if self.has_state:
            return np.asarray(self.envs[env_idx].state(), dtype=np.float32).reshape(-1)
        return self.last_obs[env_idx].reshape(-1).copy()

    def close(self) -> None:
        """Close all envs."""
        for env in self.envs:
            env.close()
