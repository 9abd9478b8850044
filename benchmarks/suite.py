"""
The benchmark suite: our analogues of the LazyAct paper's Tables 4-7 and Figs 3-9, with two profiles.

Single-agent (Table 4 analogue), per task and seed, all budgets in primitive steps:

- ``PPO (P)``: SB3 PPO pre-trained for P steps without skipping (rl-zoo's hyperparameters);
- ``PPO (P+F)``: the same PPO trained F steps more (``learn(F, reset_num_timesteps=False)``), the combined budget;
- ``LazyPPO eps`` for each skip target: ``LazyPPO.from_ppo`` of ``PPO (P)``, fine-tuned F steps (P + F in all);
- ``TempoDQN (P+F)``: the TempoRL baseline trained P + F steps from scratch (rl-zoo's DQN hyperparameters).

Every model is evaluated deterministically on the raw env with ``evaluate_lazy_policy`` (seeded resets, one torch
thread, side by side in one process): score, skip ratio, inferences, FLOPs (``torch.utils.flop_counter``) and
inference seconds, which give the Tables 6 and 7 analogues (LazyPPO / PPO (P+F), per primitive step). Training
throughput is LazyPPO's primitive steps per second over PPO's during the same F steps of the same process.
Curves (Figs 3-8 analogues): training episode return, skip ratio and alpha against primitive steps, per task.

Multi-agent (Table 5 analogue): ``benchmarks.mappo_benchmark`` (MAPPO against LazyMAPPO at eps 0.2 and 0.4,
fine-tuned from MAPPO's half-budget snapshot, same budget; the paper profile also trains LazyMAPPO from scratch) on
simple_spread_v3 with 3 and with 5 agents, plus its decision grid (Fig 9).

TempoDQN is trained with fused Adam (``optimizer_kwargs=dict(fused=True)``, the same update as SB3's default Adam
in one kernel), about 20 % faster per step on CPU.

    python -m benchmarks.suite --profile quick --jobs 2    # about 45 minutes on 2 cores
    python -m benchmarks.suite --profile paper --jobs 16   # bigger machines: longer budgets, the six Atari games

Writes ``results/suite_<profile>.md`` / ``.json`` and PNGs; ``--profile quick`` also updates the README's table.
"""

import argparse
import json
import multiprocessing
import tempfile
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_atari_env, make_vec_env
from stable_baselines3.common.vec_env import VecEnv, VecFrameStack

from benchmarks import mappo_benchmark
from benchmarks.baselines import NOT_IN_ZOO, ppo_arguments
from benchmarks.common import (
    MINATAR_MAX_EPISODE_STEPS,
    RESULTS_DIR,
    minatar_cnn_policy_kwargs,
    per_step_ratio,
    update_readme,
    write_results,
)
from benchmarks.tempo_cartpole import ZOO_CARTPOLE_DQN
from sb3_lazyact import LazyPPO, TempoDQN, evaluate_lazy_policy, make_lazy_atari_env, make_lazy_vec_env
from sb3_lazyact.quickstart import FINETUNE_KWARGS as CARTPOLE_FINETUNE_KWARGS
from sb3_lazyact.quickstart import PRETRAIN_KWARGS as CARTPOLE_PRETRAIN_KWARGS

TARGETS = (0.7, 0.8)
MAX_SKIP = 9
# Fine-tuning recipe of the tasks other than CartPole: the first CartPole recipe's choices (before the current one
# of sb3_lazyact.quickstart) at each task's rollout size
GENERIC_FINETUNE_KWARGS: dict[str, Any] = dict(
    batch_size=256,
    n_epochs=4,
    learning_rate=1e-3,
    skip_lr_scale=5.0,
    alpha_lr=0.5,
    alpha_update_interval=100,
    skip_ent_coef=0.01,
    ent_coef=0.0,
    trainable="all",
    initial_no_skip_prob=0.98,
    policy_kwargs=dict(condition_action_on_skip=False),
)
# rl-zoo's DQN hyperparameters (Acrobot-v1 and LunarLander-v3 share them), one gradient step per 4 primitive steps
ZOO_DQN = dict(
    learning_rate=6.3e-4,
    batch_size=128,
    buffer_size=50_000,
    learning_starts=0,
    gamma=0.99,
    target_update_interval=250,
    train_freq=4,
    gradient_steps=1,
    exploration_fraction=0.12,
    exploration_final_eps=0.1,
    policy_kwargs=dict(net_arch=[256, 256]),
)
MINATAR_CNN = minatar_cnn_policy_kwargs()

