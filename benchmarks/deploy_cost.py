"""
Deployment cost of LazyPPO against PPO: seconds of network inference and FLOPs to finish N episodes on the raw env,
on CartPole-v1, LunarLander-v3 and MinAtar/Breakout-v1 (a CNN task: MinAtarCNN features extractor).

For each task a PPO is trained without skipping, converted with ``LazyPPO.from_ppo`` and fine-tuned under a skip
target; both (and int8 dynamic-quantised copies) are then evaluated deterministically with
``evaluate_lazy_policy`` on the same env seeds, one torch thread, side by side in one process, ``--repeats`` times
(the table gives the median inference seconds). FLOPs come from ``torch.utils.flop_counter`` on the float models
(it does not count int8 kernels).

    python -m benchmarks.deploy_cost

About 15-25 minutes on one core. ``--model-dir DIR`` saves the trained models there and reuses them on a rerun.
"""

import argparse
import statistics
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import torch as th
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecEnv

from benchmarks.baselines import NOT_IN_ZOO, ppo_arguments
from benchmarks.common import write_results
from sb3_lazyact import LazyPPO, make_lazy_vec_env, quantize_acting_policy
from sb3_lazyact.common.evaluation import count_inference_flops, evaluate_lazy_policy
from sb3_lazyact.quickstart import FINETUNE_KWARGS as CARTPOLE_FINETUNE_KWARGS
from sb3_lazyact.quickstart import PRETRAIN_KWARGS as CARTPOLE_PRETRAIN_KWARGS

CNN_TASK = "MinAtar/Breakout-v1"
REPEATED_VARIANTS = ("PPO", "LazyPPO", "LazyPPO int8")

# Per task: PPO pre-training, then LazyPPO.from_ppo fine-tuning (primitive steps for both budgets)
TASKS: dict[str, dict[str, Any]] = {
    "CartPole-v1": dict(
        n_envs=8,
        env_kwargs={},
        ppo_timesteps=100_000,
        ppo_kwargs=CARTPOLE_PRETRAIN_KWARGS,  # the quickstart recipe (rl-zoo hyperparameters)
        lazy_timesteps=100_000,  # the quickstart's fine-tuning recipe
        max_skip=9,
        target_skip_ratio=0.8,
        lazy_kwargs=CARTPOLE_FINETUNE_KWARGS,
    ),
    "LunarLander-v3": dict(
        n_envs=16,
        env_kwargs={},
        ppo_timesteps=573_440,  # 35 rollouts of 16 x 1024 steps
        # rl-zoo's LunarLander hyperparameters
        ppo_kwargs=dict(n_steps=1024, batch_size=64, gae_lambda=0.98, gamma=0.999, n_epochs=4, ent_coef=0.01),
        lazy_timesteps=200_000,
        max_skip=4,
        target_skip_ratio=0.6,
        # tried while building this: lr 3e-4 with alpha_lr 0.5 or skip_lr_scale 5-10, and initial_no_skip_prob 0.5,
        # left the deterministic skip ratio below 0.11 after 150k-200k steps; training from scratch (550k steps)
        # reached a deterministic skip ratio of 0.27 at a return of 178 against the PPO's 230
        lazy_kwargs=dict(
            n_steps=256,
            batch_size=256,
            n_epochs=4,
            learning_rate=1e-3,
            ent_coef=0.01,
            alpha_lr=2.0,
            initial_alpha=1.0,
            skip_ent_coef=0.0,
            trainable="all",
            initial_no_skip_prob=0.98,
            policy_kwargs=dict(condition_action_on_skip=False),
        ),
    ),
    CNN_TASK: dict(
        n_envs=8,
        # MinAtar has no time limit; cap episodes so that a deterministic policy cannot loop forever
        env_kwargs=dict(max_episode_steps=10_000),
        ppo_timesteps=500_000,
        # the shipped MinAtar baseline's PPO settings (benchmarks.baselines: rl-zoo has no MinAtar entry)
        ppo_kwargs=ppo_arguments(NOT_IN_ZOO[CNN_TASK]),
        # the committed results use 150k (return 3.5 against the PPO's 5.1); 300k gave 5.6 at a skip ratio of 0.79
        # in a run whose output was not kept
        lazy_timesteps=150_000,
        max_skip=4,
        target_skip_ratio=0.7,
        lazy_kwargs=dict(
            n_steps=128,
            batch_size=256,
            n_epochs=4,
            learning_rate=2.5e-4,
            ent_coef=0.01,
            alpha_lr=0.5,
            skip_ent_coef=0.01,
            trainable="all",
            initial_no_skip_prob=0.98,
            policy_kwargs=dict(condition_action_on_skip=False),
        ),
    ),
}


