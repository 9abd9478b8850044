"""
How lazy can CartPole-v1 be? Plain SB3 PPO trained from scratch on CartPole with a *fixed* action repeat n
(every action held for n primitive steps: skip ratio 1 - 1/n), rl-zoo's hyperparameters with gamma^n per
decision, evaluated deterministically on primitive returns. It bounds what a lazy policy can keep at a given
skip ratio without adapting its skips to the state.

    python -m benchmarks.cartpole_fixed_repeat --repeats 1 3 4 5 6 --seeds 0 1
"""

import argparse

import numpy as np
import torch as th
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env

from benchmarks.common import write_results
from benchmarks.frontier import FixedRepeat
from sb3_lazyact.common.evaluation import evaluate_lazy_policy


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, nargs="+", default=[1, 3, 4, 5, 6])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--timesteps", type=int, default=60_000, help="decisions (PPO steps) of training")
    args = parser.parse_args()
    th.set_num_threads(1)
    runs = []
    for repeat in args.repeats:
        for seed in args.seeds:
            env = make_vec_env(
                "CartPole-v1", n_envs=8, seed=seed, wrapper_class=FixedRepeat, wrapper_kwargs={"repeat": repeat}
            )
            model = PPO(
                "MlpPolicy", env, n_steps=32, batch_size=256, gae_lambda=0.8, gamma=0.98**repeat, n_epochs=20,
                learning_rate=lambda p: 1e-3 * p, clip_range=lambda p: 0.2 * p, seed=seed,
            )  # fmt: skip
            model.learn(args.timesteps)
            eval_env = make_vec_env(
                "CartPole-v1", n_envs=1, seed=1000 + seed, wrapper_class=FixedRepeat, wrapper_kwargs={"repeat": repeat}
            )
            result = evaluate_lazy_policy(model, eval_env, n_eval_episodes=20, count_flops=False)
            runs.append(dict(repeat=repeat, seed=seed, skip_ratio=1 - 1 / repeat, mean_return=result["mean_reward"],
                             std_return=result["std_reward"]))  # fmt: skip
            print(runs[-1], flush=True)
    lines = [
        "# CartPole-v1 with a fixed action repeat (PPO from scratch)",
        "",
        f"PPO trained {args.timesteps} decisions per run (rl-zoo hyperparameters, gamma 0.98^n per decision); "
        "deterministic evaluation, 20 episodes, primitive returns (500 is the maximum). Monitor counts primitive steps.",
        "",
        "| repeat n | skip ratio 1 - 1/n | " + " | ".join(f"return, seed {s}" for s in args.seeds) + " | mean |",
        "|---|---|" + "---|" * len(args.seeds) + "---|",
    ]
    for repeat in args.repeats:
        cell = [r for r in runs if r["repeat"] == repeat]
        returns = " | ".join(f"{r['mean_return']:.1f}" for r in cell)
        lines.append(f"| {repeat} | {1 - 1 / repeat:.3f} | {returns} | {np.mean([r['mean_return'] for r in cell]):.1f} |")
    write_results("cartpole_fixed_repeat", "\n".join(lines), dict(args=vars(args), runs=runs))


if __name__ == "__main__":
    main()
