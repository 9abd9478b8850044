"""
LazyIMPALA against LazyPPO at the same primitive-step budget, from scratch: CartPole-v1 (the default) or MinAtar
Breakout (``--task MinAtar/Breakout-v1``).

Rows: PPO (the normalising baseline: SB3's ``PPO("MlpPolicy", "CartPole-v1")``; on MinAtar the benchmark suite's
PPO settings with the MinAtar CNN), ``LazyPPO`` with its defaults (and the same PPO settings) at eps 0.5,
``LazyIMPALA`` with ``max_skip=0`` (plain IMPALA, same code) and ``LazyIMPALA`` at eps 0.5, both with 2 local Ray
actors (on CartPole the per-task learning rate of the slow learning test, on MinAtar IMPALA's defaults; no skip or
multiplier knob set). Each model is evaluated deterministically on the raw env with
:func:`sb3_lazyact.evaluate_lazy_policy`. The normalised score is ``(S - S_random) / (S_PPO - S_random)`` against the
PPO of the same seed.

    python -m benchmarks.impala_cartpole --seeds 0 1 2
    python -m benchmarks.impala_cartpole --task MinAtar/Breakout-v1 --seeds 0
    python -m benchmarks.impala_cartpole --replot   # the plot again from results/impala_cartpole.json
"""

import argparse
import json
import time
from typing import Any

import numpy as np
import torch as th
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.utils import LinearSchedule

from benchmarks.baselines import random_score
from benchmarks.common import RESULTS_DIR, make_minatar_breakout, write_results
from benchmarks.suite import MINATAR_CNN, TASKS
from sb3_lazyact import LazyPPO, evaluate_lazy_policy, make_lazy_vec_env
from sb3_lazyact.common.semi_mdp import decisions_at_target
from sb3_lazyact.impala import LazyIMPALA

# ---------------------------------------------------------------------------------------------------- settings
TARGET = 0.5
MAX_SKIP = 9
N_ACTORS = 2
EVAL_EPISODES = 20
# Per task: budget (primitive steps), env factory, n_envs of PPO and LazyPPO, their PPO settings, LazyIMPALA's
# settings, the result files' name and a line on what was set
SETTINGS: dict[str, dict[str, Any]] = {
    "CartPole-v1": dict(
        timesteps=250_000,
        make_env=None,
        n_envs=1,
        ppo_kwargs={},
        impala_kwargs=dict(learning_rate=LinearSchedule(1e-3, 0.0, 1.0)),
        name="impala_cartpole",
        described="PPO: SB3's defaults; LazyPPO: its defaults; LazyIMPALA: learning rate 1e-3 annealed linearly to 0",
    ),
    "MinAtar/Breakout-v1": dict(
        timesteps=500_000,
        make_env=make_minatar_breakout,
        n_envs=TASKS["MinAtar/Breakout-v1"]["n_envs"],
        ppo_kwargs=TASKS["MinAtar/Breakout-v1"]["ppo_kwargs"],
        impala_kwargs=dict(policy_kwargs=MINATAR_CNN),
        name="impala_minatar_breakout",
        described=(
            "PPO and LazyPPO with the benchmark suite's MinAtar PPO settings "
            f"({TASKS['MinAtar/Breakout-v1']['n_envs']} envs; LazyPPO's rollout and mini-batch converted to decisions "
            "at the target as from_ppo converts them) and the MinAtar CNN; LazyIMPALA: the MinAtar CNN, "
            "IMPALA's defaults (learning rate 3e-4 annealed linearly)"
        ),
    ),
}


def train_ppo(task: str, seed: int) -> Any:
    settings = SETTINGS[task]
    env = task if settings["make_env"] is None else make_vec_env(settings["make_env"], n_envs=settings["n_envs"], seed=seed)
    return PPO("MlpPolicy", env, seed=seed, device="cpu", **settings["ppo_kwargs"]).learn(settings["timesteps"])