TASKS: dict[str, dict[str, Any]] = {
    "CartPole-v1": dict(
        n_envs=8,
        ppo_kwargs=CARTPOLE_PRETRAIN_KWARGS,
        lazy_kwargs=CARTPOLE_FINETUNE_KWARGS,
        dqn_kwargs=ZOO_CARTPOLE_DQN,
    ),
    "Acrobot-v1": dict(
        n_envs=16,
        ppo_kwargs=dict(n_steps=256, gae_lambda=0.94, gamma=0.99, n_epochs=4, ent_coef=0.0),
        lazy_kwargs=dict(GENERIC_FINETUNE_KWARGS, n_steps=64),
        dqn_kwargs=ZOO_DQN,
    ),
    "LunarLander-v3": dict(
        n_envs=16,
        ppo_kwargs=dict(n_steps=1024, batch_size=64, gae_lambda=0.98, gamma=0.999, n_epochs=4, ent_coef=0.01),
        lazy_kwargs=dict(GENERIC_FINETUNE_KWARGS, n_steps=256, ent_coef=0.01, initial_alpha=1.0, alpha_lr=2.0),
        dqn_kwargs=ZOO_DQN,
    ),
    "MinAtar/Breakout-v1": dict(
        n_envs=int(NOT_IN_ZOO["MinAtar/Breakout-v1"]["n_envs"]),
        env_kwargs=dict(max_episode_steps=MINATAR_MAX_EPISODE_STEPS),  # MinAtar has no time limit
        # the shipped baseline's settings (benchmarks.baselines: rl-zoo has no MinAtar entry)
        ppo_kwargs=ppo_arguments(NOT_IN_ZOO["MinAtar/Breakout-v1"]),
        lazy_kwargs=dict(GENERIC_FINETUNE_KWARGS, n_steps=128, learning_rate=2.5e-4, ent_coef=0.01),
        dqn_kwargs=dict(
            ZOO_DQN, learning_rate=1e-4, batch_size=32, buffer_size=100_000, learning_starts=5_000, policy_kwargs=MINATAR_CNN
        ),
    ),
}
ATARI_GAMES = ("Alien", "BankHeist", "BeamRider", "Breakout", "Pong", "Riverraid")
ATARI_TASK: dict[str, Any] = dict(
    n_envs=8,
    atari=True,
    # rl-zoo's Atari PPO hyperparameters (its linear schedules replaced by constants)
    ppo_kwargs=dict(n_steps=128, n_epochs=4, batch_size=256, learning_rate=2.5e-4, clip_range=0.1, vf_coef=0.5, ent_coef=0.01),
    lazy_kwargs=dict(GENERIC_FINETUNE_KWARGS, n_steps=128, learning_rate=2.5e-4, ent_coef=0.01),
    # rl-zoo's Atari DQN hyperparameters
    dqn_kwargs=dict(
        learning_rate=1e-4,
        buffer_size=100_000,
        learning_starts=100_000,
        batch_size=32,
        target_update_interval=1000,
        train_freq=4,
        gradient_steps=1,
        exploration_fraction=0.1,
        exploration_final_eps=0.01,
        optimize_memory_usage=False,
    ),
)
for _game in ATARI_GAMES:
    TASKS[f"{_game}NoFrameskip-v4"] = ATARI_TASK

PROFILES: dict[str, dict[str, Any]] = {
    "quick": dict(
        seeds=[0, 1, 2],
        episodes=10,
        # task: (P, F), primitive steps
        # CartPole's PPO reaches 500 within 50k steps, so its P is halved (which also shortens its TempoDQN run)
        budgets={
            "CartPole-v1": (50_000, 100_000),
            "Acrobot-v1": (100_000, 100_000),
            "LunarLander-v3": (250_000, 100_000),
            "MinAtar/Breakout-v1": (250_000, 100_000),
        },
        # TempoDQN trains at 2-3 ms per primitive step here (rl-zoo's DQN settings make 0.25-0.5 gradient steps per
        # primitive step, on two Q-networks), so the quick profile runs it on the two shortest tasks only
        tempo_tasks=["CartPole-v1", "Acrobot-v1"],
        curve_every=10_000,
        # fine-tuned LazyMAPPO only (the from-scratch variant doubles the multi-agent time; the paper profile has it)
        mappo=[
            dict(agents=3, seeds=[0, 1, 2], timesteps=150_000, scratch=False),
            dict(agents=5, seeds=[0], timesteps=100_000, scratch=False),
        ],
    ),
    "paper": dict(
        seeds=[0, 1, 2],
        episodes=30,
        budgets={
            "CartPole-v1": (100_000, 100_000),
            "Acrobot-v1": (500_000, 500_000),
            "LunarLander-v3": (1_000_000, 500_000),
            "MinAtar/Breakout-v1": (3_000_000, 1_000_000),
            **{f"{game}NoFrameskip-v4": (10_000_000, 2_000_000) for game in ATARI_GAMES},
        },
        tempo_tasks=None,  # all
        curve_every=100_000,
        mappo=[
            dict(agents=3, seeds=[0, 1, 2], timesteps=2_000_000, scratch=True),
            dict(agents=5, seeds=[0, 1, 2], timesteps=2_000_000, scratch=True),
        ],
    ),
}


