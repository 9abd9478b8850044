"""
The skip/score frontier: LazyPPO with the defaults against the trivial lazy policy, PPO with a fixed action repeat.

Per task and seed, from the shipped PPO baseline (``benchmarks.baselines``: rl-zoo's hyperparameters, the suite's on
MinAtar), for the same budget of primitive steps:

- **LazyPPO** at each target eps: ``LazyPPO.from_ppo(ppo, env, max_skip=9, target_skip_ratio=eps,
  **FINETUNE_PPO_SETTINGS.get(task, {})).learn(budget)`` (``benchmarks.constraint_defaults.run_cell``): every skip
  and multiplier knob LazyPPO's default, the PPO settings the baseline's or the task's fine-tuning settings (only
  those issue 13 lets a user set per task: rollout, batch, learning rate, entropy), deployed with
  ``predict(deterministic=True)``;
- **PPO with a fixed repeat n** (every action held for n primitive steps, skip ratio ``1 - 1/n``): the same
  baseline fine-tuned on the repeated env with the same PPO settings and ``gamma^n`` per decision until it has
  run the same number of primitive steps (n = 1 is plain PPO given the same extra budget). Its ``n_steps`` and
  ``batch_size`` count decisions, as a user running PPO on a frame-skipped env keeps them, so a rollout spans n
  times the primitive steps of the baseline's and the run makes 1/n of its gradient steps per primitive step;
- **PPO with a fixed repeat n and LazyPPO's rollout** (``--converted-repeats``): the same, with the rollout and
  mini-batch LazyPPO's ``from_ppo`` gets at the same skip ratio (``converted_rollout(ppo.n_steps,
  ppo.batch_size, 1 - 1/n, ...)``, the settings given in ``FINETUNE_PPO_SETTINGS`` as they are, in decisions, as
  LazyPPO takes them): both then span the same primitive steps per rollout and make the same number of gradient
  steps per primitive step;
- **TempoDQN** (TempoRL, the action repeat learned by a skip Q-network) trained from scratch with rl-zoo's DQN
  hyperparameters of the task for rl-zoo's DQN budget (it is not a fine-tuning method), if rl-zoo has them.

Every policy is evaluated deterministically on the same seeded episodes; the normalised score is
``(S - S_random) / (S_PPO - S_random)``, S_PPO the baseline's score on those episodes. The table gives each cell
per seed, the summary the mean and spread over seeds; the plot (one per task) the normalised score against the
deployed skip ratio.

    python -m benchmarks.frontier --tasks CartPole-v1 --seeds 0 1 2 --workers 2

Each finished cell is kept in ``results/frontier_cells/`` (with the commit it ran on), so a run that stops can be
continued and tasks can be run one by one; ``--fresh`` ignores the kept cells.
"""

import argparse
import json
import multiprocessing
import subprocess
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import VecEnv, VecNormalize

from benchmarks.baselines import load_baseline, paths, zoo_hyperparameters
from benchmarks.common import RESULTS_DIR, env_source, write_results
from benchmarks.constraint_defaults import BUDGETS, EVAL_EPISODES, eval_env, normalised, run_cell
from sb3_lazyact import evaluate_lazy_policy
from sb3_lazyact.common.semi_mdp import converted_rollout
from sb3_lazyact.ppo.lazy_ppo import from_ppo_skip_ent_coef
from sb3_lazyact.quickstart import FINETUNE_KWARGS

# Per task, the PPO settings of the fine-tuning where they are not the baseline's (``from_ppo`` inherits the rest);
# both LazyPPO and the fixed-repeat PPO fine-tune with them. CartPole's are the quickstart's: PPO settings only.
FINETUNE_PPO_SETTINGS: dict[str, dict[str, Any]] = {"CartPole-v1": FINETUNE_KWARGS}
TARGETS = (0.5, 0.7, 0.8, 0.85)
REPEATS = (2, 3, 5, 7)
CELL_DIR = RESULTS_DIR / "frontier_cells"
# the two fixed-repeat baselines: the PPO's settings per decision, and LazyPPO's rollout at the same skip ratio
REPEAT_KINDS = ("repeat", "repeat_converted")


