"""The CartPole recipe: pre-train PPO without skipping, convert it with ``from_ppo``, fine-tune under a skip target."""

import time
from typing import Any

import gymnasium as gym
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.utils import LinearSchedule

from sb3_lazyact.common.env_util import make_lazy_vec_env
from sb3_lazyact.common.evaluation import evaluate_lazy_policy
from sb3_lazyact.ppo import LazyPPO

ENV_ID = "CartPole-v1"
N_ENVS = 8
GAMMA = 0.98

# rl-zoo's tuned PPO hyperparameters for CartPole-v1 (unconstrained pre-training, k = 0 throughout)
PRETRAIN_KWARGS: dict[str, Any] = dict(
    n_steps=32,
    batch_size=256,
    gae_lambda=0.8,
    gamma=GAMMA,
    n_epochs=20,
    ent_coef=0.0,
    learning_rate=lambda progress: 1e-3 * progress,
    clip_range=lambda progress: 0.2 * progress,
)

# Constrained fine-tuning: PPO settings only (what rl-zoo sets per task for PPO). Every skip-head and multiplier knob
# is LazyPPO's default, so this is what a user writes for CartPole (benchmarks/results/cartpole_finetune.md: 10 seeds
# per target). Against ``from_ppo``'s inherited settings (the PPO's 32-step rollouts in 256-sample mini-batches and
# its learning rate), fine-tuning updates on shorter rollouts of decisions in smaller mini-batches, with a learning
# rate decayed linearly to 0 that settles the deployed policy, and a small action entropy bonus.
FINETUNE_KWARGS: dict[str, Any] = dict(
    n_steps=64,
    batch_size=128,
    learning_rate=LinearSchedule(2e-3, 0.0, 1.0),
    ent_coef=0.01,
)


def pretrain_ppo(total_timesteps: int = 100_000, seed: int = 0, verbose: int = 0) -> PPO:
    """
    Unconstrained pre-training: plain SB3 PPO on CartPole-v1.

    :param total_timesteps: Primitive steps
    :param seed: Seed
    :param verbose: Verbosity
    :return: The trained PPO
    """
    env = make_vec_env(ENV_ID, n_envs=N_ENVS, seed=seed)
    return PPO("MlpPolicy", env, seed=seed, verbose=verbose, **PRETRAIN_KWARGS).learn(total_timesteps)


def finetune_lazy(
    ppo: PPO,
    target_skip_ratio: float,
    total_timesteps: int = 100_000,
    max_skip: int = 9,
    seed: int = 0,
    verbose: int = 0,
    **overrides: Any,
) -> LazyPPO:
    """
    Convert a PPO with :meth:`LazyPPO.from_ppo` and fine-tune it under the skip-ratio constraint.

    :param ppo: Pre-trained PPO
    :param target_skip_ratio: eps
    :param total_timesteps: Primitive steps of fine-tuning
    :param max_skip: K
    :param seed: Seed
    :param verbose: Verbosity
    :param overrides: Replace entries of ``FINETUNE_KWARGS``
    :return: The fine-tuned LazyPPO
    """
    env = make_lazy_vec_env(ENV_ID, n_envs=N_ENVS, max_skip=max_skip, gamma=ppo.gamma, seed=seed)
    kwargs = {**FINETUNE_KWARGS, **overrides}
    model = LazyPPO.from_ppo(
        ppo, env=env, max_skip=max_skip, target_skip_ratio=target_skip_ratio, seed=seed, verbose=verbose, **kwargs
    )
    return model.learn(total_timesteps)


def run_demo(
    target_skip_ratio: float = 0.8,
    seed: int = 0,
    pretrain_timesteps: int = 100_000,
    finetune_timesteps: int = 100_000,
    n_eval_episodes: int = 20,
) -> dict[str, Any]:
    """
    Pre-train, convert, fine-tune and evaluate both policies deterministically on the raw env.

    :return: The evaluation of both models and the training times
    """
    start = time.perf_counter()
    ppo = pretrain_ppo(pretrain_timesteps, seed=seed)
    pretrain_seconds = time.perf_counter() - start
    start = time.perf_counter()
    lazy = finetune_lazy(ppo, target_skip_ratio, finetune_timesteps, seed=seed)
    finetune_seconds = time.perf_counter() - start
    ppo_eval = evaluate_lazy_policy(ppo, gym.make(ENV_ID), n_eval_episodes=n_eval_episodes)
    lazy_eval = evaluate_lazy_policy(lazy, gym.make(ENV_ID), n_eval_episodes=n_eval_episodes)
    return dict(
        ppo=ppo_eval,
        lazy=lazy_eval,
        pretrain_seconds=pretrain_seconds,
        finetune_seconds=finetune_seconds,
        alpha=lazy.alpha,
        target_skip_ratio=target_skip_ratio,
    )


def format_demo(result: dict[str, Any]) -> str:
    """:return: A short report of :func:`run_demo`'s result"""
    ppo, lazy = result["ppo"], result["lazy"]
    saved = 1.0 - lazy["inferences"] / max(1, lazy["steps"])
    lines = [
        f"CartPole-v1, deterministic evaluation over {lazy['episodes']} episodes "
        f"(target skip ratio {result['target_skip_ratio']})",
        f"  PPO      return {ppo['mean_reward']:7.1f} +- {ppo['std_reward']:5.1f}   skip ratio {ppo['skip_ratio']:.3f}   "
        f"inferences {ppo['inferences']} / {ppo['steps']} steps",
        f"  LazyPPO  return {lazy['mean_reward']:7.1f} +- {lazy['std_reward']:5.1f}   skip ratio {lazy['skip_ratio']:.3f}   "
        f"inferences {lazy['inferences']} / {lazy['steps']} steps",
        f"  inferences saved: {100 * saved:.1f} % of the states (alpha = {result['alpha']:.3f}; "
        f"pre-training {result['pretrain_seconds']:.0f} s, fine-tuning {result['finetune_seconds']:.0f} s)",
    ]
    return "\n".join(lines)