def register_task_envs(task: str) -> None:
    """Register the gymnasium ids of ``task``'s package, once: MinAtar's, or ale-py's for the Atari games."""
    if task.startswith("MinAtar/") and task not in gym.registry:
        from minatar.gym import register_envs

        register_envs()
    if TASKS[task].get("atari") and task not in gym.registry:
        import ale_py

        gym.register_envs(ale_py)


def train_env(task: str, seed: int, lazy: bool, gamma: float = 0.99, n_envs: int | None = None) -> VecEnv:
    """
    :param n_envs: Number of envs (default: the task's)
    :return: The training VecEnv of a task: plain for PPO and TempoDQN, LazyAct-wrapped (Monitor inside) for LazyPPO
    """
    config = TASKS[task]
    n_envs = n_envs or config["n_envs"]
    if config.get("atari"):
        if lazy:
            return make_lazy_atari_env(task, n_envs=n_envs, max_skip=MAX_SKIP, gamma=gamma, seed=seed)
        return VecFrameStack(make_atari_env(task, n_envs=n_envs, seed=seed), n_stack=4)
    kwargs = config.get("env_kwargs", {})
    if lazy:
        return make_lazy_vec_env(task, n_envs=n_envs, max_skip=MAX_SKIP, gamma=gamma, seed=seed, env_kwargs=kwargs)
    return make_vec_env(task, n_envs=n_envs, seed=seed, env_kwargs=kwargs)


def eval_env(task: str, seed: int) -> VecEnv:
    """:return: The raw evaluation env (Monitor statistics, seeded resets from ``1000 + seed``)"""
    config = TASKS[task]
    if config.get("atari"):
        return VecFrameStack(make_atari_env(task, n_envs=1, seed=1000 + seed), n_stack=4)
    return make_vec_env(task, n_envs=1, seed=1000 + seed, env_kwargs=config.get("env_kwargs", {}))


class CurveCallback(BaseCallback):
    """
    Every ``every`` primitive steps record the mean training episode return (SB3's ``ep_info_buffer``: primitive
    steps and raw rewards, also for LazyPPO, whose Monitor sits inside the LazyActWrapper), the skip ratio of the
    decisions since the previous point and alpha (0 for models without one).

    :param every: Primitive steps between points
    :param offset: Added to the x values (steps the model was trained for before)
    """

    def __init__(self, every: int, offset: int = 0) -> None:
        super().__init__()
        self.every = every
        self.offset = offset
        self.points: list[dict[str, float]] = []
        self._last_steps = 0
        self._last_decisions = 0

    def _on_training_start(self) -> None:
        self._last_steps = self.model.num_timesteps
        self._last_decisions = self._decisions()

    def _decisions(self) -> int:
        return int(getattr(self.model, "num_decisions", self.model.num_timesteps))

    def _on_step(self) -> bool:
        if self.model.num_timesteps - self._last_steps >= self.every:
            steps, decisions = self.model.num_timesteps, self._decisions()
            returns = [info["r"] for info in self.model.ep_info_buffer]
            self.points.append(
                dict(
                    timesteps=self.offset + steps,
                    train_return=float(np.mean(returns)) if returns else float("nan"),
                    train_skip_ratio=1.0 - (decisions - self._last_decisions) / (steps - self._last_steps),
                    alpha=float(getattr(self.model, "alpha", 0.0)),
                )
            )
            self._last_steps, self._last_decisions = steps, decisions
        return True


def evaluate(model: Any, task: str, seed: int, episodes: int) -> dict[str, Any]:
    """:return: The deterministic evaluation of ``model`` (``evaluate_lazy_policy``'s keys)"""
    result = evaluate_lazy_policy(model, eval_env(task, seed), n_eval_episodes=episodes, return_episode_rewards=True)
    result["inferences_per_step"] = result["inferences"] / result["steps"]
    return result


