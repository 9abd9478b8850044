"""
LazyIMPALA's experience generation on this machine: primitive steps per second that Ray actors produce, with 1 and
2 actors, at eps 0 and 0.8, with float and int8 acting copies, all measured side by side in one run.

An actor runs the network once per decision; at a skip ratio of 0.8 one inference covers 5 primitive steps on
average, so the same actor spends its time stepping envs instead and produces more experience per second. How much
more depends on what an inference costs against an env step: CartPole-v1 (a cheap env, an MLP policy) and MinAtar
Breakout (a CNN policy) bracket that.

The actors act with untrained policies whose skip head starts at the maximum-entropy ``pi_k`` of the target (the
default initialisation), so their sampled skip ratio is the target from the first decision; nothing learns here
(the learner only collects). Each cell is timed for ``SECONDS`` after a warm-up.

    python -m benchmarks.impala_throughput
"""

import argparse
import os
import time
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import ray
import torch as th

from benchmarks.common import RESULTS_DIR, env_source, minatar_cnn_policy_kwargs, write_results
from sb3_lazyact.common.lagrangian import skip_ratio
from sb3_lazyact.impala import LazyIMPALA

# ---------------------------------------------------------------------------------------------------- settings
TASKS = ("CartPole-v1", "MinAtar/Breakout-v1")
N_ACTORS = (1, 2)
TARGETS = (0.0, 0.8)
QUANTIZE = (False, True)
MAX_SKIP = 9
ENVS_PER_ACTOR = 8
UNROLL_LENGTH = 5
SECONDS = 20.0
WARMUP_SECONDS = 3.0
SEED = 0


def make_model(task: str, target: float, quantize: bool, n_actors: int) -> LazyIMPALA:
    """An untrained LazyIMPALA whose actors generate experience for ``task`` at ``target``."""
    env = env_source(task)
    policy_kwargs = minatar_cnn_policy_kwargs() if task.startswith("MinAtar/") else None
    return LazyIMPALA(
        "MlpPolicy" if policy_kwargs is None else "CnnPolicy",
        env,
        n_actors=n_actors,
        envs_per_actor=ENVS_PER_ACTOR,
        unroll_length=UNROLL_LENGTH,
        batch_size=ENVS_PER_ACTOR,  # one actor rollout per collection step
        max_skip=MAX_SKIP,
        target_skip_ratio=target,
        quantize_actors=quantize,
        policy_kwargs=policy_kwargs,
        seed=SEED,
        device="cpu",
    )