def register_minatar() -> None:
    """Register MinAtar's gymnasium ids (once)."""
    if CNN_TASK not in gym.registry:
        from minatar.gym import register_envs

        register_envs()


def train_ppo(env_id: str, config: dict[str, Any], seed: int, scale: float) -> PPO:
    """
    :param env_id: Task
    :param config: Its entry of ``TASKS``
    :param seed: Seed
    :param scale: Factor on the training budget
    :return: The trained PPO
    """
    env = make_vec_env(env_id, n_envs=config["n_envs"], seed=seed, env_kwargs=config["env_kwargs"])
    model = PPO("MlpPolicy", env, seed=seed, **config["ppo_kwargs"])
    return model.learn(int(config["ppo_timesteps"] * scale))


def train_lazy(env_id: str, config: dict[str, Any], ppo: PPO, seed: int, scale: float) -> LazyPPO:
    """
    :param env_id: Task
    :param config: Its entry of ``TASKS``
    :param ppo: The pre-trained PPO
    :param seed: Seed
    :param scale: Factor on the training budget
    :return: The fine-tuned LazyPPO
    """
    env = make_lazy_vec_env(
        env_id,
        n_envs=config["n_envs"],
        max_skip=config["max_skip"],
        gamma=ppo.gamma,
        seed=seed,
        env_kwargs=config["env_kwargs"],
    )
    model = LazyPPO.from_ppo(
        ppo,
        env=env,
        max_skip=config["max_skip"],
        target_skip_ratio=config["target_skip_ratio"],
        seed=seed,
        **config["lazy_kwargs"],
    )
    return model.learn(int(config["lazy_timesteps"] * scale))


def trained_models(env_id: str, seed: int, scale: float, model_dir: Path | None) -> tuple[PPO, LazyPPO, dict[str, float]]:
    """
    Train (or load from ``model_dir``) the PPO and the LazyPPO of a task.

    :return: Both models and the training seconds (0 when loaded)
    """
    config = TASKS[env_id]
    stem = env_id.replace("/", "_")
    paths = (model_dir / f"{stem}_ppo.zip", model_dir / f"{stem}_lazy.zip") if model_dir is not None else None
    if paths is not None and all(path.is_file() for path in paths):
        print(f"{env_id}: loading the models from {model_dir}", flush=True)
        return PPO.load(paths[0], device="cpu"), LazyPPO.load(paths[1], device="cpu"), {"ppo": 0.0, "lazy": 0.0}
    start = time.perf_counter()
    ppo = train_ppo(env_id, config, seed, scale)
    seconds = {"ppo": time.perf_counter() - start}
    print(f"{env_id}: PPO trained in {seconds['ppo']:.0f} s", flush=True)
    start = time.perf_counter()
    lazy = train_lazy(env_id, config, ppo, seed, scale)
    seconds["lazy"] = time.perf_counter() - start
    print(f"{env_id}: LazyPPO fine-tuned in {seconds['lazy']:.0f} s (alpha {lazy.alpha:.2f})", flush=True)
    if paths is not None:
        model_dir.mkdir(parents=True, exist_ok=True)
        ppo.save(paths[0])
        lazy.save(paths[1])
    return ppo, lazy, seconds


def eval_env(env_id: str, seed: int) -> VecEnv:
    """:return: The raw (not LazyAct-wrapped) monitored env, seeded"""
    return make_vec_env(env_id, n_envs=1, seed=seed, env_kwargs=TASKS[env_id]["env_kwargs"])