def run_single_agent(job: dict[str, Any]) -> dict[str, Any]:
    """
    Train and evaluate every single-agent model of one task and seed.

    :param job: ``task``, ``seed``, ``pretrain``, ``finetune``, ``episodes``, ``curve_every``
    :return: ``rows`` (one per model), ``curves`` (per model) and ``throughput``
    """
    th.set_num_threads(1)
    task, seed, pretrain, finetune = job["task"], job["seed"], job["pretrain"], job["finetune"]
    register_task_envs(task)
    config = TASKS[task]
    rows, curves, seconds = [], {}, {}

    def add(name: str, target: float | None, model: Any, curve: CurveCallback, train_seconds: float) -> None:
        start = time.perf_counter()
        result = evaluate(model, task, seed, job["episodes"])
        timing = dict(train_seconds=train_seconds, eval_seconds=time.perf_counter() - start)
        alpha = float(getattr(model, "alpha", 0.0))
        rows.append(dict(task=task, seed=seed, model=name, target=target, alpha=alpha, **timing, **result))
        curves[name] = curve.points
        print(
            f"{task} seed {seed} {name}: return {result['mean_reward']:.1f}, SR {result['skip_ratio']:.3f}, "
            f"train {train_seconds:.0f} s, evaluation {timing['eval_seconds']:.0f} s",
            flush=True,
        )

    ppo_curve = CurveCallback(job["curve_every"])
    policy = "CnnPolicy" if config.get("atari") else "MlpPolicy"
    start = time.perf_counter()
    ppo = PPO(policy, train_env(task, seed, lazy=False), seed=seed, **config["ppo_kwargs"]).learn(pretrain, callback=ppo_curve)
    pretrain_seconds = time.perf_counter() - start
    add("PPO (P)", None, ppo, ppo_curve, pretrain_seconds)
    with tempfile.TemporaryDirectory() as folder:
        snapshot = Path(folder) / "ppo.zip"
        ppo.save(snapshot)
        for target in job["targets"]:
            pretrained = PPO.load(snapshot, device="cpu")
            lazy = LazyPPO.from_ppo(
                pretrained,
                env=train_env(task, seed, lazy=True, gamma=pretrained.gamma),
                max_skip=MAX_SKIP,
                target_skip_ratio=target,
                seed=seed,
                **config["lazy_kwargs"],
            )
            lazy_curve = CurveCallback(job["curve_every"], offset=pretrain)
            start = time.perf_counter()
            lazy.learn(finetune, callback=lazy_curve)
            seconds[f"LazyPPO {target}"] = (time.perf_counter() - start, lazy.num_timesteps)
            add(f"LazyPPO {target}", target, lazy, lazy_curve, seconds[f"LazyPPO {target}"][0])
    start, steps_before = time.perf_counter(), ppo.num_timesteps
    ppo_curve_more = CurveCallback(job["curve_every"])
    ppo.learn(finetune, callback=ppo_curve_more, reset_num_timesteps=False)
    seconds["PPO F"] = (time.perf_counter() - start, ppo.num_timesteps - steps_before)
    ppo_curve.points += ppo_curve_more.points
    add("PPO (P+F)", None, ppo, ppo_curve, pretrain_seconds + seconds["PPO F"][0])
    if job["tempo"]:
        # one env, as rl-zoo's DQN hyperparameters assume
        tempo_env = train_env(task, seed, lazy=False, n_envs=1)
        dqn_kwargs = dict(config["dqn_kwargs"])
        dqn_kwargs["policy_kwargs"] = dict(dqn_kwargs.get("policy_kwargs", {}), optimizer_kwargs=dict(fused=True))
        tempo = TempoDQN(policy, tempo_env, skip_dim=MAX_SKIP + 1, seed=seed, **dqn_kwargs)
        tempo_curve = CurveCallback(job["curve_every"])
        start = time.perf_counter()
        tempo.learn(pretrain + finetune, callback=tempo_curve)
        add("TempoDQN (P+F)", None, tempo, tempo_curve, time.perf_counter() - start)
    ppo_rate = seconds["PPO F"][1] / seconds["PPO F"][0]
    throughput = {
        name: (steps / elapsed) / ppo_rate for name, (elapsed, steps) in seconds.items() if name.startswith("LazyPPO")
    }
    return dict(kind="single", task=task, seed=seed, rows=rows, curves=curves, throughput=throughput)


# Rough CPU seconds per primitive step of PPO + LazyPPO training, and of TempoDQN (2e-3), for the job order only
COST_PER_STEP = {"CartPole-v1": 5e-4, "Acrobot-v1": 6e-4, "LunarLander-v3": 8e-4, "MinAtar/Breakout-v1": 7e-4}


