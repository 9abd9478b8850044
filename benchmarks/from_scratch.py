"""
LazyPPO trained from scratch with the defaults against SB3's default PPO at the same budget.

Per task and seed: ``PPO("MlpPolicy", task)`` and ``LazyPPO("MlpPolicy", task, max_skip=9, target_skip_ratio=eps)``
for each eps, nothing else set, ``learn(budget)`` (primitive steps for both); deterministic evaluation on the same
seeded episodes. The normalised score is ``(S - S_random) / (S_PPO - S_random)`` with S_PPO the default PPO of the
same seed; issue 13 asks for at least 0.95 at eps 0 and 0.5, and at eps 0 for no skipping that was not asked for.

    python -m benchmarks.from_scratch --tasks CartPole-v1 --seeds 0 1 2 --workers 2
    python -m benchmarks.from_scratch --tasks Acrobot-v1 --seeds 0 1 2 --workers 2 --name from_scratch_acrobot
    python -m benchmarks.from_scratch --tasks LunarLander-v3 --seeds 0 1 --workers 2 --name from_scratch_lunarlander
"""

import argparse
import multiprocessing
import time
from typing import Any

import numpy as np
import torch as th
from stable_baselines3 import PPO

from benchmarks.baselines import paths
from benchmarks.common import write_results
from benchmarks.constraint_defaults import EVAL_EPISODES, eval_env, normalised
from sb3_lazyact import LazyPPO, evaluate_lazy_policy

BUDGETS = {"CartPole-v1": 100_000, "Acrobot-v1": 200_000, "LunarLander-v3": 1_000_000}
TARGETS = (0.0, 0.5)


def run_job(job: dict[str, Any]) -> dict[str, Any]:
    """Train and evaluate one model (in a worker process)."""
    th.set_num_threads(1)
    task, seed, eps = job["task"], job["seed"], job["eps"]
    if eps is None:
        model: Any = PPO("MlpPolicy", task, seed=seed, device="cpu")
    else:
        model = LazyPPO("MlpPolicy", task, max_skip=9, target_skip_ratio=eps, seed=seed, device="cpu")
    start = time.perf_counter()
    model.learn(job["budget"])
    seconds = time.perf_counter() - start
    result = evaluate_lazy_policy(model, eval_env(task, seed), n_eval_episodes=EVAL_EPISODES, count_flops=False)
    row = {
        **job,
        "score": float(result["mean_reward"]),
        "skip_ratio": float(result["skip_ratio"]),
        "alpha": float(getattr(model, "alpha", 0.0)),
        "train_seconds": seconds,
    }
    name = "PPO" if eps is None else f"LazyPPO eps {eps}"
    print(f"{task} seed {seed} {name}: {row['score']:.1f} at skip ratio {row['skip_ratio']:.3f} ({seconds:.0f} s)", flush=True)
    return row


def random_score(task: str) -> float:
    import json

    return float(json.loads(paths(task, 0)[2].read_text())["random_score"])


def markdown(rows: list[dict[str, Any]], tasks: list[str], targets: list[float]) -> str:
    lines = [
        "# LazyPPO from scratch with the defaults against SB3's default PPO",
        "",
        '`PPO("MlpPolicy", task)` and `LazyPPO("MlpPolicy", task, max_skip=9, target_skip_ratio=eps)`, nothing else '
        f"set, the same budget of primitive steps; deterministic evaluation on {EVAL_EPISODES} seeded episodes. "
        "Normalised: (S - S_random) / (S_PPO - S_random), S_PPO the default PPO of the same seed (S_random from "
        "`benchmarks/checkpoints`).",
        "",
        "| task | budget | seed | PPO | " + " | ".join(f"LazyPPO eps {eps}: score / SR / norm" for eps in targets) + " |",
        "|---|---|---|---|" + "---|" * len(targets),
    ]
    summary = []
    for task in tasks:
        s_random = random_score(task)
        seeds = sorted({row["seed"] for row in rows if row["task"] == task})
        per_eps: dict[float, list[float]] = {eps: [] for eps in targets}
        for seed in seeds:
            ppo = next(row for row in rows if row["task"] == task and row["seed"] == seed and row["eps"] is None)
            cells = []
            for eps in targets:
                lazy = next(r for r in rows if r["task"] == task and r["seed"] == seed and r["eps"] == eps)
                score = normalised(lazy["score"], ppo["score"], s_random)
                per_eps[eps].append(score)
                cells.append(f"{lazy['score']:.1f} / {lazy['skip_ratio']:.3f} / {score:.2f}")
            lines.append(f"| {task} | {ppo['budget']} | {seed} | {ppo['score']:.1f} | " + " | ".join(cells) + " |")
        for eps in targets:
            scores = per_eps[eps]
            summary.append(
                f"- {task} eps {eps}: normalised {np.mean(scores):.2f} (min {min(scores):.2f}) over {len(scores)} seeds; "
                f"{'meets' if min(scores) >= 0.95 else 'misses'} the 0.95 bar"
            )
    return "\n".join([*lines, "", *summary]) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=["CartPole-v1", "Acrobot-v1"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--targets", nargs="+", type=float, default=list(TARGETS))
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--name", default="from_scratch", help="base name of the table in benchmarks/results/")
    args = parser.parse_args()
    jobs = [
        {"task": task, "seed": seed, "eps": eps, "budget": BUDGETS[task]}
        for task in args.tasks
        for seed in args.seeds
        for eps in [None, *args.targets]
    ]
    if args.workers > 1:
        with multiprocessing.get_context("spawn").Pool(args.workers, maxtasksperchild=1) as pool:
            rows = pool.map(run_job, jobs, chunksize=1)
    else:
        rows = [run_job(job) for job in jobs]
    write_results(args.name, markdown(rows, args.tasks, args.targets), {"rows": rows})


if __name__ == "__main__":
    main()