class FixedRepeat(gym.Wrapper):
    """
    Hold every action for ``repeat`` primitive steps (fewer where the episode ends), summing the rewards;
    ``info["primitive_steps"]`` says how many ran.

    :param env: The primitive env (with its ``Monitor`` inside, so that episode statistics stay primitive)
    :param repeat: n
    """

    def __init__(self, env: gym.Env, repeat: int) -> None:
        super().__init__(env)
        self.repeat = repeat

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        total = 0.0
        steps = 0
        for _ in range(self.repeat):
            obs, reward, terminated, truncated, info = self.env.step(action)
            total += float(reward)
            steps += 1
            if terminated or truncated:
                break
        info["primitive_steps"] = steps
        return obs, total, terminated, truncated, info


class PrimitiveBudget(BaseCallback):
    """Stop training once the envs have run ``budget`` primitive steps (read from ``info["primitive_steps"]``)."""

    def __init__(self, budget: int) -> None:
        super().__init__()
        self.budget = budget
        self.primitive_steps = 0
        self.decisions = 0

    def _on_step(self) -> bool:
        for info in self.locals["infos"]:
            self.primitive_steps += int(info["primitive_steps"])
            self.decisions += 1
        return self.primitive_steps < self.budget


def repeat_env(task: str, n_envs: int, seed: int, repeat: int) -> VecEnv:
    return make_vec_env(
        env_source(task), n_envs=n_envs, seed=seed, wrapper_class=FixedRepeat, wrapper_kwargs={"repeat": repeat}
    )


def with_baseline_normalisation(task: str, env: VecEnv) -> VecEnv:
    """Wrap ``env`` in the baseline's frozen ``VecNormalize`` statistics where the task has them."""
    normalizer_path = paths(task, 0)[1]
    if not normalizer_path.exists():
        return env
    normalizer = VecNormalize.load(str(normalizer_path), env)
    normalizer.training = False
    normalizer.norm_reward = False
    return normalizer


def baseline_scores(task: str, seed: int) -> tuple[float, float]:
    """:return: The baseline PPO's score on the seed's evaluation episodes, and the random policy's score"""
    ppo, record = load_baseline(task, seed=0)
    # as run_cell measures it: evaluate_lazy_policy applies the PPO's VecNormalize statistics itself
    result = evaluate_lazy_policy(ppo, eval_env(task, seed), n_eval_episodes=EVAL_EPISODES, count_flops=False)
    return float(result["mean_reward"]), float(record["random_score"])


def repeat_settings(task: str, ppo: PPO, repeat: int, n_envs: int, converted: bool) -> dict[str, Any]:
    """
    The PPO settings of a fixed-repeat cell: the task's fine-tuning settings and ``gamma^n``; with ``converted``
    also the rollout and mini-batch that ``LazyPPO.from_ppo`` derives at the skip ratio ``1 - 1/n`` where the
    fine-tuning settings do not give them.
    """
    settings = {**FINETUNE_PPO_SETTINGS.get(task, {}), "gamma": float(ppo.gamma) ** repeat}
    if converted:
        settings["n_steps"], settings["batch_size"] = converted_rollout(
            ppo.n_steps, ppo.batch_size, 1.0 - 1.0 / repeat, n_envs, settings
        )
    return settings


def repeat_cell(task: str, repeat: int, seed: int, budget: int, converted: bool = False) -> dict[str, Any]:
    """
    Fine-tune the baseline with a fixed repeat for ``budget`` primitive steps and evaluate it.

    :param converted: Give it LazyPPO's rollout and mini-batch at the same skip ratio (see :func:`repeat_settings`)
    """
    hyperparameters = zoo_hyperparameters(task)
    ppo, _ = load_baseline(task, seed=0)
    n_envs = int(hyperparameters.get("n_envs", 1))
    env = with_baseline_normalisation(task, repeat_env(task, n_envs, seed, repeat))
    settings = repeat_settings(task, ppo, repeat, n_envs, converted)
    model = PPO.load(str(paths(task, 0)[0]), env=env, device="cpu", seed=seed, custom_objects=settings)
    counter = PrimitiveBudget(budget)
    start = time.perf_counter()
    model.learn(budget, callback=counter)
    seconds = time.perf_counter() - start
    test_env = with_baseline_normalisation(task, repeat_env(task, 1, 10_000 + seed, repeat))
    returns, lengths = evaluate_policy(
        model, test_env, n_eval_episodes=EVAL_EPISODES, deterministic=True, return_episode_rewards=True
    )
    # Monitor sits inside the repeat: lengths are primitive steps; decisions are ceil(length / n) per episode
    decisions = sum(int(np.ceil(length / repeat)) for length in lengths)
    steps = int(np.sum(lengths))
    return {
        "kind": "repeat_converted" if converted else "repeat",
        "repeat": repeat,
        "n_steps": int(model.n_steps),
        "batch_size": int(model.batch_size),
        "score": float(np.mean(returns)),
        "skip_ratio": 1.0 - decisions / steps,
        "train_primitive_steps": counter.primitive_steps,
        "train_seconds": seconds,
    }