def job_cost(job: dict[str, Any]) -> float:
    """:return: An estimate of a job's CPU seconds, to start the longest jobs first"""
    if job["kind"] == "multi":
        # MAPPO, then per target a fine-tuning of half the budget, and a from-scratch run if asked for
        runs = 1 + len(job["targets"]) * (0.5 + (1.0 if job["scratch"] else 0.0))
        return runs * job["timesteps"] * job["agents"] / 3 / 1800
    tempo = 2e-3 * (job["pretrain"] + job["finetune"]) if job["tempo"] else 0.0
    return (job["pretrain"] + job["finetune"]) * COST_PER_STEP.get(job["task"], 5e-3) + tempo


def job_key(job: dict[str, Any]) -> str:
    """:return: A file name that identifies a job and its settings"""
    if job["kind"] == "multi":
        return f"multi_N{job['agents']}_seed{job['seed']}_{job['timesteps']}{'' if job['scratch'] else '_ft'}"
    tempo = "_tempo_fused" if job["tempo"] else ""
    return f"{job['task'].replace('/', '_')}_seed{job['seed']}_{job['pretrain']}_{job['finetune']}{tempo}"


def run_job(job: dict[str, Any]) -> dict[str, Any]:
    """Run one unit of work (a single-agent task and seed, or a multi-agent seed); ``job_seconds`` is its wall time."""
    start = time.perf_counter()
    if job["kind"] == "single":
        result = run_single_agent(job)
    else:
        result = dict(kind="multi", agents=job["agents"], seed=job["seed"], **mappo_benchmark.run_seed(job))
    result["job_seconds"] = time.perf_counter() - start
    return result


# ---------------------------------------------------------------------------------------------------- reporting
SINGLE_MODELS = ("PPO (P)", "PPO (P+F)", "TempoDQN (P+F)", *(f"LazyPPO {t}" for t in TARGETS))
TOLERANCE = 0.05  # "within 5 % of the baseline's score"


def relative(score: float, baseline: float) -> float:
    """:return: ``(score - baseline) / |baseline|`` (+ is better)"""
    return (score - baseline) / max(abs(baseline), 1e-8)


def verdict(score: float, baseline: float) -> str:
    """:return: ``beats``, ``matches`` (within 5 %) or ``loses to``"""
    change = relative(score, baseline)
    return "matches" if abs(change) <= TOLERANCE else ("beats" if change > 0 else "loses to")


def group_rows(rows: list[dict[str, Any]]) -> dict[tuple[str, str], list[dict[str, Any]]]:
    """:return: Rows by (task, model)"""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for row in rows:
        groups.setdefault((row["task"], row["model"]), []).append(row)
    return groups


def mean(rows: list[dict[str, Any]], key: str) -> float:
    """:return: Mean of ``key`` over rows"""
    return float(np.mean([row[key] for row in rows]))


def single_agent_tables(
    rows: list[dict[str, Any]], throughput: dict[str, list[float]], budgets: dict[str, tuple[int, int]]
) -> list[str]:
    """:return: Table 4 (scores), Tables 6-7 (inferences, FLOPs, time) and the throughput table, in markdown"""
    groups = group_rows(rows)
    tasks = [task for task in budgets if any(key[0] == task for key in groups)]
    lines = [
        "### Scores (Table 4 analogue)",
        "",
        "Deterministic evaluation; mean +- std over seeds of each model's mean return, (deterministic skip ratio); "
        "`-`: not run in this profile (the quick profile runs TempoDQN on CartPole and Acrobot only).",
        "",
        "| task | P + F | " + " | ".join(SINGLE_MODELS) + " |",
        "|---|---|" + "---|" * len(SINGLE_MODELS),
    ]
    for task in tasks:
        cells = []
        for model in SINGLE_MODELS:
            group = groups.get((task, model), [])
            if not group:
                cells.append("-")
                continue
            scores = [row["mean_reward"] for row in group]
            cells.append(f"{np.mean(scores):.1f} +- {np.std(scores):.1f} ({mean(group, 'skip_ratio'):.2f})")
        pretrain, finetune = budgets[task]
        lines.append(f"| {task} | {pretrain // 1000}k + {finetune // 1000}k | " + " | ".join(cells) + " |")
    lines += [
        "",
        "### Inferences, FLOPs and time (Tables 6 and 7 analogues)",
        "",
        "Per primitive step of the deterministic evaluation, relative to PPO (P+F) measured in the same process "
        "(`evaluate_lazy_policy`: FLOPs by `torch.utils.flop_counter`, time inside the network forward, 1 torch thread); "
        "mean over seeds.",
        "",
        "| task | model | fewer inferences | FLOPs ratio | inference time ratio | score vs PPO (P+F) |",
        "|---|---|---|---|---|---|",
    ]
    for task in tasks:
        ppo = groups[(task, "PPO (P+F)")]
        for model in ("TempoDQN (P+F)", *(f"LazyPPO {t}" for t in TARGETS)):
            group = groups.get((task, model), [])
            if not group:
                continue
            by_seed = {row["seed"]: row for row in ppo}
            flops = [per_step_ratio(row, by_seed[row["seed"]], "flops") for row in group]
            times = [per_step_ratio(row, by_seed[row["seed"]], "inference_seconds") for row in group]
            saved = 1.0 - mean(group, "inferences_per_step")
            score = relative(mean(group, "mean_reward"), mean(ppo, "mean_reward"))
            lines.append(f"| {task} | {model} | {saved:.1%} | {np.mean(flops):.3f} | {np.mean(times):.3f} | {score:+.1%} |")
    lines += [
        "",
        "### Training throughput",
        "",
        "LazyPPO's primitive steps per second over PPO's, both training F steps on the same env in the same process "
        "(mean over seeds and targets).",
        "",
        "| task | LazyPPO / PPO steps per second |",
        "|---|---|",
    ]
    for task in tasks:
        lines.append(f"| {task} | {np.mean(throughput[task]):.2f} |")
    return lines


