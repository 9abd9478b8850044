"""
Does the constraint hold with the defaults? ``LazyPPO.from_ppo(ppo, env, max_skip=9, target_skip_ratio=eps)`` then
``learn(budget)``, nothing else set, fine-tuned from the shipped rl-zoo PPO baselines (``benchmarks.baselines``), on
the task's rl-zoo ``n_envs``; per (task, eps, seed): the deployed skip ratio and normalised score of each
deterministic skip rule, the sampled policy's, and the multiplier's trajectory.

    python -m benchmarks.constraint_defaults --tasks CartPole-v1 Acrobot-v1 --targets 0.5 0.8 --seeds 0 1 2

``--variant`` fine-tunes with a named set of overrides from ``VARIANTS`` instead of the defaults (exploration of
candidate defaults; the name goes into the result file). The pass band of issue 13: deployed skip ratio in
``[eps - 0.03, eps + 0.10]``; normalised score ``(S - S_random) / (S_PPO - S_random)`` with S_PPO the baseline's
score on the same evaluation episodes.
"""

import argparse
import time
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.utils import LinearSchedule

from benchmarks.baselines import load_baseline, zoo_hyperparameters
from benchmarks.common import env_source, write_results
from sb3_lazyact import LazyPPO, evaluate_lazy_policy, make_lazy_vec_env
from sb3_lazyact.common.wrappers import LAZYACT_INFO_KEY