def lazy_cell(task: str, eps: float, seed: int, budget: int) -> dict[str, Any]:
    """LazyPPO with the defaults (and the task's fine-tuning PPO settings) at target eps, deployed with its default rule."""
    cell = run_cell(task, eps, seed, "defaults", budget, ppo_settings=FINETUNE_PPO_SETTINGS.get(task))
    deployed = cell["deployed"][cell["default_rule"]]
    return {
        "kind": "lazy",
        "eps": eps,
        "score": deployed["score"],
        "skip_ratio": deployed["skip_ratio"],
        "in_band": deployed["in_band"],
        "alpha": cell["alpha"],
        "trace": cell["trace"],
        "default_rule": cell["default_rule"],
        # the same trained model deployed with every rule of deterministic_skip (the frontier uses the default)
        "rules": {
            rule: {key: deployed[key] for key in ("score", "skip_ratio", "in_band")}
            for rule, deployed in cell["deployed"].items()
        },
        "sampled": cell["sampled"],
        "train_seconds": cell["train_seconds"],
    }


def tempo_cell(task: str, seed: int) -> dict[str, Any]:
    """TempoDQN from scratch with rl-zoo's DQN hyperparameters and budget for the task."""
    from sb3_lazyact.baselines import TempoDQN

    hyperparameters = zoo_dqn_hyperparameters(task)
    budget = int(float(hyperparameters.pop("n_timesteps")))
    policy = hyperparameters.pop("policy", "MlpPolicy")
    n_envs = int(hyperparameters.pop("n_envs", 1))
    if isinstance(hyperparameters.get("policy_kwargs"), str):
        hyperparameters["policy_kwargs"] = eval(hyperparameters["policy_kwargs"])  # rl-zoo writes them as code
    model = TempoDQN(policy, make_vec_env(task, n_envs=n_envs, seed=seed), skip_dim=10, seed=seed, **hyperparameters)
    start = time.perf_counter()
    model.learn(budget)
    seconds = time.perf_counter() - start
    result = evaluate_lazy_policy(model, eval_env(task, seed), n_eval_episodes=EVAL_EPISODES, count_flops=False)
    return {
        "kind": "tempo",
        "score": float(result["mean_reward"]),
        "skip_ratio": float(result["skip_ratio"]),
        "budget": budget,
        "train_seconds": seconds,
    }


def zoo_dqn_hyperparameters(task: str) -> dict[str, Any]:
    import rl_zoo3
    import yaml

    path = Path(rl_zoo3.__file__).resolve().parent / "hyperparams" / "dqn.yml"
    with open(path) as file:
        return dict(yaml.safe_load(file)[task])


def has_zoo_dqn(task: str) -> bool:
    try:
        zoo_dqn_hyperparameters(task)
    except KeyError:
        return False
    return True


def commit() -> str:
    try:
        return subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def cell_path(job: dict[str, Any]) -> Path:
    parameter = {
        "lazy": f"eps{job.get('eps')}",
        "repeat": f"n{job.get('repeat')}",
        "repeat_converted": f"n{job.get('repeat')}converted",
        "tempo": "tempo",
    }[job["kind"]]
    return CELL_DIR / f"{job['task'].replace('/', '_')}_{parameter}_seed{job['seed']}.json"