def single_agent_verdicts(rows: list[dict[str, Any]]) -> list[str]:
    """:return: Where LazyPPO beats, matches or loses to each baseline, and whether the paper's aim is reached"""
    groups = group_rows(rows)
    lines = []
    for (task, model), group in groups.items():
        if not model.startswith("LazyPPO"):
            continue
        score, saved = mean(group, "mean_reward"), 1.0 - mean(group, "inferences_per_step")
        parts = []
        for baseline in ("PPO (P)", "PPO (P+F)", "TempoDQN (P+F)"):
            if (task, baseline) not in groups:
                parts.append(f"no {baseline} in this profile")
                continue
            other = mean(groups[(task, baseline)], "mean_reward")
            parts.append(f"{verdict(score, other)} {baseline} ({score:.1f} vs {other:.1f}, {relative(score, other):+.1%})")
        ppo_score = mean(groups[(task, "PPO (P+F)")], "mean_reward")
        reached = saved >= 0.8 and relative(score, ppo_score) >= -TOLERANCE
        aim = "reached" if reached else "not reached"
        lines.append(
            f"- {task}, {model}: {'; '.join(parts)}. {saved:.1%} fewer inferences than PPO; the aim (>= 80 % fewer, "
            f"score within 5 % of PPO (P+F) or better) is {aim}."
        )
    return lines


def multi_agent_verdicts(rows: list[dict[str, Any]], agents: int) -> list[str]:
    """:return: Where LazyMAPPO beats, matches or loses to MAPPO, and whether the aim (>= 40 % fewer) is reached"""
    groups: dict[tuple[str, float], list[dict[str, Any]]] = {}
    for row in rows:
        groups.setdefault((row["model"], row["target"]), []).append(row)
    baseline = mean(groups[("MAPPO", 0.0)], "det_return")
    lines = []
    for (model, target), group in groups.items():
        if model == "MAPPO":
            continue
        score, saved = mean(group, "det_return"), 1.0 - mean(group, "det_inferences_per_agent_step")
        reached = saved >= 0.4 and relative(score, baseline) >= -TOLERANCE
        lines.append(
            f"- simple_spread N={agents}, {model} eps {target}: {verdict(score, baseline)} MAPPO ({score:.2f} vs "
            f"{baseline:.2f}, {relative(score, baseline):+.1%}), {saved:.1%} fewer inferences; the aim (>= 40 % fewer, "
            f"score within 5 % or better) is {'reached' if reached else 'not reached'}."
        )
    return lines


