"""Vectorisers over copies of a PettingZoo ParallelEnv whose agents act on their own schedules.

One interface, two execution strategies (as SB3's ``DummyVecEnv`` / ``SubprocVecEnv``): :class:`ParallelEnvPool`
steps the copies one after the other in this process, :class:`SubprocParallelEnvPool` steps them in worker
processes. Both keep the agents as dictionaries (LazyMAPPO's agents decide at different primitive steps), leave
episode ends to the caller (terminated and truncated agents stay apart, so truncation can be bootstrapped) and reset
a copy only when the caller asks, once all its agents are done.
"""

import contextlib
import multiprocessing as mp
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from multiprocessing.connection import Connection
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo.utils.env import AECEnv, ParallelEnv
from stable_baselines3.common.preprocessing import is_image_space, is_image_space_channels_first
from stable_baselines3.common.vec_env.base_vec_env import CloudpickleWrapper

from sb3_lazyact.common.validation import check_int_at_least
from sb3_lazyact.mappo.supersuit_compat import SUPERSUIT_VEC_ENV_ADVICE, fix_supersuit_faults, is_supersuit_vec_env

ACTION_MASK_KEY = "action_mask"

# What one env copy reports after a reset or a step, besides PettingZoo's tuple: the agents still present
# (``env.agents``) and ``env.state()`` (None for an env without one)
StepResult = tuple[dict, dict, dict, dict, dict, list, Any]
ResetResult = tuple[dict, dict, list, Any]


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
    one action space (parameter sharing needs it), and work around SuperSuit's faults in it
    (:func:`sb3_lazyact.mappo.supersuit_compat.fix_supersuit_faults`).

    :param env: What ``env_fn`` returned
    :return: The env
    :raises TypeError: for an AEC env, a SuperSuit vectorised env or anything that is not a ParallelEnv
    :raises ValueError: for heterogeneous agents, naming the agents and their spaces
    """
    if isinstance(env, AECEnv):
        raise TypeError(
            f"env_fn returned an AEC env ({type(env).__name__}); LazyMAPPO needs a PettingZoo ParallelEnv. Convert it "
            "with pettingzoo.utils.conversions.aec_to_parallel(env), or use the env's parallel_env() constructor"
        )
    if is_supersuit_vec_env(env):
        raise TypeError(
            f"env_fn returned a SuperSuit vectorised env ({type(env).__name__}); LazyMAPPO vectorises the ParallelEnv "
            f"itself (its agents decide at different steps and its critic groups each copy's agents): "
            f"{SUPERSUIT_VEC_ENV_ADVICE}"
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
    return fix_supersuit_faults(env)


def actor_observation_space(observation_space: spaces.Space) -> spaces.Box:
    """
    The part of an agent's observation that the actor sees, as the env gives it.

    :param observation_space: The agent's observation space: a ``Box``, or a ``Dict`` with an ``"observation"``
        ``Box`` (and optionally an ``"action_mask"``)
    :return: The ``Box`` of the actor's input, before :func:`network_layout`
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


def _is_image_like(space: spaces.Box) -> bool:
    return is_image_space(space, check_channels=False) or is_image_space(space, check_channels=False, normalized_image=True)


def network_layout(space: spaces.Box) -> tuple[spaces.Box, str]:
    """
    The layout in which observations (or states) reach the networks. SB3's CNNs take channel-first images;
    PettingZoo and SuperSuit give them channel-last (``(H, W, C)``) or, after ``color_reduction_v0``, without a
    channel axis (``(H, W)``). As SB3's ``VecTransposeImage``, a channel-last image (uint8 in [0, 255], or float in
    [0, 1] after ``dtype_v0`` + ``normalize_obs_v0``) is moved to ``(C, H, W)``; a 2-d image gets a channel axis
    ``(1, H, W)``. Anything else is kept as it is (the MLP flattens it).

    :param space: The env's ``Box``
    :return: The network's ``Box`` and the transform: ``"none"``, ``"transpose"`` or ``"channel"``
    """
    if len(space.shape) == 2:
        candidate = spaces.Box(
            low=np.expand_dims(space.low, -1),
            high=np.expand_dims(space.high, -1),
            dtype=space.dtype,  # type: ignore[arg-type]
        )
        if _is_image_like(candidate):
            return spaces.Box(low=space.low[None], high=space.high[None], dtype=space.dtype), "channel"  # type: ignore[arg-type]
        return space, "none"
    if len(space.shape) == 3 and _is_image_like(space) and not is_image_space_channels_first(space):
        return (
            spaces.Box(
                low=np.transpose(space.low, (2, 0, 1)),
                high=np.transpose(space.high, (2, 0, 1)),
                dtype=space.dtype,  # type: ignore[arg-type]
            ),
            "transpose",
        )
    return space, "none"


