"""
Masked fine-tuning: train sb3-contrib's MaskablePPO on a masked maze, convert it with LazyPPO.from_ppo, fine-tune it
at target_skip_ratio=0.5 and deploy both on the same evaluation episodes with the action-queue runner (masks read
from the env at every primitive step; a queued move the mask rules out forces a new decision).

    python -m benchmarks.masked_finetune --seeds 0 1 2

The task (MaskedMaze, defined below): a 7 x 7 grid with walls, the goal in a corner, a random free start cell; moves
into a wall or off the grid are masked out, and the env raises if one reaches it. Reward -0.01 per step, +1 at the
goal (the episode ends there), truncation at 100 steps. Observation: the one-hot cell. Repeating a move is free in a
corridor and cut short by the mask at a wall, the case where masks and skipping meet.
"""

import argparse
import time
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from sb3_contrib import MaskablePPO
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecEnv

from benchmarks.common import write_results
from sb3_lazyact import LazyPPO, evaluate_lazy_policy, make_lazy_vec_env

# ---------------------------------------------------------------- settings
N_ENVS = 4
GAMMA = 0.99
MAX_SKIP = 4
TARGET_SKIP_RATIO = 0.5
PRETRAIN_TIMESTEPS = 60_000
FINETUNE_TIMESTEPS = 60_000
EVAL_EPISODES = 100
RANDOM_EPISODES = 100
PRETRAIN_KWARGS: dict[str, Any] = dict(n_steps=256, batch_size=64, n_epochs=10, gamma=GAMMA, ent_coef=0.01)
FINETUNE_KWARGS: dict[str, Any] = dict(
    n_epochs=10,
    learning_rate=1e-3,
    skip_lr_scale=5.0,
    alpha_lr=0.5,
    skip_ent_coef=0.05,
    ent_coef=0.01,
    trainable="all",
    initial_no_skip_prob=0.98,
)

MAZE = (
    ".......",
    ".#####.",
    ".#...#.",
    ".#.#.#.",
    "...#...",
    "####.#.",
    "......G",
)
MOVES = np.array([(-1, 0), (0, 1), (1, 0), (0, -1)])  # up, right, down, left


