"""
MPE simple_spread_v3 (N=3, max_cycles=25, discrete actions): MAPPO (LazyMAPPO with max_skip=0) against
LazyMAPPO (max_skip=2) under each skip target, same primitive-step budget per run; evaluation on the raw
env with per-agent action queues (deterministic and stochastic), 20 episodes. torch uses one thread.

    python -m benchmarks.mappo_simple_spread --seeds 0 1 2 --targets 0.2 0.4 --timesteps 1000000
"""

import argparse
import ast
import time
from typing import Any

import numpy as np
import torch as th
from mpe2 import simple_spread_v3

from benchmarks.common import write_results
from sb3_lazyact import LazyMAPPO
from sb3_lazyact.mappo import evaluate_lazy_mappo

TRAIN_KWARGS: dict[str, Any] = dict(
    n_envs=8,
    n_steps=100,
    batch_size=800,
    n_epochs=5,
    learning_rate=7e-4,
    gamma=0.99,
    alpha_lr=0.05,
    alpha_update_interval=100,
)


def make_env() -> Any:
    """:return: simple_spread_v3 as a ParallelEnv"""
    return simple_spread_v3.parallel_env(N=3, max_cycles=25, continuous_actions=False)


def run(seed: int, max_skip: int, target: float, timesteps: int, episodes: int, overrides: dict[str, Any]) -> dict[str, Any]:
    """
    Train one model and evaluate it.

    :return: The row of the result table
    """
    kwargs = {**TRAIN_KWARGS, **overrides}
    if max_skip > 0:
        kwargs.setdefault("policy_kwargs", dict(initial_no_skip_prob=0.95))
    model = LazyMAPPO("MlpPolicy", make_env, max_skip=max_skip, target_skip_ratio=target, seed=seed, **kwargs)
    start = time.time()
    model.learn(timesteps)
    seconds = time.time() - start
    row: dict[str, Any] = dict(
        seed=seed,
        max_skip=max_skip,
        target=target,
        alpha=model.alpha,
        decisions=model.num_decisions,
        timesteps=model.num_timesteps,
        gradient_steps=model._n_gradient_steps,
        train_seconds=seconds,
    )
    for deterministic in (True, False):
        result = evaluate_lazy_mappo(model, make_env, n_eval_episodes=episodes, deterministic=deterministic, seed=1000 + seed)
        prefix = "det" if deterministic else "stoch"
        row[f"{prefix}_return"] = result["mean_reward"]
        row[f"{prefix}_return_std"] = result["std_reward"]
        row[f"{prefix}_skip_ratio"] = result["skip_ratio"]
        row[f"{prefix}_inferences_per_agent_step"] = result["inferences"] / result["agent_steps"]
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--targets", type=float, nargs="+", default=[0.2, 0.4])
    parser.add_argument("--timesteps", type=int, default=1_000_000)
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="override hyperparameters (Python literals)")
    parser.add_argument("--name", default="mappo_simple_spread", help="base name of the result files")
    args = parser.parse_args()
    overrides = {key: ast.literal_eval(value) for key, value in (item.split("=", 1) for item in args.set)}
    th.set_num_threads(1)

    rows = []
    for seed in args.seeds:
        rows.append(run(seed, 0, 0.0, args.timesteps, args.episodes, overrides))
        for target in args.targets:
            rows.append(run(seed, 2, target, args.timesteps, args.episodes, overrides))
        print(rows[-len(args.targets) - 1 :], flush=True)

    lines = [
        "| seed | max_skip | target | det. return | det. skip ratio | stoch. return | stoch. skip ratio | "
        "det. inferences / agent step | alpha | decisions / primitive steps | gradient steps | train s |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        lines.append(
            f"| {row['seed']} | {row['max_skip']} | {row['target']} | "
            f"{row['det_return']:.1f} +- {row['det_return_std']:.1f} | "
            f"{row['det_skip_ratio']:.3f} | {row['stoch_return']:.1f} | {row['stoch_skip_ratio']:.3f} | "
            f"{row['det_inferences_per_agent_step']:.3f} | {row['alpha']:.2f} | {row['decisions']} / {row['timesteps']} | "
            f"{row['gradient_steps']} | {row['train_seconds']:.0f} |"
        )
    for max_skip, target in [(0, 0.0)] + [(2, t) for t in args.targets]:
        group = [r for r in rows if r["max_skip"] == max_skip and r["target"] == target]
        lines.append(
            f"- max_skip {max_skip}, target {target}: deterministic return {np.mean([r['det_return'] for r in group]):.1f}, "
            f"deterministic skip ratio {np.mean([r['det_skip_ratio'] for r in group]):.3f} over {len(group)} seeds"
        )
    markdown = "\n".join(lines)
    print(markdown)
    md_path, _ = write_results(args.name, markdown, {"rows": rows, "train_kwargs": {**TRAIN_KWARGS, **overrides}})
    print(f"wrote {md_path}")


if __name__ == "__main__":
    main()