def method_name(cell: dict[str, Any]) -> str:
    """:return: The method of a cell (or of a summary row, with its ``parameter``) as the tables name it"""
    parameter = cell.get("eps", cell.get("repeat", cell.get("parameter")))
    return {
        "lazy": f"LazyPPO eps {parameter}",
        "repeat": f"PPO repeat {parameter}",
        "repeat_converted": f"PPO repeat {parameter}, LazyPPO's rollout",
        "tempo": "TempoDQN",
    }[cell["kind"]]


def run_job(job: dict[str, Any]) -> dict[str, Any]:
    """Run one cell (in a worker process) and keep it."""
    th.set_num_threads(1)
    task, seed, budget = job["task"], job["seed"], job["budget"]
    if job["kind"] == "lazy":
        result = lazy_cell(task, job["eps"], seed, budget)
    elif job["kind"] in REPEAT_KINDS:
        result = repeat_cell(task, job["repeat"], seed, budget, converted=job["kind"] == "repeat_converted")
    else:
        result = tempo_cell(task, seed)
    result.update(task=task, seed=seed, budget=result.get("budget", budget), commit=job["commit"])
    if job["kind"] != "tempo":
        result["ppo_settings"] = repr(FINETUNE_PPO_SETTINGS.get(task, {}))
    CELL_DIR.mkdir(parents=True, exist_ok=True)
    cell_path(job).write_text(json.dumps(result, default=float) + "\n")
    label = method_name(job)
    print(
        f"{task} seed {seed} {label}: score {result['score']:.1f}, skip ratio {result['skip_ratio']:.3f} "
        f"({result['train_seconds']:.0f} s)",
        flush=True,
    )
    return result


def interpolate(points: list[tuple[float, float]], ratio: float) -> float | None:
    """Piecewise-linear value of a frontier (sorted by skip ratio) at ``ratio``; None outside its range."""
    xs = [x for x, _ in points]
    if not points or ratio < xs[0] - 1e-9 or ratio > xs[-1] + 1e-9:
        return None
    return float(np.interp(ratio, xs, [y for _, y in points]))


def summarise(task: str, cells: list[dict[str, Any]], scores: dict[int, tuple[float, float]]) -> dict[str, Any]:
    """Mean and spread of each method's normalised score and skip ratio over seeds, and the frontier verdict."""
    for cell in cells:
        ppo_score, random_score = scores[cell["seed"]]
        cell["normalised"] = normalised(cell["score"], ppo_score, random_score)
    groups: dict[tuple[str, Any], list[dict[str, Any]]] = {}
    for cell in cells:
        key = (cell["kind"], cell.get("eps", cell.get("repeat")))
        groups.setdefault(key, []).append(cell)
    rows = []
    for (kind, parameter), group in sorted(groups.items(), key=lambda item: (item[0][0], item[0][1] or 0)):
        rows.append(
            {
                "kind": kind,
                "parameter": parameter,
                "seeds": sorted(cell["seed"] for cell in group),
                "skip_ratio": float(np.mean([cell["skip_ratio"] for cell in group])),
                "skip_ratio_std": float(np.std([cell["skip_ratio"] for cell in group])),
                "normalised": float(np.mean([cell["normalised"] for cell in group])),
                "normalised_std": float(np.std([cell["normalised"] for cell in group])),
                "normalised_min": float(min(cell["normalised"] for cell in group)),
                "in_band": sum(bool(cell.get("in_band")) for cell in group) if kind == "lazy" else None,
            }
        )
    lazy_rows = sorted((row for row in rows if row["kind"] == "lazy"), key=lambda row: row["skip_ratio"])
    lazy_points = [(row["skip_ratio"], row["normalised"]) for row in lazy_rows]
    lazy_spread = [(row["skip_ratio"], row["normalised_std"]) for row in lazy_rows]
    comparisons = []
    for row in rows:
        if row["kind"] not in REPEAT_KINDS or row["parameter"] == 1:
            continue
        lazy_score = interpolate(lazy_points, row["skip_ratio"])
        # seed noise of the comparison: the larger spread over seeds of the two sides
        lazy_std = interpolate(lazy_spread, row["skip_ratio"]) or 0.0
        comparisons.append(
            {
                "kind": row["kind"],
                "repeat": row["parameter"],
                "skip_ratio": row["skip_ratio"],
                "repeat_score": row["normalised"],
                "lazy_score": lazy_score,
                "noise": max(row["normalised_std"], lazy_std),
            }
        )
    return {
        "task": task,
        "rows": rows,
        "comparisons": comparisons,
        "at_or_above": at_or_above([c for c in comparisons if c["kind"] == "repeat"]),
        "at_or_above_converted": at_or_above([c for c in comparisons if c["kind"] == "repeat_converted"]),
    }