def train_lazy_ppo(task: str, seed: int) -> Any:
    settings = SETTINGS[task]
    ppo_kwargs = dict(settings["ppo_kwargs"])
    env: Any = task
    if settings["make_env"] is not None:
        env = make_lazy_vec_env(
            settings["make_env"], n_envs=settings["n_envs"], max_skip=MAX_SKIP, gamma=ppo_kwargs.get("gamma", 0.99), seed=seed
        )
    if "n_steps" in ppo_kwargs:
        # the PPO's rollout and mini-batch in primitive steps, converted to decisions at the target as from_ppo does
        ppo_kwargs["n_steps"], ppo_kwargs["batch_size"] = decisions_at_target(
            ppo_kwargs["n_steps"], ppo_kwargs.get("batch_size", 64), TARGET
        )
    model = LazyPPO("MlpPolicy", env, max_skip=MAX_SKIP, target_skip_ratio=TARGET, seed=seed, device="cpu", **ppo_kwargs)
    return model.learn(settings["timesteps"])


def train_impala(task: str, seed: int, max_skip: int, target: float) -> Any:
    settings = SETTINGS[task]
    model = LazyIMPALA(
        "MlpPolicy",
        task if settings["make_env"] is None else settings["make_env"],
        n_actors=N_ACTORS,
        max_skip=max_skip,
        target_skip_ratio=target,
        seed=seed,
        device="cpu",
        **settings["impala_kwargs"],
    )
    return model.learn(settings["timesteps"])


MODELS = {
    "PPO": train_ppo,
    f"LazyPPO eps {TARGET}": train_lazy_ppo,
    "IMPALA (LazyIMPALA max_skip=0)": lambda task, seed: train_impala(task, seed, 0, 0.0),
    f"LazyIMPALA eps {TARGET}": lambda task, seed: train_impala(task, seed, MAX_SKIP, TARGET),
}


def eval_env(task: str) -> Any:
    """:return: The raw evaluation env (an id, or a MinAtar env with its time limit)"""
    factory = SETTINGS[task]["make_env"]
    return task if factory is None else factory()


def plot(task: str, rows: list[dict[str, Any]]) -> None:
    """Normalised score against deployed skip ratio, one point per (model, seed), to ``results/<name>.png``."""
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
    axis.set_title(f"{task}, {SETTINGS[task]['timesteps']} primitive steps, from scratch")
    axis.legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(RESULTS_DIR / f"{SETTINGS[task]['name']}.png", dpi=120)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", default="CartPole-v1", choices=sorted(SETTINGS))
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--replot", action="store_true", help="only redraw the plot from the saved json")
    args = parser.parse_args()
    task, settings = args.task, SETTINGS[args.task]
    if args.replot:
        plot(task, json.loads((RESULTS_DIR / f"{settings['name']}.json").read_text())["rows"])
        return
    th.set_num_threads(1)
    if settings["make_env"] is not None:
        settings["make_env"]().close()  # registers the task's ids in this process (random_score makes it by id)
    rows = []
    for seed in args.seeds:
        for name, train in MODELS.items():
            start = time.perf_counter()
            model = train(task, seed)
            seconds = time.perf_counter() - start
            result = evaluate_lazy_policy(model, eval_env(task), n_eval_episodes=EVAL_EPISODES, count_flops=False)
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
    random_returns = {seed: random_score(task, seed) for seed in args.seeds}
    for row in rows:
        ppo = next(r for r in rows if r["model"] == "PPO" and r["seed"] == row["seed"])
        row["random_return"] = random_returns[row["seed"]]
        row["normalised"] = (row["return"] - row["random_return"]) / (ppo["return"] - row["random_return"])

    lines = [
        f"{task} from scratch, {settings['timesteps']} primitive steps per model, seeds {args.seeds}; deterministic "
        f"evaluation, {EVAL_EPISODES} episodes on the raw env; normalised = (S - S_random) / (S_PPO - S_random) "
        f"against the PPO of the same seed (S_random: {', '.join(f'{v:.1f}' for v in random_returns.values())}). "
        f"{settings['described']}; LazyIMPALA with {N_ACTORS} local Ray actors, every other argument default. "
        "Wall times share 2 CPU cores with whatever else ran.",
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
    write_results(
        settings["name"], markdown, {"task": task, "rows": rows, "timesteps": settings["timesteps"], "target": TARGET}
    )
    plot(task, rows)
    print(markdown)


if __name__ == "__main__":
    main()