class MaskedMaze(gym.Env):
    """
    The maze above. ``action_masks()`` allows the moves that stay on free cells; an invalid move raises.
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self) -> None:
        super().__init__()
        self.grid = np.array([[cell == "#" for cell in row] for row in MAZE])
        self.size = self.grid.shape[0]
        self.goal = (self.size - 1, self.size - 1)
        self.free_cells = [(r, c) for r in range(self.size) for c in range(self.size) if not self.grid[r, c]]
        self.free_cells.remove(self.goal)
        self.observation_space = spaces.Box(0.0, 1.0, shape=(self.size * self.size,), dtype=np.float32)
        self.action_space = spaces.Discrete(4)
        self.position = (0, 0)
        self.t = 0

    def _obs(self) -> np.ndarray:
        obs = np.zeros(self.size * self.size, dtype=np.float32)
        obs[self.position[0] * self.size + self.position[1]] = 1.0
        return obs

    def _free(self, row: int, col: int) -> bool:
        return 0 <= row < self.size and 0 <= col < self.size and not self.grid[row, col]

    def action_masks(self) -> np.ndarray:
        """:return: The moves that stay on free cells"""
        row, col = self.position
        return np.array([self._free(row + dr, col + dc) for dr, dc in MOVES])

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.position = self.free_cells[int(self.np_random.integers(len(self.free_cells)))]
        self.t = 0
        return self._obs(), {}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        move = int(action)
        if not self.action_masks()[move]:
            raise ValueError(f"invalid move {move} at {self.position}: the action mask rules it out")
        self.position = (self.position[0] + int(MOVES[move][0]), self.position[1] + int(MOVES[move][1]))
        self.t += 1
        reached = self.position == self.goal
        return self._obs(), 1.0 if reached else -0.01, reached, self.t >= 100, {}


def eval_env(seed: int) -> VecEnv:
    """:return: The raw evaluation env, its resets seeded from ``1000 + seed`` (the same episodes for every model)"""
    return make_vec_env(MaskedMaze, n_envs=1, seed=1000 + seed)


def random_score(seed: int) -> float:
    """:return: Mean return of the uniformly random *valid* move over ``RANDOM_EPISODES`` episodes"""
    env = MaskedMaze()
    rng = np.random.default_rng(seed)
    returns = []
    for episode in range(RANDOM_EPISODES):
        env.reset(seed=1000 + seed + episode)
        total, done = 0.0, False
        while not done:
            _, reward, terminated, truncated, _ = env.step(int(rng.choice(np.flatnonzero(env.action_masks()))))
            total += reward
            done = terminated or truncated
        returns.append(total)
    return float(np.mean(returns))


def train_maskable_ppo(seed: int) -> MaskablePPO:
    """:return: MaskablePPO trained ``PRETRAIN_TIMESTEPS`` primitive steps on the maze (no skipping)"""
    env = make_vec_env(MaskedMaze, n_envs=N_ENVS, seed=seed)
    return MaskablePPO("MlpPolicy", env, seed=seed, **PRETRAIN_KWARGS).learn(PRETRAIN_TIMESTEPS)


def finetune_lazy_ppo(maskable: MaskablePPO, seed: int) -> LazyPPO:
    """:return: ``LazyPPO.from_ppo(maskable)`` fine-tuned ``FINETUNE_TIMESTEPS`` primitive steps at the target"""
    env = make_lazy_vec_env(MaskedMaze, n_envs=N_ENVS, max_skip=MAX_SKIP, gamma=GAMMA, seed=seed)
    model = LazyPPO.from_ppo(
        maskable, env=env, max_skip=MAX_SKIP, target_skip_ratio=TARGET_SKIP_RATIO, seed=seed, **FINETUNE_KWARGS
    )
    return model.learn(FINETUNE_TIMESTEPS)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    args = parser.parse_args()
    th.set_num_threads(1)
    rows = []
    for seed in args.seeds:
        start = time.perf_counter()
        maskable = train_maskable_ppo(seed)
        lazy = finetune_lazy_ppo(maskable, seed)
        maskable_result = evaluate_lazy_policy(maskable, eval_env(seed), n_eval_episodes=EVAL_EPISODES)
        lazy_result = evaluate_lazy_policy(lazy, eval_env(seed), n_eval_episodes=EVAL_EPISODES)
        rows.append(
            dict(
                seed=seed,
                random=random_score(seed),
                maskable=maskable_result,
                lazy=lazy_result,
                alpha=lazy.alpha,
                decisions=lazy.num_decisions,
                timesteps=lazy.num_timesteps,
                seconds=time.perf_counter() - start,
            )
        )
        print(
            f"seed {seed}: MaskablePPO {maskable_result['mean_reward']:.3f}, LazyPPO {lazy_result['mean_reward']:.3f} "
            f"at skip ratio {lazy_result['skip_ratio']:.3f} ({rows[-1]['seconds']:.0f} s)",
            flush=True,
        )

    lines = [
        "# Masked fine-tuning: MaskablePPO -> LazyPPO.from_ppo at target skip ratio 0.5",
        "",
        f"MaskedMaze (7 x 7, moves into walls masked; `benchmarks/masked_finetune.py`). MaskablePPO trained "
        f"{PRETRAIN_TIMESTEPS:,} primitive steps ({N_ENVS} envs, {PRETRAIN_KWARGS}), converted with `LazyPPO.from_ppo` "
        f"(max_skip={MAX_SKIP}) and fine-tuned {FINETUNE_TIMESTEPS:,} primitive steps at target_skip_ratio="
        f"{TARGET_SKIP_RATIO} ({FINETUNE_KWARGS}). Both deployed deterministically with `evaluate_lazy_policy` "
        f"(action-queue runner, masks read at every primitive step) on the same {EVAL_EPISODES} episodes per seed "
        "(resets seeded from 1000 + seed). Random: the uniformly random valid move, "
        f"{RANDOM_EPISODES} episodes. One torch thread. The env raises on an invalid move: every run below finished, "
        "so none reached it.",
        "",
        "| seed | random return | MaskablePPO return | LazyPPO return | LazyPPO skip ratio | LazyPPO inferences / "
        "steps | forced decisions | MaskablePPO inferences / steps | alpha | decisions / primitive steps (training) | "
        "wall s |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        maskable_result, lazy_result = row["maskable"], row["lazy"]
        lines.append(
            f"| {row['seed']} | {row['random']:.3f} | {maskable_result['mean_reward']:.3f} +- "
            f"{maskable_result['std_reward']:.3f} | {lazy_result['mean_reward']:.3f} +- {lazy_result['std_reward']:.3f} | "
            f"{lazy_result['skip_ratio']:.3f} | {lazy_result['inferences']} / {lazy_result['steps']} | "
            f"{lazy_result['forced_decisions']} | {maskable_result['inferences']} / {maskable_result['steps']} | "
            f"{row['alpha']:.2f} | {row['decisions']} / {row['timesteps']} | {row['seconds']:.0f} |"
        )
    mean = {key: float(np.mean([r[key]["mean_reward"] for r in rows])) for key in ("maskable", "lazy")}
    lines += [
        "",
        f"- mean over seeds: random {np.mean([r['random'] for r in rows]):.3f}, MaskablePPO {mean['maskable']:.3f}, "
        f"LazyPPO {mean['lazy']:.3f} at a deployed skip ratio of "
        f"{np.mean([r['lazy']['skip_ratio'] for r in rows]):.3f} (MaskablePPO: 0)",
        "- forced decisions: decisions the runner made because the env's mask ruled out the queued move; they are "
        "counted in the inferences (the skip ratio is 1 - inferences / steps)",
    ]
    write_results("masked_finetune", "\n".join(lines), {"rows": rows, "settings": _settings()})


def _settings() -> dict[str, Any]:
    return dict(
        n_envs=N_ENVS,
        gamma=GAMMA,
        max_skip=MAX_SKIP,
        target_skip_ratio=TARGET_SKIP_RATIO,
        pretrain_timesteps=PRETRAIN_TIMESTEPS,
        finetune_timesteps=FINETUNE_TIMESTEPS,
        eval_episodes=EVAL_EPISODES,
        pretrain_kwargs=PRETRAIN_KWARGS,
        finetune_kwargs={key: repr(value) for key, value in FINETUNE_KWARGS.items()},
    )


if __name__ == "__main__":
    main()