def is_below(comparison: dict[str, Any]) -> bool:
    """:return: Whether LazyPPO is below the fixed repeat at its skip ratio by more than the comparison's seed noise"""
    return comparison["lazy_score"] is not None and comparison["lazy_score"] < comparison["repeat_score"] - comparison["noise"]


def at_or_above(comparisons: list[dict[str, Any]]) -> bool | None:
    """
    :return: Whether LazyPPO is at ("at": within the comparison's seed noise) or above the fixed repeat at every
        skip ratio both reach; None where they share none
    """
    if all(c["lazy_score"] is None for c in comparisons):
        return None
    return not any(is_below(c) for c in comparisons)


def plot(summary: dict[str, Any], cells: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axis = plt.subplots(figsize=(6, 4.2))
    styles = {
        "lazy": ("LazyPPO (defaults, per eps)", "C0", "o-"),
        "repeat": ("PPO, fixed repeat n", "C1", "s--"),
        "repeat_converted": ("PPO, fixed repeat n, LazyPPO's rollout", "C3", "d-."),
    }
    for kind, (label, colour, style) in styles.items():
        rows = sorted((row for row in summary["rows"] if row["kind"] == kind), key=lambda row: row["skip_ratio"])
        if not rows:
            continue
        axis.errorbar(
            [row["skip_ratio"] for row in rows],
            [row["normalised"] for row in rows],
            xerr=[row["skip_ratio_std"] for row in rows],
            yerr=[row["normalised_std"] for row in rows],
            fmt=style,
            color=colour,
            label=label,
            capsize=3,
        )
        for row in rows:
            name = f"eps {row['parameter']}" if kind == "lazy" else f"n={row['parameter']}"
            axis.annotate(
                name, (row["skip_ratio"], row["normalised"]), textcoords="offset points", xytext=(4, -10), fontsize=7
            )
        seeds = [cell for cell in cells if cell["kind"] == kind]
        axis.scatter([c["skip_ratio"] for c in seeds], [c["normalised"] for c in seeds], color=colour, alpha=0.25, s=12)
    tempo = [row for row in summary["rows"] if row["kind"] == "tempo"]
    for row in tempo:
        axis.errorbar(
            [row["skip_ratio"]], [row["normalised"]], xerr=[row["skip_ratio_std"]], yerr=[row["normalised_std"]],
            fmt="^", color="C2", label="TempoDQN (from scratch)", capsize=3,
        )  # fmt: skip
    axis.axhline(1.0, color="grey", linewidth=0.8, linestyle=":")
    axis.set_xlabel("deployed skip ratio")
    axis.set_ylabel("normalised score")
    axis.set_title(f"{summary['task']}: skip/score frontier")
    axis.legend(fontsize=8, loc="lower left")
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def rules_table(cells: list[dict[str, Any]], scores: dict[int, tuple[float, float]]) -> list[str]:
    """
    :return: Markdown lines: per eps, the mean normalised score and deployed skip ratio of the LazyPPO models under
        each ``deterministic_skip`` rule and with sampled skip lengths and actions (cells that recorded them)
    """
    lazy = [cell for cell in cells if cell["kind"] == "lazy" and "rules" in cell]
    if not lazy:
        return []
    rules = list(lazy[0]["rules"])
    lines = [
        "",
        f"The same LazyPPO models deployed with each `deterministic_skip` rule (default: `{lazy[0]['default_rule']}`) and "
        "sampled (`deterministic=False`): mean normalised score / mean deployed skip ratio, seeds in band:",
        "",
        "| eps | seeds | " + " | ".join(f"`{rule}`" for rule in rules) + " | sampled |",
        "|---|---|" + "---|" * (len(rules) + 1),
    ]
    for eps in sorted({cell["eps"] for cell in lazy}):
        group = [cell for cell in lazy if cell["eps"] == eps]
        parts = []
        for results in [[cell["rules"][rule] for cell in group] for rule in rules] + [[cell["sampled"] for cell in group]]:
            values = [normalised(result["score"], *scores[cell["seed"]]) for result, cell in zip(results, group, strict=True)]
            parts.append(
                f"{np.mean(values):.2f} / {np.mean([r['skip_ratio'] for r in results]):.3f}, "
                f"{sum(bool(r['in_band']) for r in results)}/{len(results)}"
            )
        lines.append(f"| {eps} | {len(group)} | " + " | ".join(parts) + " |")
    return lines


def verdict_text(comparisons: list[dict[str, Any]], baseline: str, at: str) -> str:
    """:return: The sentence of the verdict (:func:`at_or_above`) against one baseline (``at`` says what "at" means)"""
    verdict = at_or_above(comparisons)
    if verdict is None:
        return f"LazyPPO's frontier is not comparable with that of {baseline} (no shared skip ratio)."
    if verdict:
        return f"LazyPPO's frontier is at or above that of {baseline} at every skip ratio both reach {at}."
    below = [c for c in comparisons if is_below(c)]
    where = ", ".join(
        f"repeat {c['repeat']} (skip ratio {c['skip_ratio']:.3f}: {c['lazy_score']:.2f} against {c['repeat_score']:.2f})"
        for c in below
    )
    return (
        f"LazyPPO's frontier is below that of {baseline} at {where}, and at or above it at the other skip ratios both "
        f"reach {at}."
    )


def markdown(summary: dict[str, Any], cells: list[dict[str, Any]], scores: dict[int, tuple[float, float]]) -> str:
    task = summary["task"]
    budget = BUDGETS[task]
    settings = FINETUNE_PPO_SETTINGS.get(task)
    ppo_settings = (
        f"the fine-tuning PPO settings `{settings!r}` (PPO settings only; the same for the fixed repeat), "
        if settings
        else "the baseline's PPO settings, "
    )
    lines = [
        f"# Skip/score frontier on {task}",
        "",
        f"From the shipped PPO baseline, {budget} primitive steps of fine-tuning each, with {ppo_settings}"
        "every skip and multiplier knob LazyPPO's default: LazyPPO (`from_ppo(ppo, env, max_skip=9, "
        "target_skip_ratio=eps)`, whose skip entropy coefficient defaults to "
        f"`{from_ppo_skip_ent_coef(0.5)!r}` at every eps here since commit 304e34e, 0 before; deployed "
        "deterministically; the commit "
        "of each cell is in the per-seed table) and PPO with a fixed action repeat n (gamma^n per "
        "decision; its n_steps and batch_size per decision, and, where run, with LazyPPO's rollout and mini-batch at "
        "the same skip ratio); TempoDQN from scratch on rl-zoo's DQN budget. Deterministic "
        f"evaluation on {EVAL_EPISODES} seeded episodes; normalised score (S - S_random) / (S_PPO - S_random), "
        "S_PPO the baseline's score on the same episodes.",
        "",
        "| method | seeds | deployed skip ratio | normalised score (mean +- std, min) | LazyPPO in band |",
        "|---|---|---|---|---|",
    ]
    for row in summary["rows"]:
        name = method_name(row)
        band = f"{row['in_band']}/{len(row['seeds'])}" if row["kind"] == "lazy" else ""
        lines.append(
            f"| {name} | {len(row['seeds'])} | {row['skip_ratio']:.3f} +- {row['skip_ratio_std']:.3f} | "
            f"{row['normalised']:.2f} +- {row['normalised_std']:.2f} ({row['normalised_min']:.2f}) | {band} |"
        )
    lines += rules_table(cells, scores)
    at = '("at": within the larger standard deviation over seeds of the two)'
    verdicts = []
    for kind, baseline in (("repeat", "the fixed repeat"), ("repeat_converted", "the fixed repeat with LazyPPO's rollout")):
        comparisons = [c for c in summary["comparisons"] if c["kind"] == kind]
        if not comparisons:
            continue
        lines += ["", f"Against {baseline}, at its skip ratios (LazyPPO's frontier interpolated between its eps points):", ""]
        for c in comparisons:
            lazy = (
                "outside LazyPPO's range"
                if c["lazy_score"] is None
                else f"LazyPPO {c['lazy_score']:.2f} (noise {c['noise']:.2f})"
            )
            lines.append(
                f"- repeat {c['repeat']} (skip ratio {c['skip_ratio']:.3f}): fixed repeat {c['repeat_score']:.2f}, {lazy}"
            )
        verdicts.append(f"**Verdict against {baseline}:** {verdict_text(comparisons, baseline, at)}")
    lines += [""]
    for verdict in verdicts:
        lines += [verdict, ""]
    lines += [
        "Per seed:",
        "",
        "| method | seed | score | normalised | skip ratio | S_PPO / S_random | train s | commit |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for cell in sorted(cells, key=lambda c: (c["kind"], c.get("eps", c.get("repeat")) or 0, c["seed"])):
        name = method_name(cell)
        ppo_score, random_score = scores[cell["seed"]]
        lines.append(
            f"| {name} | {cell['seed']} | {cell['score']:.1f} | {cell['normalised']:.2f} | {cell['skip_ratio']:.3f} | "
            f"{ppo_score:.1f} / {random_score:.1f} | {cell['train_seconds']:.0f} | {cell['commit']} |"
        )
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=["CartPole-v1", "Acrobot-v1"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--targets", nargs="+", type=float, default=list(TARGETS))
    parser.add_argument("--repeats", nargs="+", type=int, default=list(REPEATS))
    parser.add_argument("--no-tempo", action="store_true", help="leave TempoDQN out")
    parser.add_argument(
        "--converted-repeats",
        action="store_true",
        help="also run the fixed repeats (n > 1) with LazyPPO's rollout and mini-batch at the same skip ratio",
    )
    parser.add_argument("--workers", type=int, default=2, help="cells trained at once (one torch thread each)")
    parser.add_argument("--fresh", action="store_true", help="re-run cells that were kept from an earlier run")
    args = parser.parse_args()
    head = commit()
    jobs = []
    for task in args.tasks:
        for seed in args.seeds:
            base = {"task": task, "seed": seed, "budget": BUDGETS[task], "commit": head}
            jobs += [{**base, "kind": "lazy", "eps": eps} for eps in args.targets]
            jobs += [{**base, "kind": "repeat", "repeat": n} for n in args.repeats]
            if args.converted_repeats:
                jobs += [{**base, "kind": "repeat_converted", "repeat": n} for n in args.repeats if n > 1]
            if not args.no_tempo and has_zoo_dqn(task):
                jobs.append({**base, "kind": "tempo"})
    todo = [job for job in jobs if args.fresh or not cell_path(job).exists()]
    print(f"{len(jobs)} cells, {len(jobs) - len(todo)} kept from earlier runs, {len(todo)} to run", flush=True)
    # the longest cells first, so that the two workers finish together
    todo.sort(key=lambda job: {"lazy": 0, "tempo": 1, "repeat_converted": 2, "repeat": 3}[job["kind"]])
    if args.workers > 1 and len(todo) > 1:
        with multiprocessing.get_context("spawn").Pool(args.workers, maxtasksperchild=1) as pool:
            pool.map(run_job, todo, chunksize=1)
    else:
        for job in todo:
            run_job(job)
    for task in args.tasks:
        # every kept cell of the task (also those of an earlier run with other options, e.g. its TempoDQN cells)
        kept = sorted(CELL_DIR.glob(f"{task.replace('/', '_')}_*_seed*.json"))
        cells = [cell for cell in (json.loads(path.read_text()) for path in kept) if cell["seed"] in args.seeds]
        missing = [cell_path(job).name for job in jobs if job["task"] == task and not cell_path(job).exists()]
        if missing:
            print(f"{task}: cells missing from the table (not run): {missing}", flush=True)
        scores = {seed: baseline_scores(task, seed) for seed in args.seeds}
        summary = summarise(task, cells, scores)
        stem = f"frontier_{task.replace('/', '_').replace('-', '_').lower()}"
        plot(summary, cells, RESULTS_DIR / f"{stem}.png")
        write_results(stem, markdown(summary, cells, scores), {"summary": summary, "cells": cells})
        print(
            f"{task}: frontier {summary['at_or_above']} (LazyPPO's rollout: {summary['at_or_above_converted']}); "
            f"table {stem}.md, plot {stem}.png",
            flush=True,
        )


if __name__ == "__main__":
    main()