def measure(env_id: str, ppo: PPO, lazy: LazyPPO, episodes: int, repeats: int, seed: int) -> dict[str, Any]:
    """
    Evaluate every variant on the same env seeds, interleaved: PPO, LazyPPO and LazyPPO int8 ``repeats`` times, the
    other variants (context rows) once.

    :return: Per variant: the first repeat's result (with the median inference seconds), the inference seconds and
        wall seconds of all repeats
    """
    variants: dict[str, tuple[Any, dict[str, Any]]] = {
        "PPO": (ppo, {}),
        "LazyPPO": (lazy, {}),
        "PPO int8": (ppo, {"acting_policy": quantize_acting_policy(ppo)}),
        "LazyPPO int8": (lazy, {"acting_policy": quantize_acting_policy(lazy)}),
        "PPO, SB3 predict path": (ppo, {"use_actor_module": False}),
        "LazyPPO, SB3 predict path": (lazy, {"use_actor_module": False}),
    }
    flops = {"PPO": count_inference_flops(ppo), "LazyPPO": count_inference_flops(lazy)}
    results: dict[str, dict[str, Any]] = {}
    for repeat in range(repeats):
        for name, (model, options) in variants.items():
            if repeat > 0 and name not in REPEATED_VARIANTS:
                continue
            start = time.perf_counter()
            result = evaluate_lazy_policy(
                model,
                eval_env(env_id, seed),
                n_eval_episodes=episodes,
                count_flops=False,
                return_episode_rewards=True,
                **options,
            )
            wall = time.perf_counter() - start
            if name not in results:
                per_inference = flops["LazyPPO" if name.startswith("LazyPPO") else "PPO"]
                result.update(flops_per_inference=per_inference, flops=per_inference * result["inferences"])
                results[name] = dict(result=result, inference_seconds=[], wall_seconds=[])
            elif result["episode_rewards"] != results[name]["result"]["episode_rewards"]:
                raise RuntimeError(f"{env_id} {name}: a repeat on the same env seed gave other episodes")
            results[name]["inference_seconds"].append(result["inference_seconds"])
            results[name]["wall_seconds"].append(wall)
    for entry in results.values():
        entry["result"]["inference_seconds"] = statistics.median(entry["inference_seconds"])
        entry["wall_seconds_median"] = statistics.median(entry["wall_seconds"])
    return results


def ratios(lazy: dict[str, Any], ppo: dict[str, Any]) -> dict[str, float]:
    """:return: LazyPPO / PPO ratios of the totals over N episodes and per primitive step"""
    per_step = lazy["steps"] / ppo["steps"]
    return dict(
        flops=lazy["flops"] / ppo["flops"],
        time=lazy["inference_seconds"] / ppo["inference_seconds"],
        flops_per_step=lazy["flops"] / ppo["flops"] / per_step,
        time_per_step=lazy["inference_seconds"] / ppo["inference_seconds"] / per_step,
        limit=1.0 - lazy["skip_ratio"],
    )


def bound_check(ratio: dict[str, float], per_step: bool = False) -> dict[str, Any]:
    """
    The issue's criteria: FLOPs ratio <= (1 - SR) * 1.05, time ratio <= (1 - SR) + 0.10.

    :param ratio: From :func:`ratios`
    :param per_step: Check the per-primitive-step ratios instead of the totals
    :return: Both bounds, whether they hold and by how much they are missed (negative: margin left)
    """
    flops = ratio["flops_per_step" if per_step else "flops"]
    seconds = ratio["time_per_step" if per_step else "time"]
    flops_bound = ratio["limit"] * 1.05
    time_bound = ratio["limit"] + 0.10
    return dict(
        flops_bound=flops_bound,
        flops_holds=bool(flops <= flops_bound),
        flops_excess=flops - flops_bound,
        time_bound=time_bound,
        time_holds=bool(seconds <= time_bound),
        time_excess=seconds - time_bound,
    )