def apply_layout(array: Any, transform: str, dtype: np.dtype) -> np.ndarray:
    """
    :param array: One observation (or state) as the env gives it
    :param transform: From :func:`network_layout`
    :param dtype: The dtype of the network's space
    :return: The array in the network's layout
    """
    array = np.asarray(array, dtype=dtype)
    if transform == "transpose":
        return np.ascontiguousarray(np.transpose(array, (2, 0, 1)))
    if transform == "channel":
        return array[None]
    return array


def _env_has_state(env: ParallelEnv) -> bool:
    if not callable(getattr(env, "state", None)):
        return False
    try:
        env.reset(seed=None)
        env.state()
    except NotImplementedError:
        return False
    return True


def _state_or_none(env: ParallelEnv, has_state: bool) -> Any:
    return np.asarray(env.state()) if has_state else None


def _describe(env: ParallelEnv) -> dict[str, Any]:
    # What the pools need to know of a copy, computed where the copy lives
    agents = list(env.possible_agents)
    has_state = _env_has_state(env)
    state_space = getattr(env, "state_space", None) if has_state else None
    example_state = np.asarray(env.state()) if has_state else None
    return {
        "possible_agents": agents,
        "observation_space": env.observation_space(agents[0]),
        "action_space": env.action_space(agents[0]),
        "has_state": has_state,
        "state_space": state_space if isinstance(state_space, spaces.Box) else None,
        "example_state": example_state,
    }


