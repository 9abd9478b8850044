"""
CartPole-v1: pre-train PPO without skipping, convert with LazyPPO.from_ppo, fine-tune for 100k primitive
steps under each skip target, evaluate deterministically (20 episodes) on the raw env with the action-queue
runner. One pre-trained PPO per seed, shared by all targets of that seed.

    python -m benchmarks.cartpole_finetune --seeds 0 1 2 --targets 0.0 0.5 0.8

Target 0.0 fine-tunes with the same recipe but no constraint (alpha stays 0): the skip ratio it reaches is what the
multiplier did not have to do.
"""

import argparse
import ast
import multiprocessing
import time
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecEnv

from benchmarks.common import command_line, update_readme, write_results
from sb3_lazyact.common.evaluation import evaluate_lazy_policy
from sb3_lazyact.quickstart import ENV_ID, FINETUNE_KWARGS, finetune_lazy, pretrain_ppo

# The LazyPPO issue's bar: deterministic return >= 475 with at least this deterministic skip ratio, per target
ISSUE_MIN_SKIP_RATIO = {0.8: 0.75, 0.5: 0.45}
MEETS = {True: "yes", False: "no", None: "-"}


def eval_env(seed: int) -> VecEnv:
    """:return: The raw evaluation env, its resets seeded from ``1000 + seed`` so that runs repeat exactly"""
    return make_vec_env(ENV_ID, n_envs=1, seed=1000 + seed)


def run_seed(job: tuple[int, argparse.Namespace, dict[str, Any]]) -> list[dict[str, Any]]:
    """Pre-train the seed's PPO and fine-tune it under every target (in a worker process when ``--workers`` > 1)."""
    seed, args, overrides = job
    th.set_num_threads(1)
    runs = []
    ppo = pretrain_ppo(args.pretrain_timesteps, seed=seed)
    ppo_eval = evaluate_lazy_policy(ppo, eval_env(seed), n_eval_episodes=args.episodes, count_flops=False)
    for target in args.targets:
        start = time.perf_counter()
        lazy = finetune_lazy(ppo, target, args.finetune_timesteps, seed=seed, **overrides)
        seconds = time.perf_counter() - start
        det = evaluate_lazy_policy(lazy, eval_env(seed), n_eval_episodes=args.episodes, count_flops=False)
        sto = evaluate_lazy_policy(lazy, eval_env(seed), n_eval_episodes=args.episodes, count_flops=False, deterministic=False)
        run = dict(
            seed=seed,
            target=target,
            ppo_return=ppo_eval["mean_reward"],
            det_return=det["mean_reward"],
            det_return_std=det["std_reward"],
            det_skip_ratio=det["skip_ratio"],
            stoch_return=sto["mean_reward"],
            stoch_skip_ratio=sto["skip_ratio"],
            alpha=lazy.alpha,
            decisions=lazy.num_decisions,
            primitive_steps=lazy.num_timesteps,
            gradient_steps=lazy._n_gradient_steps,
            finetune_seconds=seconds,
            # the schedule or value the run used (from_ppo's default unless --set skip_ent_coef=...)
            skip_ent_coef=repr(lazy.skip_ent_coef),
            # the LazyPPO issue's bar, defined at its two targets (None elsewhere, e.g. the unconstrained 0.0)
            meets_issue_criterion=(
                bool(det["mean_reward"] >= 475 and det["skip_ratio"] >= ISSUE_MIN_SKIP_RATIO[target])
                if target in ISSUE_MIN_SKIP_RATIO
                else None
            ),
        )
        runs.append(run)
        print({k: round(v, 3) if isinstance(v, float) else v for k, v in run.items()}, flush=True)
    return runs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--targets", type=float, nargs="+", default=[0.5, 0.8])
    parser.add_argument("--pretrain-timesteps", type=int, default=100_000)
    parser.add_argument("--finetune-timesteps", type=int, default=100_000)
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument(
        "--set", nargs="*", default=[], metavar="KEY=VALUE", help="override fine-tuning hyperparameters (Python literals)"
    )
    parser.add_argument("--name", default="cartpole_finetune", help="base name of the result files")
    parser.add_argument("--workers", type=int, default=1, help="seeds run at once (one torch thread each)")
    args = parser.parse_args()
    overrides = {key: ast.literal_eval(value) for key, value in (item.split("=", 1) for item in args.set)}
    jobs = [(seed, args, overrides) for seed in args.seeds]
    if args.workers > 1 and len(jobs) > 1:
        with multiprocessing.get_context("spawn").Pool(args.workers, maxtasksperchild=1) as pool:
            per_seed = pool.map(run_seed, jobs, chunksize=1)
    else:
        per_seed = [run_seed(job) for job in jobs]
    runs = [run for seed_runs in per_seed for run in seed_runs]

    lines = [
        "# CartPole-v1: PPO pre-training, then LazyPPO fine-tuning under a skip target",
        "",
        f"Pre-training {args.pretrain_timesteps} primitive steps (rl-zoo PPO hyperparameters), fine-tuning "
        f"{args.finetune_timesteps} primitive steps, max_skip 9, {args.episodes} evaluation episodes per cell, "
        "torch 1 thread. Deterministic (deployed) and stochastic (trained) policies, both evaluated with the "
        "action-queue runner on the raw env.",
        "",
        "| seed | target | PPO return | LazyPPO det. return | det. skip ratio | stoch. return | stoch. skip ratio "
        "| alpha | decisions / primitive steps | meets issue criterion |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in runs:
        lines.append(
            f"| {r['seed']} | {r['target']} | {r['ppo_return']:.1f} | {r['det_return']:.1f} +- {r['det_return_std']:.1f} "
            f"| {r['det_skip_ratio']:.3f} | {r['stoch_return']:.1f} | {r['stoch_skip_ratio']:.3f} | {r['alpha']:.2f} "
            f"| {r['decisions']} / {r['primitive_steps']} | {MEETS[r['meets_issue_criterion']]} |"
        )
    lines.append("")
    for target in args.targets:
        cell = [r for r in runs if r["target"] == target]
        verdict = ""
        if target in ISSUE_MIN_SKIP_RATIO:
            verdict = f"; {sum(r['meets_issue_criterion'] for r in cell)}/{len(cell)} seeds meet the issue's criterion"
        elif target == 0.0:
            verdict = " (no constraint: what the recipe skips without the multiplier)"
        lines.append(
            f"- target {target}: deterministic return {np.mean([r['det_return'] for r in cell]):.1f} "
            f"(min {min(r['det_return'] for r in cell):.1f}), deterministic skip ratio "
            f"{np.mean([r['det_skip_ratio'] for r in cell]):.3f} (min {min(r['det_skip_ratio'] for r in cell):.3f})"
            f"{verdict}"
        )
    lines += ["", "Fine-tuning hyperparameters: `" + repr({**FINETUNE_KWARGS, **overrides}) + "`"]
    coefficients = {run["target"]: run["skip_ent_coef"] for run in runs}
    lines += [
        "",
        "Skip entropy coefficient per target (`from_ppo`'s default unless set): "
        + "; ".join(f"{target}: `{coefficient}`" for target, coefficient in coefficients.items()),
    ]
    paths = write_results(args.name, "\n".join(lines), dict(args=vars(args), runs=runs))
    if args.name == "cartpole_finetune":
        summary = (
            [line for line in lines if line.startswith("|")] + [""] + [line for line in lines if line.startswith("- target")]
        )
        update_readme("cartpole_finetune", f"`{command_line()}`\n\n" + "\n".join(summary))
    print("wrote", *paths)


if __name__ == "__main__":
    main()
