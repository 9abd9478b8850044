"""Small deterministic environments for the tests."""

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv


class CountingEnv(gym.Env):
    """
    Observation: the number of steps taken so far (as a 1-d float). Reward at step t (1-based): t.
    Terminates after ``terminate_at`` steps if set; the action is recorded in ``actions``.

    :param action_space: Any action space
    :param terminate_at: Step at which the episode terminates (None: never)
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, action_space: spaces.Space | None = None, terminate_at: int | None = None) -> None:
        super().__init__()
        self.action_space = action_space if action_space is not None else spaces.Discrete(2)
        self.observation_space = spaces.Box(low=0.0, high=1000.0, shape=(1,), dtype=np.float32)
        self.terminate_at = terminate_at
        self.t = 0
        self.actions: list[Any] = []

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.t = 0
        self.actions = []
        return np.array([0.0], dtype=np.float32), {}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        self.t += 1
        self.actions.append(action)
        terminated = self.terminate_at is not None and self.t >= self.terminate_at
        return np.array([float(self.t)], dtype=np.float32), float(self.t), terminated, False, {"t": self.t}


class TargetEnv(gym.Env):
    """
    A 1-d observation in [-1, 1]; reward 1 when the discrete action matches the sign of the observation,
    else 0. Episodes last 50 steps (truncation). Learnable in a few thousand steps.
    """

    def __init__(self) -> None:
        super().__init__()
        self.action_space = spaces.Discrete(2)
        self.observation_space = spaces.Box(low=-1.0, high=1.0, shape=(1,), dtype=np.float32)
        self._obs = np.zeros(1, dtype=np.float32)
        self.t = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.t = 0
        self._obs = self.np_random.uniform(-1, 1, size=1).astype(np.float32)
        return self._obs.copy(), {}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        reward = float(int(action) == int(self._obs[0] > 0))
        self.t += 1
        self._obs = self.np_random.uniform(-1, 1, size=1).astype(np.float32)
        return self._obs.copy(), reward, False, self.t >= 50, {}


class ImageEnv(gym.Env):
    """36 x 36 x 1 uint8 images (channel-last, NatureCNN's smallest input), 3 actions, 20-step episodes."""

    def __init__(self) -> None:
        super().__init__()
        self.observation_space = spaces.Box(0, 255, shape=(36, 36, 1), dtype=np.uint8)
        self.action_space = spaces.Discrete(3)
        self.t = 0

    def _obs(self) -> np.ndarray:
        return self.np_random.integers(0, 256, size=(36, 36, 1), dtype=np.uint8)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.t = 0
        return self._obs(), {}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        self.t += 1
        return self._obs(), float(action == 1), False, self.t >= 20, {}


def _check_mask_allows(env: gym.Env, action: Any) -> None:
    mask = np.asarray(env.action_masks(), dtype=bool)
    space = env.action_space
    if isinstance(space, spaces.Discrete):
        allowed = bool(mask[int(action) - int(space.start)])
    elif isinstance(space, spaces.MultiBinary):
        allowed = bool(mask[2 * np.arange(space.n) + np.asarray(action, dtype=np.int64)].all())
    else:
        offsets = np.concatenate([[0], np.cumsum(space.nvec)[:-1]])
        allowed = bool(mask[offsets + np.asarray(action, dtype=np.int64)].all())
    if not allowed:
        raise InvalidActionReachedEnv(f"invalid action {action!r} reached the env (mask {mask.astype(int).tolist()})")


class InvalidActionReachedEnv(AssertionError):
    """Raised by the test envs when an action their mask rules out reaches them."""


class RaiseOnInvalidAction(gym.Wrapper):
    """
    Raises :class:`InvalidActionReachedEnv` when an action the env's ``action_masks()`` rules out reaches it (for
    sb3-contrib's InvalidActionEnv*, which accept any action); counts the primitive steps in ``steps``.
    """

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.steps = 0

    def action_masks(self) -> np.ndarray:
        return np.asarray(self.env.unwrapped.action_masks(), dtype=bool)

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict]:
        _check_mask_allows(self, action)
        self.steps += 1
        return self.env.step(action)


