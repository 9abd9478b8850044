"""
CartPole-v1: plain SB3 DQN against TempoDQN (the TempoRL baseline), both with rl-zoo's tuned DQN hyperparameters
and the same budget of primitive steps, evaluated deterministically on the same seeded raw env (20 episodes).
TempoDQN is deployed with the action-queue runner (``evaluate_lazy_policy``), which counts its inferences; DQN
infers at every step.

    python -m benchmarks.tempo_cartpole --seeds 0 1 2
"""

import argparse
import time
from typing import Any

import numpy as np
import torch as th
from stable_baselines3 import DQN
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from torch.utils.flop_counter import FlopCounterMode

from benchmarks.common import write_results
from sb3_lazyact.baselines import TempoDQN
from sb3_lazyact.common.evaluation import evaluate_lazy_policy
from sb3_lazyact.common.wrappers import composite_action_space

ENV_ID = "CartPole-v1"
# rl-zoo's tuned DQN hyperparameters for CartPole-v1 (n_timesteps 5e4), used for both algorithms
ZOO_CARTPOLE_DQN = dict(
    learning_rate=2.3e-3,
    batch_size=64,
    buffer_size=100_000,
    learning_starts=1000,
    gamma=0.99,
    target_update_interval=10,
    train_freq=256,
    gradient_steps=128,
    exploration_fraction=0.16,
    exploration_final_eps=0.04,
    policy_kwargs=dict(net_arch=[256, 256]),
)


def dqn_flops_per_inference(dqn: DQN) -> int:
    """:return: FLOPs of one greedy DQN forward pass (batch of one), counted as ``count_inference_flops`` does"""
    obs_tensor, _ = dqn.policy.obs_to_tensor(dqn.observation_space.sample())
    counter = FlopCounterMode(display=False)
    with th.no_grad(), counter:
        dqn.policy._predict(obs_tensor, deterministic=True)
    return int(counter.get_total_flops())