def measure_cell(task: str, n_actors: int, target: float, quantize: bool, seconds: float) -> dict[str, Any]:
    """Time the experience the actors of one configuration generate."""
    model = make_model(task, target, quantize, n_actors)
    model._start_actors()
    try:
        start = time.perf_counter()
        while time.perf_counter() - start < WARMUP_SECONDS:
            model._gather_rollouts()
        steps = decisions = 0
        env_seconds = inference_seconds = 0.0
        all_steps = []
        start = time.perf_counter()
        while time.perf_counter() - start < seconds:
            for rollout in model._gather_rollouts():
                steps += rollout["primitive_step_count"]
                decisions += rollout["primitive_steps"].size
                env_seconds += rollout["env_seconds"]
                inference_seconds += rollout["inference_seconds"]
                all_steps.append(rollout["primitive_steps"].ravel())
        elapsed = time.perf_counter() - start
    finally:
        model._stop_actors()
    return {
        "task": task,
        "n_actors": n_actors,
        "target": target,
        "int8": quantize,
        "seconds": elapsed,
        "primitive_steps": steps,
        "decisions": decisions,
        "primitive_steps_per_s": steps / elapsed,
        "per_actor_steps_per_s": steps / elapsed / n_actors,
        "decisions_per_s": decisions / elapsed,
        "sampled_skip_ratio": skip_ratio(np.concatenate(all_steps)),
        "inference_share": inference_seconds / max(env_seconds + inference_seconds, 1e-9),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tasks", nargs="+", default=list(TASKS))
    parser.add_argument("--seconds", type=float, default=SECONDS)
    args = parser.parse_args()
    th.set_num_threads(1)
    load_before = os.getloadavg()[0]
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    rows = []
    try:
        for task in args.tasks:
            for n_actors in N_ACTORS:
                for quantize in QUANTIZE:
                    for target in TARGETS:
                        row = measure_cell(task, n_actors, target, quantize, args.seconds)
                        rows.append(row)
                        print(
                            f"{task} actors {n_actors} int8 {quantize} eps {target}: "
                            f"{row['primitive_steps_per_s']:.0f} steps/s, SR {row['sampled_skip_ratio']:.3f}",
                            flush=True,
                        )
    finally:
        ray.shutdown()
    load_after = os.getloadavg()[0]

    def find(task: str, n_actors: int, quantize: bool, target: float) -> dict[str, Any]:
        return next(
            r for r in rows if (r["task"], r["n_actors"], r["int8"], r["target"]) == (task, n_actors, quantize, target)
        )

    lines = [
        f"Experience generation of LazyIMPALA's Ray actors on this machine (2 CPU cores; learner and actors share them): "
        f"{ENVS_PER_ACTOR} envs per actor, {UNROLL_LENGTH} decisions per trajectory, K = {MAX_SKIP}, untrained "
        f"policies whose skip head starts at the target, {args.seconds:.0f} s per cell after {WARMUP_SECONDS:.0f} s of "
        "warm-up, all cells in one run. 'vs eps 0' is the ratio of primitive steps per second to the same cell at "
        "eps 0; 'int8 vs float' the ratio to the same cell with float actors. Load average of the machine (1 min) "
        f"before the run {load_before:.2f}, after it {load_after:.2f}: other processes share the 2 cores.",
        "",
        "| task | actors | acting copy | eps | sampled skip ratio | primitive steps / s | per actor | decisions / s "
        "| inference share of actor time | vs eps 0 | int8 vs float |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        base = find(row["task"], row["n_actors"], row["int8"], 0.0)
        float_row = find(row["task"], row["n_actors"], False, row["target"])
        lines.append(
            f"| {row['task']} | {row['n_actors']} | {'int8' if row['int8'] else 'float'} | {row['target']} "
            f"| {row['sampled_skip_ratio']:.3f} | {row['primitive_steps_per_s']:.0f} | {row['per_actor_steps_per_s']:.0f} "
            f"| {row['decisions_per_s']:.0f} | {row['inference_share']:.2f} "
            f"| {row['primitive_steps_per_s'] / base['primitive_steps_per_s']:.2f}x "
            f"| {row['primitive_steps_per_s'] / float_row['primitive_steps_per_s']:.2f}x |"
        )
    markdown = "\n".join(lines)
    raw = {"rows": rows, "seconds": args.seconds, "load_average": [load_before, load_after]}
    write_results("impala_throughput", markdown, raw)

    figure, axes = plt.subplots(1, len(args.tasks), figsize=(6 * len(args.tasks), 4), squeeze=False)
    for axis, task in zip(axes[0], args.tasks, strict=True):
        labels, width = [], 0.35
        for offset, target in zip((-width / 2, width / 2), TARGETS, strict=True):
            values = []
            labels = []
            for n_actors in N_ACTORS:
                for quantize in QUANTIZE:
                    values.append(find(task, n_actors, quantize, target)["primitive_steps_per_s"])
                    labels.append(f"{n_actors} actor{'s' if n_actors > 1 else ''}\n{'int8' if quantize else 'float'}")
            axis.bar(np.arange(len(values)) + offset, values, width, label=f"eps {target}")
        axis.set_xticks(np.arange(len(labels)), labels)
        axis.set_ylabel("primitive steps / s")
        axis.set_title(task)
        axis.legend()
    figure.tight_layout()
    figure.savefig(RESULTS_DIR / "impala_throughput.png", dpi=120)
    print(markdown)


if __name__ == "__main__":
    main()
