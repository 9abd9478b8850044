"""
PPO baselines that have learned, shipped as checkpoints so that benchmarks and slow tests fine-tune from a strong
policy without retraining it.

Each task's PPO is trained with rl-zoo's tuned hyperparameters (``rl_zoo3/hyperparams/ppo.yml``, read from the
installed rl-zoo3; ``lin_<x>`` schedules are linear from x to 0 as rl-zoo does), for the budget given here, then
evaluated deterministically on ``EVAL_EPISODES`` seeded episodes. The checkpoint (``<task>_ppo_seed<s>.zip``, plus the
``VecNormalize`` statistics ``<task>_ppo_seed<s>_vecnormalize.pkl`` where rl-zoo normalises) and a JSON record of its
score, budget, command and package versions go to ``benchmarks/checkpoints/``.

rl-zoo has no MinAtar entry: MinAtar Breakout's PPO uses the benchmark suite's settings (``NOT_IN_ZOO``: the
PPO-on-MinAtar settings of the Atari recipe, 8 envs, 128-step rollouts, the MinAtar CNN), and its env is built with
a 10,000-step time limit (``benchmarks.common.env_source``). rl-zoo's settings are used as they are, gSDE included
(``use_sde``, ``sde_sample_freq``: Pendulum-v1), which ``LazyPPO.from_ppo`` carries over.

    python -m benchmarks.baselines --tasks CartPole-v1 Acrobot-v1 LunarLander-v3 MinAtar/Breakout-v1 --seed 0

Load one with :func:`load_baseline`.
"""

import argparse
import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import rl_zoo3
import torch as th
import yaml
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import VecEnv, VecNormalize
from torch import nn

from benchmarks.common import command_line, env_source, minatar_cnn_policy_kwargs, versions

CHECKPOINT_DIR = Path(__file__).resolve().parent / "checkpoints"
EVAL_EPISODES = 20
# Primitive-step budgets: rl-zoo's for CartPole; Acrobot and LunarLander reach rl-zoo-level scores well before
# rl-zoo's 1M steps
# MinAtar Breakout: the benchmark suite's paper-profile pre-training budget (3M steps, about 15 minutes on one core)
# Pendulum-v1 and MountainCarContinuous-v0 (held-out continuous-action checks with gSDE, not issue 13's tasks): rl-zoo's
# budgets
BUDGETS = {
    "CartPole-v1": 100_000,
    "Acrobot-v1": 300_000,
    "LunarLander-v3": 1_000_000,
    "MinAtar/Breakout-v1": 3_000_000,
    "Pendulum-v1": 100_000,
    "MountainCarContinuous-v0": 20_000,
}
# rl-zoo settings the baselines leave out (none: gSDE is carried over by from_ppo)
WITHOUT_ZOO_KEYS: tuple[str, ...] = ()
# PPO settings of tasks rl-zoo has no entry for, in rl-zoo's format (benchmarks.suite.TASKS takes them from here)
NOT_IN_ZOO: dict[str, dict[str, Any]] = {
    "MinAtar/Breakout-v1": dict(
        n_envs=8,
        policy="MlpPolicy",
        n_steps=128,
        batch_size=256,
        n_epochs=4,
        learning_rate=5e-4,
        gae_lambda=0.95,
        gamma=0.99,
        ent_coef=0.01,
        clip_range=0.2,
        policy_kwargs=minatar_cnn_policy_kwargs(),
    )
}
# Random-policy scores (uniform actions, the same seeded episodes), for normalised scores
RANDOM_EPISODES = 100


def zoo_hyperparameters(task: str) -> dict[str, Any]:
    """
    :param task: Gymnasium env id
    :return: rl-zoo's PPO hyperparameters for it, as stored in the installed rl-zoo3, less ``WITHOUT_ZOO_KEYS``
        (``NOT_IN_ZOO``'s where rl-zoo has none)
    """
    if task in NOT_IN_ZOO:
        return dict(NOT_IN_ZOO[task])
    path = Path(rl_zoo3.__file__).resolve().parent / "hyperparams" / "ppo.yml"
    with open(path) as file:
        entry = dict(yaml.safe_load(file)[task])
    return {key: value for key, value in entry.items() if key not in WITHOUT_ZOO_KEYS}


def _linear(start: float) -> Any:
    def schedule(progress_remaining: float) -> float:
        return progress_remaining * start

    return schedule


def ppo_arguments(hyperparameters: dict[str, Any]) -> dict[str, Any]:
    """
    :param hyperparameters: rl-zoo's entry of a task
    :return: The keyword arguments of SB3's ``PPO`` (schedules resolved; env settings removed)
    """
    arguments = {
        key: value for key, value in hyperparameters.items() if key not in ("n_envs", "n_timesteps", "policy", "normalize")
    }
    for key in ("learning_rate", "clip_range"):
        value = arguments.get(key)
        if isinstance(value, str) and value.startswith("lin_"):
            arguments[key] = _linear(float(value[len("lin_") :]))
    if isinstance(arguments.get("policy_kwargs"), str):
        # rl-zoo writes policy_kwargs as a Python expression ("dict(log_std_init=-2, ortho_init=False)") and evaluates it
        arguments["policy_kwargs"] = eval(arguments["policy_kwargs"], {"__builtins__": {}}, {"dict": dict, "nn": nn})
    return arguments