def plot_single_agent_curves(task: str, results: list[dict[str, Any]], path: Path) -> None:
    """Plot return, skip ratio and alpha against primitive steps, mean over seeds, for every model of a task."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(1, 3, figsize=(15, 4))
    for model in SINGLE_MODELS:
        if model == "PPO (P)":
            continue
        key = "PPO (P)" if model == "PPO (P+F)" else model
        curves = [result["curves"][key] for result in results if result["task"] == task and key in result["curves"]]
        length = min((len(curve) for curve in curves), default=0)
        if length == 0:
            continue
        steps = [point["timesteps"] for point in curves[0][:length]]
        for axis, key in zip(axes, ("train_return", "train_skip_ratio", "alpha"), strict=True):
            values = np.nanmean([[point[key] for point in curve[:length]] for curve in curves], axis=0)
            axis.plot(steps, values, label=model.replace(" (P+F)", ""))
    for axis, label in zip(axes, ("training episode return", "training skip ratio", "alpha"), strict=True):
        axis.set_xlabel("primitive steps")
        axis.set_ylabel(label)
    axes[0].legend(fontsize=7)
    figure.suptitle(f"{task}: mean over seeds (LazyPPO starts from PPO at P)")
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def task_coverage(tasks: list[str], profile_tasks: list[str]) -> list[str]:
    """:return: Report lines that name the profile's single-agent tasks left out (``--tasks``), if any"""
    left_out = [task for task in profile_tasks if task not in tasks]
    if not left_out:
        return []
    return [f"**Partial report:** single-agent tasks {tasks} only; the profile's {left_out} were left out (`--tasks`).", ""]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--profile", choices=list(PROFILES), default="quick")
    parser.add_argument("--jobs", type=int, default=2, help="parallel worker processes")
    parser.add_argument("--tasks", nargs="*", default=None, help="single-agent tasks (default: the profile's)")
    parser.add_argument("--seeds", type=int, nargs="*", default=None, help="seeds (default: the profile's)")
    parser.add_argument("--scale", type=float, default=1.0, help="factor on every budget (smoke runs)")
    parser.add_argument("--no-mappo", action="store_true", help="leave out the multi-agent part")
    parser.add_argument("--name", default=None, help="base name of the result files (default suite_<profile>)")
    parser.add_argument("--report-only", action="store_true", help="only rewrite the report from the cached jobs")
    args = parser.parse_args()
    profile = PROFILES[args.profile]
    name = args.name or f"suite_{args.profile}"
    seeds = args.seeds if args.seeds is not None else profile["seeds"]
    budgets = {
        task: (int(p * args.scale), int(f * args.scale))
        for task, (p, f) in profile["budgets"].items()
        if args.tasks is None or task in args.tasks
    }
    curve_every = max(1, int(profile["curve_every"] * args.scale))
    jobs: list[dict[str, Any]] = [
        dict(
            kind="single",
            task=task,
            seed=seed,
            pretrain=p,
            finetune=f,
            targets=TARGETS,
            episodes=profile["episodes"],
            curve_every=curve_every,
            tempo=profile["tempo_tasks"] is None or task in profile["tempo_tasks"],
        )
        for task, (p, f) in budgets.items()
        for seed in seeds
    ]
    mappo_configs = [] if args.no_mappo else profile["mappo"]
    for config in mappo_configs:
        for seed in config["seeds"] if args.seeds is None else seeds:
            jobs.append(
                dict(
                    kind="multi",
                    agents=config["agents"],
                    seed=seed,
                    targets=[0.2, 0.4],
                    timesteps=int(config["timesteps"] * args.scale),
                    curve_every=max(800, int(config["timesteps"] * args.scale) // 10),
                    overrides={},
                    scratch=config["scratch"],
                )
            )
    # longest first, so that the processes finish together; every finished job is kept in a cache folder, so that
    # a rerun (same command) skips the jobs already done (and --report-only rewrites the report from the cache)
    order = sorted(range(len(jobs)), key=lambda index: -job_cost(jobs[index]))
    cache = RESULTS_DIR / f".cache_{name}"
    cache.mkdir(parents=True, exist_ok=True)
    cached = {index: cache / f"{job_key(jobs[index])}.json" for index in order}
    todo = [index for index in order if not cached[index].is_file()]
    if args.report_only and todo:
        raise SystemExit(f"--report-only: {len(todo)} jobs have no cached result in {cache}")
    start = time.perf_counter()
    # the wall time of the invocation that ran the jobs, kept with the cache so that --report-only can quote it
    invocation = cache / "_invocation.json"
    if todo and args.jobs > 1:
        with multiprocessing.get_context("spawn").Pool(args.jobs) as pool:
            for index, result in zip(todo, pool.imap(run_job, [jobs[i] for i in todo], chunksize=1), strict=True):
                cached[index].write_text(json.dumps(result, default=float))
    else:
        for index in todo:
            cached[index].write_text(json.dumps(run_job(jobs[index]), default=float))
    results = [json.loads(cached[index].read_text()) for index in range(len(jobs))]
    wall_seconds = time.perf_counter() - start
    from_cache = not todo and invocation.is_file()
    if todo:
        invocation.write_text(json.dumps(dict(wall_seconds=wall_seconds, jobs_run=len(todo), processes=args.jobs)))
    if from_cache:
        ran = json.loads(invocation.read_text())
        wall_seconds = ran["wall_seconds"]
        timing = (
            f"{wall_seconds / 60:.0f} min wall for the {ran['jobs_run']} jobs run in {ran['processes']} processes "
            "by the invocation that filled the cache (this report was rewritten from it)"
        )
    else:
        timing = (
            f"{wall_seconds / 60:.0f} min wall for the {len(todo)} jobs run by this invocation (the others from its cache)"
        )

    single = [result for result in results if result["kind"] == "single"]
    rows = [row for result in single for row in result["rows"]]
    throughput: dict[str, list[float]] = {}
    for result in single:
        throughput.setdefault(result["task"], []).extend(result["throughput"].values())
    lines = [
        f"# Benchmark suite, profile `{args.profile}`",
        "",
        f"Seeds {seeds}; {len(jobs)} jobs, {timing}, "
        f"{sum(r['job_seconds'] for r in results) / 60:.0f} min summed over all jobs; max_skip {MAX_SKIP}; "
        f"{profile['episodes']} deterministic evaluation episodes per model and seed (seeded resets). Budgets in primitive "
        "steps: P pre-training, F fine-tuning (PPO (P+F) trains the same PPO F steps more; TempoDQN trains P + F).",
        "",
        *task_coverage(list(budgets), list(profile["budgets"])),
        "## Single-agent",
        "",
        *single_agent_tables(rows, throughput, budgets),
        "",
        "### Where LazyPPO beats, matches or loses to each baseline (within 5 % = matches)",
        "",
        *single_agent_verdicts(rows),
    ]
    for task in budgets:
        path = RESULTS_DIR / f"{name}_{task.replace('/', '_')}_curves.png"
        plot_single_agent_curves(task, single, path)
        lines += ["", f"![{task} curves]({path.name})"]
    multi_raw = []
    for config in mappo_configs:
        agents = config["agents"]
        multi = [result for result in results if result["kind"] == "multi" and result["agents"] == agents]
        multi_rows = [dict(row, agents=agents) for result in multi for row in result["rows"]]
        namespace = argparse.Namespace(
            agents=agents, timesteps=int(config["timesteps"] * args.scale), seeds=[r["seed"] for r in multi]
        )
        lines += [
            "",
            f"## Multi-agent: simple_spread_v3 N={agents} (Table 5 analogue)",
            "",
            mappo_benchmark.summary_table(multi_rows, namespace),
        ]
        lines += ["", *multi_agent_verdicts(multi_rows, agents)]
        curves = {key: [result["curves"][key] for result in multi] for key in multi[0]["curves"]}
        curve_path = RESULTS_DIR / f"{name}_spread{agents}_curves.png"
        mappo_benchmark.plot_curves(curves, curve_path, f"simple_spread_v3 N={agents}, mean over seeds")
        lines += ["", f"![simple_spread N={agents} curves]({curve_path.name})"]
        if multi[0]["grid"] is not None:
            grid_path = RESULTS_DIR / f"{name}_spread{agents}_grid.png"
            mappo_benchmark.plot_decision_grid(
                np.array(multi[0]["grid"], dtype=bool),
                grid_path,
                agent_names=[f"agent_{i}" for i in range(agents)],
                title=f"simple_spread N={agents}, LazyMAPPO fine-tuned eps 0.4, seed {multi[0]['seed']}: filled = inference",
            )
            lines += ["", f"![decision grid N={agents}]({grid_path.name})"]
        multi_raw.append(dict(agents=agents, rows=multi_rows, curves=curves, grid=multi[0]["grid"]))
    markdown = "\n".join(lines)
    print(markdown)
    raw = dict(
        profile=args.profile,
        seeds=seeds,
        scale=args.scale,
        wall_seconds=wall_seconds,
        budgets=budgets,
        single_agent=[{k: v for k, v in result.items() if k != "kind"} for result in single],
        multi_agent=multi_raw,
        tasks={task: {key: repr(value) for key, value in TASKS[task].items()} for task in budgets},
    )
    md_path, _ = write_results(name, markdown, raw)
    if args.profile == "quick" and args.name is None and args.scale == 1.0:
        tables = single_agent_tables(rows, throughput, budgets)
        summary = tables[: tables.index("### Inferences, FLOPs and time (Tables 6 and 7 analogues)")]
        coverage = task_coverage(list(budgets), list(profile["budgets"]))
        link = f"Full results: [{md_path.name}](benchmarks/results/{md_path.name})"
        update_readme("suite_quick", "\n".join([*coverage, *summary, "", link]))
    print(f"wrote {md_path}")


if __name__ == "__main__":
    main()
