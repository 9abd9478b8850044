"""
LazyIMPALA against LazyPPO on CartPole-v1 at the same primitive-step budget, from scratch.

Rows: SB3's ``PPO("MlpPolicy", "CartPole-v1")`` (the normalising baseline), ``LazyPPO`` with its defaults at eps 0.5,
``LazyIMPALA`` with ``max_skip=0`` (plain IMPALA, same code) and ``LazyIMPALA`` at eps 0.5, both with 2 local Ray
actors and the per-task learning rate of the slow learning test (no skip or multiplier knob set). Each model is
evaluated deterministically on the raw env with :func:`sb3_lazyact.evaluate_lazy_policy`. The normalised score is
``(S - S_random) / (S_PPO - S_random)`` against the PPO of the same seed.

    python -m benchmarks.impala_cartpole --seeds 0 1 2
    python -m benchmarks.impala_cartpole --replot   # the plot again from results/impala_cartpole.json
"""

import argparse
import json
import time
from typing import Any

import numpy as np
import torch as th
from stable_baselines3 import PPO
from stable_baselines3.common.utils import LinearSchedule

from benchmarks.baselines import random_score
from benchmarks.common import RESULTS_DIR, write_results
from sb3_lazyact import LazyPPO, evaluate_lazy_policy
from sb3_lazyact.impala import LazyIMPALA

# ---------------------------------------------------------------------------------------------------- settings
ENV_ID = "CartPole-v1"
TIMESTEPS = 250_000
TARGET = 0.5
MAX_SKIP = 9
N_ACTORS = 2
EVAL_EPISODES = 20
IMPALA_KWARGS: dict[str, Any] = dict(learning_rate=LinearSchedule(1e-3, 0.0, 1.0))


def train_ppo(seed: int) -> Any:
    return PPO("MlpPolicy", ENV_ID, seed=seed, device="cpu").learn(TIMESTEPS)


def train_lazy_ppo(seed: int) -> Any:
    return LazyPPO("MlpPolicy", ENV_ID, max_skip=MAX_SKIP, target_skip_ratio=TARGET, seed=seed, device="cpu").learn(TIMESTEPS)


def train_impala(seed: int, max_skip: int, target: float) -> Any:
    model = LazyIMPALA(
        "MlpPolicy",
        ENV_ID,
        n_actors=N_ACTORS,
        max_skip=max_skip,
        target_skip_ratio=target,
        seed=seed,
        device="cpu",
        **IMPALA_KWARGS,
    )
    return model.learn(TIMESTEPS)


MODELS = {
    "PPO": train_ppo,
    f"LazyPPO eps {TARGET}": train_lazy_ppo,
    "IMPALA (LazyIMPALA max_skip=0)": lambda seed: train_impala(seed, 0, 0.0),
    f"LazyIMPALA eps {TARGET}": lambda seed: train_impala(seed, MAX_SKIP, TARGET),
}


def plot(rows: list[dict[str, Any]]) -> None:
    """Normalised score against deployed skip ratio, one point per (model, seed), to ``results/impala_cartpole.png``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axis = plt.subplots(figsize=(6, 4))
    for name in MODELS:
        group = [r for r in rows if r["model"] == name]
        axis.scatter([r["skip_ratio"] for r in group], [r["normalised"] for r in group], label=name, alpha=0.8)
    axis.axhline(1.0, color="grey", linewidth=0.8, linestyle="--")
    axis.set_xlabel("deployed skip ratio")
    axis.set_ylabel("normalised score (PPO = 1)")
    axis.set_title(f"{ENV_ID}, {TIMESTEPS} primitive steps, from scratch")
    axis.legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(RESULTS_DIR / "impala_cartpole.png", dpi=120)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--replot", action="store_true", help="only redraw the plot from the saved json")
    args = parser.parse_args()
    if args.replot:
        plot(json.loads((RESULTS_DIR / "impala_cartpole.json").read_text())["rows"])
        return
    th.set_num_threads(1)
    rows = []
    for seed in args.seeds:
        for name, train in MODELS.items():
            start = time.perf_counter()
            model = train(seed)
            seconds = time.perf_counter() - start
            result = evaluate_lazy_policy(model, ENV_ID, n_eval_episodes=EVAL_EPISODES, count_flops=False)
            rows.append(
                {
                    "model": name,
                    "seed": seed,
                    "return": result["mean_reward"],
                    "return_std": result["std_reward"],
                    "skip_ratio": result["skip_ratio"],
                    "train_seconds": seconds,
                    "primitive_steps": int(model.num_timesteps),
                }
            )
            print(rows[-1], flush=True)
    random_returns = {seed: random_score(ENV_ID, seed) for seed in args.seeds}
    for row in rows:
        ppo = next(r for r in rows if r["model"] == "PPO" and r["seed"] == row["seed"])
        row["random_return"] = random_returns[row["seed"]]
        row["normalised"] = (row["return"] - row["random_return"]) / (ppo["return"] - row["random_return"])

    lines = [
        f"{ENV_ID} from scratch, {TIMESTEPS} primitive steps per model, seeds {args.seeds}; deterministic evaluation, "
        f"{EVAL_EPISODES} episodes on the raw env; normalised = (S - S_random) / (S_PPO - S_random) against SB3's "
        f"default PPO of the same seed (S_random: {', '.join(f'{v:.1f}' for v in random_returns.values())}). "
        f"LazyIMPALA: {N_ACTORS} local Ray actors, learning rate 1e-3 "
        "annealed linearly to 0, every other argument default. Wall times share 2 CPU cores with whatever else ran.",
        "",
        "| model | seed | return | skip ratio | normalised | train s |",
        "|---|---|---|---|---|---|",
    ]
    for row in rows:
        lines.append(
            f"| {row['model']} | {row['seed']} | {row['return']:.1f} +- {row['return_std']:.1f} | {row['skip_ratio']:.3f} "
            f"| {row['normalised']:.2f} | {row['train_seconds']:.0f} |"
        )
    lines += ["", "| model | return, mean over seeds (min) | skip ratio (min) | normalised (min) |", "|---|---|---|---|"]
    for name in MODELS:
        group = [r for r in rows if r["model"] == name]
        returns = np.array([r["return"] for r in group])
        ratios = np.array([r["skip_ratio"] for r in group])
        scores = np.array([r["normalised"] for r in group])
        lines.append(
            f"| {name} | {returns.mean():.1f} ({returns.min():.1f}) | {ratios.mean():.3f} ({ratios.min():.3f}) "
            f"| {scores.mean():.2f} ({scores.min():.2f}) |"
        )
    markdown = "\n".join(lines)
    write_results("impala_cartpole", markdown, {"rows": rows, "timesteps": TIMESTEPS, "target": TARGET})
    plot(rows)
    print(markdown)


if __name__ == "__main__":
    main()