def task_markdown(env_id: str, task: dict[str, Any]) -> list[str]:
    """:return: The markdown lines of one task"""
    config = TASKS[env_id]
    rows = task["results"]
    lines = [
        f"## {env_id}",
        "",
        f"PPO: {config['ppo_timesteps'] * task['scale']:.0f} primitive steps. LazyPPO: `LazyPPO.from_ppo` of that PPO "
        f"(max_skip {config['max_skip']}, target skip ratio {config['target_skip_ratio']}), fine-tuned "
        f"{config['lazy_timesteps'] * task['scale']:.0f} primitive steps (final alpha {task['alpha']:.2f}). "
        f"Training took {task['train_seconds']['ppo']:.0f} s + {task['train_seconds']['lazy']:.0f} s.",
        "",
        "| model | return (mean +- std) | mean length | skip ratio SR | inferences | steps | FLOPs / inference | total FLOPs "
        "| inference s | wall s |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, entry in rows.items():
        r = entry["result"]
        lines.append(
            f"| {name} | {r['mean_reward']:.1f} +- {r['std_reward']:.1f} | {r['mean_length']:.1f} | {r['skip_ratio']:.3f} "
            f"| {r['inferences']} | {r['steps']} | {r['flops_per_inference']:,} | {r['flops']:.4g} "
            f"| {r['inference_seconds']:.4f} | {entry['wall_seconds_median']:.3f} |"
        )
    lines += [
        "",
        "| LazyPPO / PPO | FLOPs (N episodes) | time (N episodes) | FLOPs per step | time per step | physical limit 1 - SR |",
        "|---|---|---|---|---|---|",
    ]
    for label, ratio in task["ratios"].items():
        lines.append(
            f"| {label} | {ratio['flops']:.3f} | {ratio['time']:.3f} | {ratio['flops_per_step']:.3f} "
            f"| {ratio['time_per_step']:.3f} | {ratio['limit']:.3f} |"
        )
    score = rows["LazyPPO"]["result"]["mean_reward"] / rows["PPO"]["result"]["mean_reward"]
    lines += ["", f"Score: LazyPPO / PPO mean return {score:.3f}."]
    return lines


def summary_markdown(tasks: dict[str, dict[str, Any]]) -> list[str]:
    """:return: One line per task: scores, skip ratio and the LazyPPO / PPO ratios over the N episodes"""
    lines = [
        "| task | PPO return | LazyPPO return | LazyPPO SR | 1 - SR | FLOPs ratio | time ratio | LazyPPO int8 return "
        "| int8 time ratio |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for env_id, task in tasks.items():
        rows, ratio = task["results"], task["ratios"]
        ppo, lazy, int8 = (rows[name]["result"] for name in ("PPO", "LazyPPO", "LazyPPO int8"))
        lines.append(
            f"| {env_id} | {ppo['mean_reward']:.1f} +- {ppo['std_reward']:.1f} | {lazy['mean_reward']:.1f} +- "
            f"{lazy['std_reward']:.1f} | {lazy['skip_ratio']:.3f} | {ratio['float']['limit']:.3f} | "
            f"{ratio['float']['flops']:.3f} | {ratio['float']['time']:.3f} | {int8['mean_reward']:.1f} +- "
            f"{int8['std_reward']:.1f} | {ratio['LazyPPO int8 / PPO float']['time']:.3f} |"
        )
    lines += [
        "",
        "Ratios are LazyPPO / PPO (float PPO) of the totals over the N episodes; *int8 time ratio* is the int8 LazyPPO's "
        "inference seconds over the float PPO's.",
    ]
    return lines


def bound_lines(env_id: str, task: dict[str, Any]) -> list[str]:
    """:return: The bound check of the CNN task, in words"""
    lines = [f"## Bounds on the CNN task ({env_id}, float models, actor-module path)", ""]
    for label, check in (("totals over N episodes", task["bounds"]), ("per primitive step", task["bounds_per_step"])):
        ratio = task["ratios"]["float"]
        flops = ratio["flops_per_step" if label.startswith("per") else "flops"]
        seconds = ratio["time_per_step" if label.startswith("per") else "time"]
        flops_text = "holds" if check["flops_holds"] else f"misses by {check['flops_excess']:.3f}"
        time_text = "holds" if check["time_holds"] else f"misses by {check['time_excess']:.3f}"
        lines.append(
            f"- {label}: FLOPs ratio {flops:.3f} <= (1 - SR) * 1.05 = {check['flops_bound']:.3f}: {flops_text}; "
            f"time ratio {seconds:.3f} <= (1 - SR) + 0.10 = {check['time_bound']:.3f}: {time_text}"
        )
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=list(TASKS))
    parser.add_argument("--episodes", type=int, default=20, help="evaluation episodes per model (N)")
    parser.add_argument("--repeats", type=int, default=3, help="timed repeats of the N episodes (median reported)")
    parser.add_argument("--seed", type=int, default=0, help="training seed")
    parser.add_argument("--eval-seed", type=int, default=1000, help="seed of the evaluation env")
    parser.add_argument("--scale", type=float, default=1.0, help="factor on every training budget (smoke runs)")
    parser.add_argument("--model-dir", type=Path, default=None, help="save the trained models here, reuse them if present")
    parser.add_argument("--name", default="deploy_cost", help="base name of the result files")
    args = parser.parse_args()
    th.set_num_threads(1)
    register_minatar()

    tasks: dict[str, dict[str, Any]] = {}
    for env_id in args.tasks:
        ppo, lazy, train_seconds = trained_models(env_id, args.seed, args.scale, args.model_dir)
        results = measure(env_id, ppo, lazy, args.episodes, args.repeats, args.eval_seed)
        task_ratios = {
            "float": ratios(results["LazyPPO"]["result"], results["PPO"]["result"]),
            "LazyPPO int8 / PPO float": ratios(results["LazyPPO int8"]["result"], results["PPO"]["result"]),
            "int8 / int8": ratios(results["LazyPPO int8"]["result"], results["PPO int8"]["result"]),
            "SB3 predict path": ratios(
                results["LazyPPO, SB3 predict path"]["result"], results["PPO, SB3 predict path"]["result"]
            ),
        }
        tasks[env_id] = dict(
            results=results,
            ratios=task_ratios,
            bounds=bound_check(task_ratios["float"]),
            bounds_per_step=bound_check(task_ratios["float"], per_step=True),
            alpha=lazy.alpha,
            train_seconds=train_seconds,
            scale=args.scale,
            config={key: repr(value) for key, value in TASKS[env_id].items()},
        )
        float_ratio = task_ratios["float"]
        ppo_result, lazy_result = results["PPO"]["result"], results["LazyPPO"]["result"]
        print(
            f"{env_id}: PPO {ppo_result['mean_reward']:.1f}, LazyPPO {lazy_result['mean_reward']:.1f} "
            f"(SR {lazy_result['skip_ratio']:.3f}); FLOPs ratio {float_ratio['flops']:.3f}, "
            f"time ratio {float_ratio['time']:.3f}",
            flush=True,
        )

    lines = [
        "# Deployment cost: LazyPPO against PPO",
        "",
        f"Deterministic evaluation on the raw env with `evaluate_lazy_policy`: N = {args.episodes} episodes per model, "
        f"env seed {args.eval_seed}, torch.set_num_threads(1), all models measured side by side in one process, "
        f"{args.repeats} interleaved repeats of PPO, LazyPPO and LazyPPO int8 (median inference seconds; each repeat "
        "replays the same episodes), one run of the other rows. "
        "On all three tasks LazyPPO is `LazyPPO.from_ppo` of the PPO, fine-tuned under a skip target (CartPole: the "
        "recipe of `sb3_lazyact.quickstart`); it kept a score closer to the PPO's than training from scratch did in "
        "the one comparison made while building this (LunarLander-v3, 550k steps from scratch: return 178 at a "
        "deterministic skip ratio of 0.27, against 230 for the PPO).",
        "",
        "*Inference s* is the time inside the network forward calls (the runner's timed region: the plain actor "
        "module, preprocessing to the mode of the action; not obs_to_tensor). *Wall s* is the whole evaluation "
        "(env steps included). *SB3 predict path* rows time the policy's `_predict` instead (it builds SB3 "
        "distribution objects per call; same actions). FLOPs are counted by `torch.utils.flop_counter` on the float "
        "models, also for the int8 rows (it does not count quantised kernels). Ratios are LazyPPO / PPO; "
        "*per step* divides by the primitive steps each needed (episode lengths differ).",
        "",
    ]
    lines += [*summary_markdown(tasks), ""]
    for env_id, task in tasks.items():
        lines += [*task_markdown(env_id, task), ""]
    if CNN_TASK in tasks:
        lines += bound_lines(CNN_TASK, tasks[CNN_TASK])
    paths = write_results(args.name, "\n".join(lines), dict(args={k: str(v) for k, v in vars(args).items()}, tasks=tasks))
    print("wrote", *paths)


if __name__ == "__main__":
    main()