class BaseParallelEnvPool(ABC):
    """
    What both pools share: the agents' latest observations (in the networks' layout), masks, live agents and
    global states, kept in this process. Subclasses say where the copies run (:meth:`_reset_envs`,
    :meth:`_step_envs`).

    Attributes: ``possible_agents``, ``agent_index``, ``n_envs`` (also ``num_envs``, for SB3's callbacks),
    ``n_agents``, ``observation_space`` (an agent's, as the env gives it), ``action_space``, ``actor_space``
    (the actor's input in the networks' layout, see :func:`network_layout`), ``state_space`` (likewise for the
    global state), ``has_state``, ``last_obs`` (``(n_envs, n_agents, *actor_space.shape)``, zeros for dead
    agents), ``last_masks``, ``alive`` and ``present`` (``env.agents`` after the last reset / step).
    """

    def _setup(self, description: dict[str, Any], n_envs: int) -> None:
        self.possible_agents: list[str] = list(description["possible_agents"])
        self.agent_index = {agent: i for i, agent in enumerate(self.possible_agents)}
        self.n_envs = n_envs
        self.num_envs = n_envs
        self.n_agents = len(self.possible_agents)
        self.observation_space = description["observation_space"]
        self.action_space = description["action_space"]
        self.actor_space, self._obs_transform = network_layout(actor_observation_space(self.observation_space))
        self.obs_dim = int(np.prod(self.actor_space.shape))
        self.has_state = bool(description["has_state"])
        if self.has_state:
            state_space = description["state_space"]
            if state_space is None:
                example = np.asarray(description["example_state"], dtype=np.float32)
                state_space = spaces.Box(-np.inf, np.inf, shape=example.shape, dtype=np.float32)
            self.state_space, self._state_transform = network_layout(state_space)
        else:
            # the agents' observations stacked: images along the channel axis, vectors one after the other
            shape = self.actor_space.shape
            stacked_shape = (self.n_agents * shape[0], *shape[1:]) if len(shape) == 3 else (self.n_agents * self.obs_dim,)
            low = float(np.min(self.actor_space.low))
            high = float(np.max(self.actor_space.high))
            self.state_space = spaces.Box(low, high, shape=stacked_shape, dtype=self.actor_space.dtype)  # type: ignore[arg-type]
            self._state_transform = "none"
        self.state_dim = int(np.prod(self.state_space.shape))
        self.last_obs = np.zeros((n_envs, self.n_agents, *self.actor_space.shape), dtype=self.actor_space.dtype)
        self.last_masks: list[dict[str, np.ndarray | None]] = [{} for _ in range(n_envs)]
        self.alive: list[set[str]] = [set() for _ in range(n_envs)]
        self.present: list[set[str]] = [set() for _ in range(n_envs)]
        self._states: list[np.ndarray | None] = [None] * n_envs

    # ------------------------------------------------------------------ where the copies run
    @abstractmethod
    def _reset_envs(self, indices: Sequence[int], seeds: Sequence[int | None]) -> list[ResetResult]:
        """Reset the copies ``indices`` with ``seeds``; return each one's observations, infos, agents and state."""

    @abstractmethod
    def _step_envs(self, indices: Sequence[int], actions: Sequence[dict[str, Any]]) -> list[StepResult]:
        """Step the copies ``indices``; return each one's PettingZoo tuple, agents and state."""

    # ------------------------------------------------------------------ shared
    def actor_obs(self, observation: Any) -> np.ndarray:
        """
        :param observation: One agent's observation, as the env gives it
        :return: The actor's input, in the networks' layout
        """
        if isinstance(observation, dict):
            observation = observation["observation"]
        return apply_layout(observation, self._obs_transform, self.actor_space.dtype)  # type: ignore[arg-type]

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

    def reset_many(self, indices: Sequence[int], seeds: Sequence[int | None] | None = None) -> None:
        """
        Reset some envs (in parallel where the pool has workers) and record their agents and first observations.

        :param indices: Which envs
        :param seeds: Seed of each reset (default: None)
        """
        seeds = list(seeds) if seeds is not None else [None] * len(indices)
        for env_idx, (observations, infos, agents, state) in zip(indices, self._reset_envs(indices, seeds), strict=True):
            unknown = set(observations) - set(self.agent_index)
            if unknown:
                raise RuntimeError(f"reset() returned observations of agents {sorted(unknown)} not in possible_agents")
            self.last_obs[env_idx] = 0
            self.last_masks[env_idx] = {}
            self.alive[env_idx] = set(agents)
            self.present[env_idx] = set(agents)
            self._states[env_idx] = state
            self._store(env_idx, observations, infos)

    def seed(self, seed: int | None = None) -> list[int | None]:
        """
        Seeds for the next :meth:`reset` of all copies, as SB3's ``VecEnv.seed``: ``seed + i`` for copy i.

        :param seed: The seed (None: the next reset is not seeded)
        :return: The seeds
        """
        self._next_seeds = [None if seed is None else seed + env_idx for env_idx in range(self.n_envs)]
        return list(self._next_seeds)

    def reset(self, env_idx: int | None = None, seed: int | None = None) -> np.ndarray:
        """
        Reset one env (``env_idx``) or, as SB3's ``VecEnv.reset``, all of them (with the seeds of :meth:`seed`, once),
        and record their agents and first observations.

        :param env_idx: Which env (None: all)
        :param seed: Seed of the reset of one env
        :return: The latest observations of all copies (:attr:`last_obs`)
        """
        if env_idx is None:
            seeds = getattr(self, "_next_seeds", None) or [None] * self.n_envs
            self._next_seeds: list[int | None] = []
            self.reset_many(list(range(self.n_envs)), seeds)
        else:
            self.reset_many([env_idx], [seed])
        return self.last_obs

    def step_many(
        self, indices: Sequence[int], actions: Sequence[dict[str, Any]]
    ) -> list[tuple[dict, dict, dict, dict, dict]]:
        """
        Step some envs (in parallel where the pool has workers). Agents that were not alive after the previous
        reset / step may not appear: LazyMAPPO does not support agents that join mid-episode.

        :param indices: Which envs
        :param actions: For each, an action per alive agent
        :return: PettingZoo's ``(observations, rewards, terminations, truncations, infos)`` of each
        :raises RuntimeError: if an agent appears mid-episode
        """
        results = []
        for env_idx, result in zip(indices, self._step_envs(indices, actions), strict=True):
            observations, rewards, terminations, truncations, infos, agents, state = result
            newcomers = (set(observations) | set(rewards)) - self.alive[env_idx]
            if newcomers:
                raise RuntimeError(
                    f"agents {sorted(newcomers)} appeared mid-episode in env {env_idx}; LazyMAPPO supports agents that "
                    "leave (die) mid-episode but not agents that join: every agent must be present from reset()"
                )
            self.present[env_idx] = set(agents)
            self._states[env_idx] = state
            self._store(env_idx, observations, infos)
            results.append((observations, rewards, terminations, truncations, infos))
        return results

    def step(self, env_idx: int, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        """
        Step one env (see :meth:`step_many`).

        :param env_idx: Which env
        :param actions: An action per alive agent
        :return: PettingZoo's ``(observations, rewards, terminations, truncations, infos)``
        """
        return self.step_many([env_idx], [actions])[0]

    def mark_dead(self, env_idx: int, agent: str) -> None:
        """
        Forget an agent that is done: it no longer acts and its slot of the fallback global state is zero.

        :param env_idx: Which env
        :param agent: The agent
        """
        self.alive[env_idx].discard(agent)
        self.last_obs[env_idx, self.agent_index[agent]] = 0
        self.last_masks[env_idx].pop(agent, None)

    def global_state(self, env_idx: int) -> np.ndarray:
        """
        :param env_idx: Which env
        :return: ``env.state()`` (after the last reset / step) if the env has one, else all agents' latest
            observations stacked in ``possible_agents`` order (zeros for dead agents), in the networks' layout
        """
        if self.has_state:
            return apply_layout(self._states[env_idx], self._state_transform, self.state_space.dtype)  # type: ignore[arg-type]
        return self.last_obs[env_idx].reshape(self.state_space.shape).copy()

    @abstractmethod
    def close(self) -> None:
        """Close all envs."""


class ParallelEnvPool(BaseParallelEnvPool):
    """
    ``n_envs`` copies of a PettingZoo ParallelEnv, stepped one after the other in this process.

    :param env_fn: Returns a new ParallelEnv
    :param n_envs: Number of copies
    :param envs: The copies themselves, instead of ``env_fn`` (e.g. those of a SuperSuit vectorised env)
    """

    def __init__(self, env_fn: Callable[[], Any] | None, n_envs: int, envs: list[ParallelEnv] | None = None) -> None:
        check_int_at_least("n_envs", n_envs, 1)
        if envs is None:
            check_env_fn(env_fn)
            envs = [check_parallel_env(env_fn()) for _ in range(n_envs)]  # type: ignore[misc]
        else:
            envs = [check_parallel_env(env) for env in envs]
        self.envs: list[ParallelEnv] = envs
        for env in self.envs[1:]:
            if list(env.possible_agents) != list(self.envs[0].possible_agents):
                raise ValueError("env_fn returned envs with different possible_agents")
        description = _describe(self.envs[0])
        self._has_state = bool(description["has_state"])
        self._setup(description, len(self.envs))

    def _reset_envs(self, indices: Sequence[int], seeds: Sequence[int | None]) -> list[ResetResult]:
        results = []
        for env_idx, seed in zip(indices, seeds, strict=True):
            env = self.envs[env_idx]
            observations, infos = env.reset(seed=seed)
            results.append((observations, infos, list(env.agents), _state_or_none(env, self._has_state)))
        return results

    def _step_envs(self, indices: Sequence[int], actions: Sequence[dict[str, Any]]) -> list[StepResult]:
        results = []
        for env_idx, env_actions in zip(indices, actions, strict=True):
            env = self.envs[env_idx]
            step = env.step(env_actions)
            results.append((*step, list(env.agents), _state_or_none(env, self._has_state)))
        return results

    def close(self) -> None:
        """Close all envs."""
        for env in self.envs:
            env.close()


def _pool_worker(remote: Connection, parent_remote: Connection, env_fn_wrapper: CloudpickleWrapper, n_copies: int) -> None:
    # One worker process: n_copies envs, stepped on command (see SubprocParallelEnvPool)
    parent_remote.close()
    envs: list[ParallelEnv] = []
    has_state = False
    try:
        while True:
            command, data = remote.recv()
            if command == "close":
                for env in envs:
                    env.close()
                remote.close()
                break
            try:
                if command == "make":
                    envs = [check_parallel_env(env_fn_wrapper.var()) for _ in range(n_copies)]
                    description = _describe(envs[0])
                    has_state = bool(description["has_state"])
                    remote.send(("ok", description))
                elif command == "reset":
                    results: list[Any] = []
                    for local_idx, seed in data:
                        env = envs[local_idx]
                        observations, infos = env.reset(seed=seed)
                        results.append((observations, infos, list(env.agents), _state_or_none(env, has_state)))
                    remote.send(("ok", results))
                elif command == "step":
                    results = []
                    for local_idx, env_actions in data:
                        env = envs[local_idx]
                        step = env.step(env_actions)
                        results.append((*step, list(env.agents), _state_or_none(env, has_state)))
                    remote.send(("ok", results))
                else:
                    raise ValueError(f"unknown command {command!r} sent to a SubprocParallelEnvPool worker")
            except Exception as error:  # the error travels to the main process, which raises it
                remote.send(("error", error))
    except (KeyboardInterrupt, EOFError):
        pass


class SubprocParallelEnvPool(BaseParallelEnvPool):
    """
    ``n_envs`` copies of a PettingZoo ParallelEnv spread over ``num_workers`` worker processes (as SB3's
    ``SubprocVecEnv`` and SuperSuit's ``concat_vec_envs_v1(num_cpus=...)``): each worker holds a contiguous block of
    copies and steps its block one after the other; the workers run in parallel. ``env_fn`` is sent to the workers
    with cloudpickle, so it may be a lambda; its env classes must be importable there.

    :param env_fn: Returns a new ParallelEnv
    :param n_envs: Number of copies
    :param num_workers: Number of worker processes (at most ``n_envs``)
    :param start_method: ``multiprocessing`` start method (default: ``"forkserver"`` where available, else
        ``"spawn"``, as SB3's ``SubprocVecEnv``)
    """

    def __init__(self, env_fn: Callable[[], Any], n_envs: int, num_workers: int, start_method: str | None = None) -> None:
        check_int_at_least("n_envs", n_envs, 1)
        check_int_at_least("num_workers", num_workers, 1, "worker processes")
        check_env_fn(env_fn)
        if num_workers > n_envs:
            raise ValueError(
                f"num_workers must be at most n_envs={n_envs} (one env copy per worker at least), got {num_workers}"
            )
        if start_method is None:
            start_method = "forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn"
        context = mp.get_context(start_method)
        blocks = np.array_split(np.arange(n_envs), num_workers)
        # env_idx -> (worker, index in the worker)
        self._where = [(worker, local) for worker, block in enumerate(blocks) for local in range(len(block))]
        self.remotes, self.processes = [], []
        self._closed = False
        for block in blocks:
            remote, work_remote = context.Pipe()
            process = context.Process(
                target=_pool_worker, args=(work_remote, remote, CloudpickleWrapper(env_fn), len(block)), daemon=True
            )
            process.start()
            work_remote.close()
            self.remotes.append(remote)
            self.processes.append(process)
        for remote in self.remotes:
            remote.send(("make", None))
        descriptions = [self._receive(remote) for remote in self.remotes]
        for description in descriptions[1:]:
            if description["possible_agents"] != descriptions[0]["possible_agents"]:
                raise ValueError("env_fn returned envs with different possible_agents")
        self._setup(descriptions[0], n_envs)

    def _receive(self, remote: Connection) -> Any:
        status, payload = remote.recv()
        if status == "error":
            self.close()
            raise payload
        return payload

    def _by_worker(self, indices: Sequence[int], items: Sequence[Any]) -> dict[int, list[tuple[int, int, Any]]]:
        grouped: dict[int, list[tuple[int, int, Any]]] = {}
        for position, (env_idx, item) in enumerate(zip(indices, items, strict=True)):
            worker, local = self._where[env_idx]
            grouped.setdefault(worker, []).append((position, local, item))
        return grouped

    def _run(self, command: str, indices: Sequence[int], items: Sequence[Any]) -> list[Any]:
        grouped = self._by_worker(indices, items)
        for worker, entries in grouped.items():
            self.remotes[worker].send((command, [(local, item) for _, local, item in entries]))
        results: list[Any] = [None] * len(indices)
        for worker, entries in grouped.items():
            for (position, _, _), result in zip(entries, self._receive(self.remotes[worker]), strict=True):
                results[position] = result
        return results

    def _reset_envs(self, indices: Sequence[int], seeds: Sequence[int | None]) -> list[ResetResult]:
        return self._run("reset", indices, seeds)

    def _step_envs(self, indices: Sequence[int], actions: Sequence[dict[str, Any]]) -> list[StepResult]:
        return self._run("step", indices, actions)

    def close(self) -> None:
        """Close the envs and end the worker processes."""
        if self._closed:
            return
        self._closed = True
        for remote in self.remotes:
            with contextlib.suppress(BrokenPipeError, EOFError, OSError):
                remote.send(("close", None))
        for process in self.processes:
            process.join(timeout=5)
            if process.is_alive():
                process.terminate()

    def __del__(self) -> None:
        if not getattr(self, "_closed", True):
            self.close()


def make_env_pool(env_fn: Any, n_envs: int, num_workers: int = 0, start_method: str | None = None) -> BaseParallelEnvPool:
    """
    The pool for ``env_fn``: in this process (``num_workers=0``) or in ``num_workers`` worker processes. A SuperSuit
    vectorised env given as ``env_fn`` (``concat_vec_envs_v1`` of ``pettingzoo_env_to_vec_env_v1``, in-process) is
    taken apart into its ParallelEnv copies (see :mod:`sb3_lazyact.mappo.supersuit_compat`).

    :param env_fn: Returns a new ParallelEnv (or a SuperSuit vectorised env holding the copies)
    :param n_envs: Number of copies (for a SuperSuit vectorised env: its number of copies)
    :param num_workers: Worker processes; 0 steps the copies in this process
    :param start_method: See :class:`SubprocParallelEnvPool`
    :return: The pool
    """
    from sb3_lazyact.mappo.supersuit_compat import parallel_envs_of

    if is_supersuit_vec_env(env_fn):
        if num_workers:
            raise ValueError(
                f"num_workers={num_workers} cannot be combined with a SuperSuit vectorised env as env_fn (its copies live "
                f"in this process): {SUPERSUIT_VEC_ENV_ADVICE}"
            )
        envs = parallel_envs_of(env_fn)
        if n_envs != len(envs):
            raise ValueError(
                f"n_envs={n_envs} but the SuperSuit vectorised env given as env_fn holds {len(envs)} copies of the "
                f"ParallelEnv: pass n_envs={len(envs)}"
            )
        return ParallelEnvPool(None, n_envs, envs=envs)
    if num_workers:
        return SubprocParallelEnvPool(env_fn, n_envs, num_workers, start_method=start_method)
    return ParallelEnvPool(env_fn, n_envs)