class RotatingMaskEnv(gym.Env):
    """
    Discrete(3) actions; at primitive step t (0-based) action ``(t // 2) % 3`` is ruled out by ``action_masks()``,
    so a repeated action becomes invalid within six steps. Observation: ``t % 6`` one-hot. Reward 1 per step;
    truncation after ``length`` steps. Raises :class:`InvalidActionReachedEnv` on an invalid action.

    :param length: Episode length in primitive steps
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, length: int = 30) -> None:
        super().__init__()
        self.action_space = spaces.Discrete(3)
        self.observation_space = spaces.Box(0.0, 1.0, shape=(6,), dtype=np.float32)
        self.length = length
        self.t = 0
        self.actions: list[int] = []

    def _obs(self) -> np.ndarray:
        return np.eye(6, dtype=np.float32)[self.t % 6]

    def action_masks(self) -> np.ndarray:
        mask = np.ones(3, dtype=bool)
        mask[(self.t // 2) % 3] = False
        return mask

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.t = 0
        self.actions = []
        return self._obs(), {}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        _check_mask_allows(self, action)
        self.actions.append(int(action))
        self.t += 1
        return self._obs(), 1.0, False, self.t >= self.length, {}


class ImageParallelEnv(ParallelEnv):
    """
    A small image ParallelEnv: ``n_agents`` agents each see a ``size x size x channels`` uint8 image (channel-last,
    as PettingZoo's image envs give them) whose bright square sits in one of ``n_actions`` columns; an agent earns 1
    for the action naming that column. The column moves every 4 steps; every agent is truncated at
    ``max_cycles``.

    :param n_agents: Number of agents
    :param size: Image height and width
    :param channels: Colour channels (3: RGB)
    :param n_actions: Columns, and actions
    :param max_cycles: Episode length (truncation)
    """

    metadata: dict[str, Any] = {"name": "image_parallel_v0", "render_modes": []}

    def __init__(self, n_agents: int = 3, size: int = 40, channels: int = 3, n_actions: int = 3, max_cycles: int = 12) -> None:
        self.possible_agents = [f"agent_{i}" for i in range(n_agents)]
        self.agents: list[str] = []
        self.size, self.channels, self.n_actions, self.max_cycles = size, channels, n_actions, max_cycles
        self.t = 0

    def observation_space(self, agent: str) -> spaces.Space:
        return spaces.Box(0, 255, shape=(self.size, self.size, self.channels), dtype=np.uint8)

    def action_space(self, agent: str) -> spaces.Space:
        return spaces.Discrete(self.n_actions)

    def target(self) -> int:
        return (self.t // 4) % self.n_actions

    def _image(self, agent_idx: int) -> np.ndarray:
        image = np.full((self.size, self.size, self.channels), 20 * agent_idx, dtype=np.uint8)
        width = self.size // self.n_actions
        image[: self.size // 2, self.target() * width : (self.target() + 1) * width] = 250
        return image

    def _obs(self) -> dict[str, np.ndarray]:
        return {agent: self._image(i) for i, agent in enumerate(self.possible_agents) if agent in self.agents}

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        self.agents = list(self.possible_agents)
        self.t = 0
        return self._obs(), {agent: {} for agent in self.agents}

    def step(self, actions: dict) -> tuple[dict, dict, dict, dict, dict]:
        target = self.target()
        rewards = {agent: float(int(actions[agent]) == target) for agent in self.agents}
        self.t += 1
        terminations = dict.fromkeys(self.agents, False)
        truncations = dict.fromkeys(self.agents, self.t >= self.max_cycles)
        observations = self._obs()
        infos = {agent: {} for agent in self.agents}
        if self.t >= self.max_cycles:
            self.agents = []
        return observations, rewards, terminations, truncations, infos


class HeterogeneousParallelEnv(ParallelEnv):
    """
    Two agents with different spaces (for SuperSuit's padding wrappers): ``agent_0`` sees 3 floats and has 2
    actions, ``agent_1`` sees 5 floats and has 4 actions. Reward 1 for action 0; truncation after ``max_cycles``.
    """

    metadata: dict[str, Any] = {"name": "heterogeneous_v0", "render_modes": []}

    def __init__(self, max_cycles: int = 8) -> None:
        self.possible_agents = ["agent_0", "agent_1"]
        self.agents: list[str] = []
        self.max_cycles = max_cycles
        self.t = 0

    def observation_space(self, agent: str) -> spaces.Space:
        size = 3 if agent == "agent_0" else 5
        return spaces.Box(-1.0, 1.0, shape=(size,), dtype=np.float32)

    def action_space(self, agent: str) -> spaces.Space:
        return spaces.Discrete(2 if agent == "agent_0" else 4)

    def _obs(self) -> dict[str, np.ndarray]:
        return {agent: np.full(self.observation_space(agent).shape, 0.1 * self.t, dtype=np.float32) for agent in self.agents}

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        self.agents = list(self.possible_agents)
        self.t = 0
        return self._obs(), {agent: {} for agent in self.agents}

    def step(self, actions: dict) -> tuple[dict, dict, dict, dict, dict]:
        for agent, action in actions.items():
            if not self.action_space(agent).contains(int(action)):
                raise ValueError(f"{agent} got action {action}, outside {self.action_space(agent)}")
        rewards = {agent: float(int(actions[agent]) == 0) for agent in self.agents}
        self.t += 1
        done = self.t >= self.max_cycles
        terminations = dict.fromkeys(self.agents, False)
        truncations = dict.fromkeys(self.agents, done)
        observations = self._obs()
        infos = {agent: {} for agent in self.agents}
        if done:
            self.agents = []
        return observations, rewards, terminations, truncations, infos