def paths(task: str, seed: int) -> tuple[Path, Path, Path]:
    """
    :return: The checkpoint zip, the VecNormalize pickle and the JSON record of a task and seed
    """
    stem = f"{task.replace('/', '_')}_ppo_seed{seed}"
    return CHECKPOINT_DIR / f"{stem}.zip", CHECKPOINT_DIR / f"{stem}_vecnormalize.pkl", CHECKPOINT_DIR / f"{stem}.json"


def train_env(task: str, seed: int, hyperparameters: dict[str, Any]) -> VecEnv:
    env = make_vec_env(env_source(task), n_envs=int(hyperparameters.get("n_envs", 1)), seed=seed)
    if hyperparameters.get("normalize"):
        env = VecNormalize(env, gamma=float(hyperparameters.get("gamma", 0.99)))
    return env


def random_score(task: str, seed: int, episodes: int = RANDOM_EPISODES) -> float:
    """
    :return: Mean return of uniform random actions on ``episodes`` seeded episodes
    """
    import gymnasium as gym

    source = env_source(task)
    env = gym.make(source) if isinstance(source, str) else source()
    env.action_space.seed(seed)
    returns = []
    for episode in range(episodes):
        env.reset(seed=10_000 + seed * 1_000 + episode)
        done, total = False, 0.0
        while not done:
            _, reward, terminated, truncated, _ = env.step(env.action_space.sample())
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    env.close()
    return float(np.mean(returns))


def load_baseline(task: str, seed: int = 0, env: VecEnv | None = None) -> tuple[PPO, dict[str, Any]]:
    """
    Load a shipped PPO baseline; its ``VecNormalize`` statistics (frozen, rewards unnormalised) wrap ``env`` if the
    task normalises observations.

    :param task: Gymnasium env id
    :param seed: Seed the checkpoint was trained with
    :param env: Env to attach (a plain VecEnv of the task); None: one env of the task
    :return: The PPO and its JSON record (score, budget, command)
    """
    zip_path, normalizer_path, record_path = paths(task, seed)
    if not zip_path.exists():
        raise FileNotFoundError(
            f"no shipped baseline for {task} seed {seed}: run python -m benchmarks.baselines --tasks {task} --seed {seed}"
        )
    record = json.loads(record_path.read_text())
    if env is None:
        env = make_vec_env(env_source(task), n_envs=1, seed=seed)
    if normalizer_path.exists():
        env = VecNormalize.load(str(normalizer_path), env)
        env.training = False
        env.norm_reward = False
    return PPO.load(str(zip_path), env=env, device="cpu"), record


def train_baseline(task: str, seed: int) -> dict[str, Any]:
    """Train, evaluate and save one task's PPO; returns its record."""
    hyperparameters = zoo_hyperparameters(task)
    budget = BUDGETS[task]
    env = train_env(task, seed, hyperparameters)
    model = PPO(hyperparameters.get("policy", "MlpPolicy"), env, seed=seed, device="cpu", **ppo_arguments(hyperparameters))
    start = time.perf_counter()
    model.learn(budget)
    seconds = time.perf_counter() - start
    zip_path, normalizer_path, record_path = paths(task, seed)
    CHECKPOINT_DIR.mkdir(parents=True, exist_ok=True)
    model.save(str(zip_path))
    if isinstance(env, VecNormalize):
        env.save(str(normalizer_path))
    eval_env = make_vec_env(env_source(task), n_envs=1, seed=10_000 + seed * 1_000)
    if isinstance(env, VecNormalize):
        eval_env = VecNormalize.load(str(normalizer_path), eval_env)
        eval_env.training = False
        eval_env.norm_reward = False
    returns, _ = evaluate_policy(
        model, eval_env, n_eval_episodes=EVAL_EPISODES, deterministic=True, return_episode_rewards=True
    )
    record = {
        "task": task,
        "seed": seed,
        "budget": budget,
        "score_mean": float(np.mean(returns)),
        "score_std": float(np.std(returns)),
        "eval_episodes": EVAL_EPISODES,
        "random_score": random_score(task, seed),
        "hyperparameters": {key: str(value) for key, value in hyperparameters.items()},
        "train_seconds": seconds,
        "command": command_line(),
        "versions": versions(),
    }
    record_path.write_text(json.dumps(record, indent=2) + "\n")
    return record


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=list(BUDGETS))
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    th.set_num_threads(1)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    for task in args.tasks:
        record = train_baseline(task, args.seed)
        print(
            f"{task} seed {args.seed}: {record['score_mean']:.1f} +- {record['score_std']:.1f} after {record['budget']} steps "
            f"(random {record['random_score']:.1f}, {record['train_seconds']:.0f} s)",
            flush=True,
        )


if __name__ == "__main__":
    main()