MAX_SKIP = 9
# Fine-tuning budgets (primitive steps). MinAtar Breakout: a third of its baseline's 3M steps of pre-training; any skipping
# at all first drops its PPO from 14.8 to about 1 (the converted start, or a repeat of 2), and at 300k (commit cf8783a)
# LazyPPO had won back only 0.61 of the score at eps 0.5
BUDGETS = {
    "CartPole-v1": 100_000,
    "Acrobot-v1": 150_000,
    "LunarLander-v3": 200_000,
    "MinAtar/Breakout-v1": 1_000_000,
    "Pendulum-v1": 100_000,
    "MountainCarContinuous-v0": 20_000,
}
EVAL_EPISODES = 10
BAND_BELOW, BAND_ABOVE = 0.03, 0.10
SKIP_RULES = ("mode", "mean", "median", "sample")
# Named sets of overrides: "defaults" is the package's defaults; "previous_defaults" those before the constraint
# issue (heads only, P(k = 0) = 0.99 start, raw advantages, one-sided dual ascent of 0.05 per 100 gradient steps on
# the sampled skip ratio, the mode of pi_k deployed); "faster_skip_head" and "mode_rule" candidate defaults (below)
VARIANTS: dict[str, dict[str, Any]] = {
    "defaults": {},
    "previous_defaults": dict(
        trainable="heads",
        initial_no_skip_prob=0.99,
        lagrangian_scale="none",
        alpha_lr=0.05,
        alpha_kp=0.0,
        alpha_per_rollout=False,
        skip_ratio_tolerance=None,
        alpha_measure="sampled",
        policy_kwargs=dict(deterministic_skip="mode"),
    ),
    # candidate default for from_ppo: the skip head, the one head a conversion does not pre-train, at 5x the rate
    "faster_skip_head": dict(skip_lr_scale=5.0),
    # candidate deploy rule: the mode of pi_k, which the multiplier then measures during training (alpha_measure
    # "deployed"); models trained for the default rounded mean keep more of MinAtar's score under the mode
    "mode_rule": dict(policy_kwargs=dict(deterministic_skip="mode")),
    # candidate deploy rule: the median of pi_k (a quantile, one of the candidates), trained for as mode_rule is.
    # Where pi_k is bimodal it deploys a length of the heavier mode, not the mean's length in between that the policy
    # seldom samples; where the likeliest single length is 0 but most of the mass is on longer ones it skips, where the
    # mode does not (mode_rule deployed under the band on Acrobot at eps 0.5)
    "median_rule": dict(policy_kwargs=dict(deterministic_skip="median")),
    # the same with the calibrated measure: median_rule deployed under the band on Acrobot at eps 0.5 (0.348) while
    # its measure, the median at the training states, read above the band (alpha -1.59)
    "calibrated_median_rule": dict(alpha_measure="calibrated", policy_kwargs=dict(deterministic_skip="median")),
    # candidate measure (LazyMAPPO's default): the deployed ratio at the training states plus its running offset to
    # episodes the deployed policy plays itself, on 10 % of the steps trained
    "calibrated": dict(alpha_measure="calibrated"),
    # the same with the multiplier's band narrowed from [eps, eps + 0.05] to [eps, eps + 0.02]: the calibrated runs
    # deploy what they measure and end in the upper half of the band, where eps 0.8 loses score
    "calibrated_narrow_band": dict(alpha_measure="calibrated", skip_ratio_tolerance=0.02),
    # candidate damping: a quarter of the default integral gain (alpha_lr 2.0 -> 0.5, kp 2.0 kept). The skip ratio
    # integrates alpha (a non-zero alpha moves the skip head every rollout), so the PI loop's damping ratio is about
    # kp sqrt(g) / (2 sqrt(ki)), g the ratio's change per rollout per unit alpha: on Pendulum-v1 (g about 0.2) the
    # defaults swing through the band with a period of about 6 rollouts
    "damped": dict(alpha_lr=0.5),
    # the same damping ratio from a stronger proportional term (kp 2 -> 4, ki 2 -> 1): the proportional term holds the
    # ratio against the reward's drift while the smaller integral builds up
    "damped_strong_p": dict(alpha_kp=4.0, alpha_lr=1.0),
    # both: damped_strong_p kept MinAtar's score but deployed under the band on Acrobot at eps 0.5, where its measure
    # (the deployed rule at the training states) read the ratio higher than the deployed policy's own episodes
    "calibrated_damped_strong_p": dict(alpha_measure="calibrated", alpha_kp=4.0, alpha_lr=1.0),
    # candidate (the "anneal the skip entropy so the sampled policy converges to its mode"): a skip entropy
    # penalty that grows linearly from 0 at the start of learn() to 0.03 at its end. The skip head starts at the
    # maximum-entropy pi_k at the target and, inside the band (alpha near 0), nothing concentrates it: the policy
    # trains on random holds that the deployed policy (one length per state) never takes, and the rules disagree
    # (MinAtar at eps 0.5: mode 0.89, rounded mean 0.69). The median rule concentrated pi_k and kept MinAtar's
    # score, but by forcing one length on every state (CartPole at eps 0.8 fell to the fixed repeat's 0.73); the
    # penalty concentrates pi_k within each state and leaves the length to vary between states
    "skip_entropy_anneal": dict(skip_ent_coef=LinearSchedule(0.0, -0.03, 1.0)),
    # the same to a third of the penalty: skip_entropy_anneal left Pendulum at eps 0.5 under the band on two of five
    # seeds (0.145, 0.222, alpha 1.5-1.8 at the end), its concentrated pi_k slow to follow the multiplier
    "skip_entropy_anneal_weak": dict(skip_ent_coef=LinearSchedule(0.0, -0.01, 1.0)),
    # from_ppo's default before it became skip_entropy_anneal_weak: no skip entropy term (the files named
    # constraint_defaults_* ran on it)
    "no_skip_entropy": dict(skip_ent_coef=0.0),
}


class ConstraintTrace(BaseCallback):
    """Per rollout: primitive steps so far, the rollout's skip ratio and alpha."""

    def __init__(self) -> None:
        super().__init__()
        self.points: list[tuple[int, float, float]] = []
        self._decisions = 0
        self._steps = 0

    def _on_step(self) -> bool:
        for info in self.locals.get("infos", []):
            if LAZYACT_INFO_KEY in info:
                self._decisions += 1
                self._steps += int(info[LAZYACT_INFO_KEY]["steps"])
        return True

    def _on_rollout_end(self) -> None:
        ratio = 1.0 - self._decisions / self._steps if self._steps else 0.0
        self.points.append((int(self.model.num_timesteps), ratio, float(self.model.alpha)))
        self._decisions = self._steps = 0


