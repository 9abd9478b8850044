"""Small deterministic environments for the tests."""

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces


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
