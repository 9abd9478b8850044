"""
Env copies in worker processes: LazyMAPPO's primitive agent-steps per second with the copies stepped in this
process (``num_workers=0``) and in 1 and 2 worker processes, on an env-bound task.

The task is :class:`SlowSpread`: MPE ``simple_spread_v3`` (3 agents) whose ``step`` also spends ``STEP_COST_S``
seconds of CPU (a busy loop standing in for a physics engine or a renderer), so that stepping the envs, not the
networks, bounds the speed. Each setting trains the same LazyMAPPO (max_skip 2, eps 0.4, one torch thread) for
``TIMESTEPS`` primitive steps after a warm-up rollout; agent-steps are primitive steps times the live agents.

    python -m benchmarks.mappo_workers

Writes ``benchmarks/results/mappo_workers.json`` and ``.md``. The machine is shared (2 cores, another developer's
training runs beside it): the numbers are for this machine at the time of the run, and the gain of 2 workers is
capped by the cores the main process and the other load leave free.
"""

import json
import platform
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from mpe2 import simple_spread_v3
from pettingzoo.utils.wrappers import BaseParallelWrapper

from sb3_lazyact import LazyMAPPO

# settings
N_ENVS = 4
TIMESTEPS = 2_000
STEP_COST_S = 0.002
WORKER_SETTINGS = (0, 1, 2)
RESULTS = Path(__file__).parent / "results"


class SlowSpread(BaseParallelWrapper):
    """``simple_spread_v3`` (N=3, 25 cycles) whose step also burns ``STEP_COST_S`` seconds of CPU."""

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        deadline = time.perf_counter() + STEP_COST_S
        while time.perf_counter() < deadline:
            pass
        return super().step(actions)


def make_env() -> SlowSpread:
    return SlowSpread(simple_spread_v3.parallel_env(N=3, max_cycles=25, continuous_actions=False))


def measure(num_workers: int) -> dict[str, Any]:
    """Train for TIMESTEPS primitive steps with ``num_workers`` worker processes; return its speed."""
    model = LazyMAPPO(
        "MlpPolicy",
        make_env,
        n_envs=N_ENVS,
        num_workers=num_workers,
        max_skip=2,
        target_skip_ratio=0.4,
        n_steps=32,
        batch_size=256,
        n_epochs=2,
        seed=0,
    )
    try:
        model.learn(N_ENVS * 32)  # warm-up: worker start, first resets
        start_steps, start_time = model.num_timesteps, time.perf_counter()
        model.learn(TIMESTEPS, reset_num_timesteps=False)
        seconds = time.perf_counter() - start_time
    finally:
        model.env.close()
    primitive_steps = model.num_timesteps - start_steps
    agent_steps = primitive_steps * 3  # simple_spread's agents never die
    return dict(
        num_workers=num_workers,
        primitive_steps=primitive_steps,
        agent_steps=agent_steps,
        seconds=seconds,
        agent_steps_per_second=agent_steps / seconds,
    )


def main() -> None:
    th.set_num_threads(1)
    rows = [measure(num_workers) for num_workers in WORKER_SETTINGS]
    base = next(row for row in rows if row["num_workers"] == 1)["agent_steps_per_second"]
    for row in rows:
        row["speedup_vs_1_worker"] = row["agent_steps_per_second"] / base
    meta = dict(
        command="python -m benchmarks.mappo_workers",
        n_envs=N_ENVS,
        timesteps=TIMESTEPS,
        step_cost_s=STEP_COST_S,
        torch_threads=1,
        python=sys.version.split()[0],
        torch=th.__version__,
        machine=platform.machine(),
        cpus_note="2 cores shared with other training runs",
    )
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "mappo_workers.json").write_text(json.dumps(dict(meta=meta, rows=rows), indent=2))
    lines = [
        "# LazyMAPPO: env copies in worker processes",
        "",
        f"`{meta['command']}`: {N_ENVS} copies of simple_spread_v3 (N=3) whose step burns {STEP_COST_S * 1e3:.0f} ms of "
        f"CPU, LazyMAPPO eps 0.4, {TIMESTEPS} primitive steps after a warm-up rollout, one torch thread, on a 2-core "
        "machine shared with other training runs.",
        "",
        "| num_workers | agent-steps | seconds | agent-steps / s | vs 1 worker |",
        "|---|---|---|---|---|",
    ]
    for row in rows:
        label = "0 (in-process)" if row["num_workers"] == 0 else str(row["num_workers"])
        lines.append(
            f"| {label} | {row['agent_steps']} | {row['seconds']:.2f} | {row['agent_steps_per_second']:.0f} | "
            f"{row['speedup_vs_1_worker']:.2f} |"
        )
    lines.append("")
    lines.append(f"Speed-up of 2 workers over 1: {np.round(rows[-1]['speedup_vs_1_worker'], 2)}.")
    (RESULTS / "mappo_workers.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