def eval_env(task: str, seed: int) -> Any:
    return make_vec_env(env_source(task), n_envs=1, seed=10_000 + seed)


def normalised(score: float, ppo_score: float, random_score: float) -> float:
    return (score - random_score) / (ppo_score - random_score)


def run_cell(
    task: str, eps: float, seed: int, variant: str, budget: int, ppo_settings: dict[str, Any] | None = None
) -> dict[str, Any]:
    """
    Fine-tune one (task, eps, seed) and evaluate it.

    :param ppo_settings: PPO hyperparameters of the fine-tuning (n_steps, batch_size, learning_rate, ...) that
        replace those ``from_ppo`` inherits; the variant's overrides apply on top
    """
    th.set_num_threads(1)
    hyperparameters = zoo_hyperparameters(task)
    ppo, record = load_baseline(task, seed=0)
    env = make_lazy_vec_env(
        env_source(task), n_envs=int(hyperparameters.get("n_envs", 1)), max_skip=MAX_SKIP, gamma=float(ppo.gamma), seed=seed
    )
    model = LazyPPO.from_ppo(
        ppo, env, max_skip=MAX_SKIP, target_skip_ratio=eps, seed=seed, **{**(ppo_settings or {}), **VARIANTS[variant]}
    )
    trace = ConstraintTrace()
    start = time.perf_counter()
    model.learn(budget, callback=trace)
    seconds = time.perf_counter() - start
    ppo_eval = evaluate_lazy_policy(ppo, eval_env(task, seed), n_eval_episodes=EVAL_EPISODES, count_flops=False)
    random_score = float(record["random_score"])
    cell: dict[str, Any] = {
        "task": task,
        "eps": eps,
        "seed": seed,
        "variant": variant,
        "budget": budget,
        "train_seconds": seconds,
        "ppo_score": ppo_eval["mean_reward"],
        "random_score": random_score,
        "alpha": float(model.alpha),
        "trace": trace.points,
        "deployed": {},
    }
    original_rule = model.policy.deterministic_skip
    for rule in SKIP_RULES:
        model.policy.deterministic_skip = rule
        result = evaluate_lazy_policy(model, eval_env(task, seed), n_eval_episodes=EVAL_EPISODES, count_flops=False)
        cell["deployed"][rule] = _summary(result, ppo_eval["mean_reward"], random_score, eps)
    model.policy.deterministic_skip = original_rule
    sampled = evaluate_lazy_policy(
        model, eval_env(task, seed), n_eval_episodes=EVAL_EPISODES, deterministic=False, count_flops=False
    )
    cell["sampled"] = _summary(sampled, ppo_eval["mean_reward"], random_score, eps)
    cell["default_rule"] = original_rule
    return cell


def _summary(result: dict[str, Any], ppo_score: float, random_score: float, eps: float) -> dict[str, Any]:
    ratio = float(result["skip_ratio"])
    return {
        "score": float(result["mean_reward"]),
        "skip_ratio": ratio,
        "normalised": normalised(float(result["mean_reward"]), ppo_score, random_score),
        "in_band": bool(eps - BAND_BELOW <= ratio <= eps + BAND_ABOVE),
    }