def run_seed(seed: int, timesteps: int, episodes: int, skip_dim: int) -> dict[str, Any]:
    """
    Train DQN and TempoDQN with one seed and evaluate both.

    :param seed: Seed of both trainings (the evaluation env is seeded with ``1000 + seed``)
    :param timesteps: Primitive-step budget of each training
    :param episodes: Evaluation episodes
    :param skip_dim: TempoDQN's J
    :return: The numbers of both
    """
    start = time.perf_counter()
    dqn = DQN("MlpPolicy", ENV_ID, seed=seed, **ZOO_CARTPOLE_DQN).learn(timesteps)
    dqn_seconds = time.perf_counter() - start
    dqn_rewards, dqn_lengths = evaluate_policy(
        dqn, make_vec_env(ENV_ID, n_envs=1, seed=1000 + seed), n_eval_episodes=episodes, return_episode_rewards=True
    )

    start = time.perf_counter()
    tempo = TempoDQN("MlpPolicy", ENV_ID, skip_dim=skip_dim, seed=seed, **ZOO_CARTPOLE_DQN).learn(timesteps)
    tempo_seconds = time.perf_counter() - start
    assert tempo.policy.action_space == composite_action_space(tempo.action_space, skip_dim - 1)
    tempo_eval = evaluate_lazy_policy(tempo, make_vec_env(ENV_ID, n_envs=1, seed=1000 + seed), n_eval_episodes=episodes)
    return dict(
        seed=seed,
        dqn_return=float(np.mean(dqn_rewards)),
        dqn_return_std=float(np.std(dqn_rewards)),
        dqn_eval_steps=int(np.sum(dqn_lengths)),
        dqn_flops_per_inference=dqn_flops_per_inference(dqn),
        dqn_train_steps=dqn.num_timesteps,
        dqn_train_seconds=dqn_seconds,
        tempo_return=tempo_eval["mean_reward"],
        tempo_return_std=tempo_eval["std_reward"],
        tempo_eval_skip_ratio=tempo_eval["skip_ratio"],
        tempo_eval_inferences=tempo_eval["inferences"],
        tempo_eval_steps=tempo_eval["steps"],
        tempo_flops_per_inference=tempo_eval["flops_per_inference"],
        tempo_train_decisions=tempo.num_decisions,
        tempo_train_steps=tempo.num_timesteps,
        tempo_train_skip_ratio=1.0 - tempo.num_decisions / tempo.num_timesteps,
        tempo_train_seconds=tempo_seconds,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--timesteps", type=int, default=50_000)
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--skip-dim", type=int, default=10)
    args = parser.parse_args()
    th.set_num_threads(1)

    runs = []
    for seed in args.seeds:
        run = run_seed(seed, args.timesteps, args.episodes, args.skip_dim)
        runs.append(run)
        print({k: round(v, 3) if isinstance(v, float) else v for k, v in run.items()}, flush=True)

    lines = [
        "# CartPole-v1: SB3 DQN against TempoDQN (TempoRL) at the same primitive-step budget",
        "",
        f"Both trained {args.timesteps} primitive steps with rl-zoo's tuned DQN hyperparameters for CartPole-v1; "
        f"TempoDQN with skip_dim J = {args.skip_dim} (the action is repeated 1 to {args.skip_dim} times). "
        f"Deterministic evaluation, {args.episodes} episodes on the same seeded env (seed 1000 + training seed); "
        "TempoDQN through the action-queue runner (one inference per decision), DQN infers at every step. "
        "torch 1 thread, 2 shared CPU cores (timings are indicative only).",
        "",
        "| seed | DQN return | TempoDQN return | TempoDQN eval skip ratio | TempoDQN eval inferences / steps "
        "| eval FLOPs DQN / TempoDQN | TempoDQN train decisions / steps (skip ratio) | train s DQN / TempoDQN |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in runs:
        lines.append(
            f"| {r['seed']} | {r['dqn_return']:.1f} +- {r['dqn_return_std']:.1f} "
            f"| {r['tempo_return']:.1f} +- {r['tempo_return_std']:.1f} | {r['tempo_eval_skip_ratio']:.3f} "
            f"| {r['tempo_eval_inferences']} / {r['tempo_eval_steps']} "
            f"| {r['dqn_flops_per_inference'] * r['dqn_eval_steps']:.3g} / "
            f"{r['tempo_flops_per_inference'] * r['tempo_eval_inferences']:.3g} "
            f"| {r['tempo_train_decisions']} / {r['tempo_train_steps']} ({r['tempo_train_skip_ratio']:.3f}) "
            f"| {r['dqn_train_seconds']:.0f} / {r['tempo_train_seconds']:.0f} |"
        )
    lines += [
        "",
        f"- mean over seeds: DQN return {np.mean([r['dqn_return'] for r in runs]):.1f}, TempoDQN return "
        f"{np.mean([r['tempo_return'] for r in runs]):.1f}, TempoDQN deployed skip ratio "
        f"{np.mean([r['tempo_eval_skip_ratio'] for r in runs]):.3f}, training skip ratio "
        f"{np.mean([r['tempo_train_skip_ratio'] for r in runs]):.3f}",
        "",
        "FLOPs per inference (torch.utils.flop_counter, batch of one): DQN "
        f"{runs[0]['dqn_flops_per_inference']:,} (one Q-network), TempoDQN {runs[0]['tempo_flops_per_inference']:,} "
        "(the behaviour and the skip Q-networks); eval FLOPs = FLOPs per inference x inferences over all episodes.",
        "",
        "Hyperparameters (both): `" + repr(ZOO_CARTPOLE_DQN) + "`",
    ]
    paths = write_results(
        "tempo_cartpole", "\n".join(lines), dict(args=vars(args), hyperparameters=ZOO_CARTPOLE_DQN, runs=runs)
    )
    print("wrote", *paths)


if __name__ == "__main__":
    main()