def markdown(cells: list[dict[str, Any]], variant: str) -> str:
    lines = [
        f"# Constraint with `{variant}`: deployed skip ratio and normalised score",
        "",
        f"`LazyPPO.from_ppo(ppo, env, max_skip={MAX_SKIP}, target_skip_ratio=eps, **{VARIANTS[variant]})`, fine-tuned "
        "from the shipped PPO baseline (seed 0 checkpoint) on the task's rl-zoo n_envs; evaluation on "
        f"{EVAL_EPISODES} seeded episodes. Band: [eps - {BAND_BELOW}, eps + {BAND_ABOVE}]. The default rule is the "
        "policy's `deterministic_skip`.",
        "",
        "| task | eps | seed | alpha | " + " | ".join(f"{rule}: SR / norm" for rule in SKIP_RULES) + " | sampled: SR / norm |",
        "|---|---|---|---|" + "---|" * (len(SKIP_RULES) + 1),
    ]
    for cell in cells:
        parts = []
        for summary in [cell["deployed"][rule] for rule in SKIP_RULES] + [cell["sampled"]]:
            mark = "" if summary["in_band"] else " ✗"
            parts.append(f"{summary['skip_ratio']:.3f}{mark} / {summary['normalised']:.2f}")
        lines.append(f"| {cell['task']} | {cell['eps']} | {cell['seed']} | {cell['alpha']:.2f} | " + " | ".join(parts) + " |")
    lines += ["", "Summary (default rule):", ""]
    for task in sorted({cell["task"] for cell in cells}):
        for eps in sorted({cell["eps"] for cell in cells if cell["task"] == task}):
            group = [cell for cell in cells if cell["task"] == task and cell["eps"] == eps]
            deployed = [cell["deployed"][cell["default_rule"]] for cell in group]
            lines.append(
                f"- {task} eps {eps}: {sum(d['in_band'] for d in deployed)}/{len(group)} seeds in band, skip ratio "
                f"{np.mean([d['skip_ratio'] for d in deployed]):.3f}, normalised score "
                f"{np.mean([d['normalised'] for d in deployed]):.2f} (min {min(d['normalised'] for d in deployed):.2f})"
            )
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=["CartPole-v1", "Acrobot-v1"])
    parser.add_argument("--targets", nargs="+", type=float, default=[0.5, 0.8])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--variant", default="defaults", choices=sorted(VARIANTS))
    parser.add_argument("--budget-scale", type=float, default=1.0)
    parser.add_argument("--name", default=None, help="result file stem (default constraint_<variant>)")
    parser.add_argument(
        "--frontier-settings",
        action="store_true",
        help="fine-tune with the frontier's per-task PPO settings (benchmarks.frontier.FINETUNE_PPO_SETTINGS: CartPole's "
        "quickstart recipe), so that the cells compare with the frontier's LazyPPO cells",
    )
    args = parser.parse_args()
    ppo_settings: dict[str, dict[str, Any]] = {}
    if args.frontier_settings:
        from benchmarks.frontier import FINETUNE_PPO_SETTINGS  # frontier imports this module

        ppo_settings = FINETUNE_PPO_SETTINGS
    cells = []
    for task in args.tasks:
        for eps in args.targets:
            for seed in args.seeds:
                budget = int(BUDGETS[task] * args.budget_scale)
                cell = run_cell(task, eps, seed, args.variant, budget, ppo_settings=ppo_settings.get(task))
                rules = ", ".join(
                    f"{rule} {summary['skip_ratio']:.3f} / {summary['normalised']:.2f}"
                    for rule, summary in [*cell["deployed"].items(), ("sampled", cell["sampled"])]
                )
                print(
                    f"{task} eps {eps} seed {seed} (default {cell['default_rule']}): {rules}; alpha {cell['alpha']:.2f} "
                    f"({cell['train_seconds']:.0f} s)",
                    flush=True,
                )
                points = cell["trace"]
                every = max(1, len(points) // 10)
                print(
                    "  trace (steps, rollout skip ratio, alpha): "
                    + " ".join(f"({step}, {ratio:.2f}, {alpha:.2f})" for step, ratio, alpha in points[every - 1 :: every]),
                    flush=True,
                )
                cells.append(cell)
    write_results(args.name or f"constraint_{args.variant}", markdown(cells, args.variant), {"cells": cells})


if __name__ == "__main__":
    main()
