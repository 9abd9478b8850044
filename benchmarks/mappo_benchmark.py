"""
MPE simple_spread_v3 (discrete actions, max_cycles=25; N=3 agents by default, ``--agents 5`` for the larger env):
MAPPO (LazyMAPPO with max_skip=0) against LazyMAPPO (max_skip=2) at each skip target, every model under the
same budget of primitive steps B (``--timesteps``):

- ``MAPPO``: B steps without skipping (a snapshot at B/2 is kept for the fine-tuned rows);
- ``LazyMAPPO scratch``: B steps from a fresh model, with LazyMAPPO's default pre-training (``pretrain_fraction``:
  the first B/2 without skipping, then B/2 constrained; results from before that default constrained from the
  first step);
- ``LazyMAPPO fine-tuned``: ``LazyMAPPO.from_mappo`` of the MAPPO snapshot at B/2, then B/2 constrained steps.

``n_steps`` (100) is the MAPPO's rollout in primitive steps per agent; the lazy rows get it converted to decisions
at their target (``round(100 * (1 - eps))`` decisions per agent, ``decisions_per_rollout``), so every rollout spans
about 100 primitive steps once the policy skips at the target; ``--set n_steps=...`` gives it in the same primitive
unit. ``batch_size`` (800) counts decisions in every row. The fine-tuned rows take ``from_mappo``'s ``n_epochs``, the
MAPPO's 5 scaled by ``1 / (1 - eps)`` (``epochs_at_target``: 8 at eps 0.4), which keeps its gradient steps per
primitive step; the rows from scratch get the MAPPO's ``n_epochs`` converted the same way, as they get its ``n_steps``.

Each model is evaluated on the raw env with per-agent action queues (``evaluate_lazy_mappo``, which
``evaluate_lazy_policy`` calls for LazyMAPPO models; ``--det-episodes`` (100) deterministic episodes on seeded resets,
50 stochastic). Training curves (training episode return, training skip ratio and alpha
against primitive steps) are logged every ``--curve-every`` steps and plotted; the first seed's LazyMAPPO at the
highest target gives the decision-grid PNG (the paper's Fig 9). Seeds run in parallel processes (``--jobs``),
torch with one thread each. ``--no-scratch`` leaves out the from-scratch rows; ``--skip-entropy-anneal C`` gives the
lazy rows ``skip_ent_coef=LinearSchedule(0.0, C, 1.0)`` (``LazyPPO.from_ppo``'s default has C = -0.01; LazyMAPPO's is
0); ``--skip-lr-decay [F]`` gives them ``skip_lr_decay=F`` and ``--lr-decay [F]`` ``lr_decay=F`` (1 without F; without
the flag LazyMAPPO's default, which the result records). ``--mappo-rows RESULT.json [...]`` takes the MAPPO rows and
curves of the seeds from earlier results of the same agents and budget (the MAPPO is deterministic: its rows
reproduce to the last digit from run to run): with ``--scratch-only`` no MAPPO is trained; otherwise the MAPPO is
trained to B/2 only, for the fine-tuned rows' snapshot, and its curve there must equal the earlier one point for
point (else the run stops: the MAPPO's code path changed, and the earlier rows are not this code's).

    python -m benchmarks.mappo_benchmark --agents 3 --seeds 0 1 2 --targets 0.2 0.4 --timesteps 400000 --jobs 3
    python -m benchmarks.mappo_benchmark --agents 5 --seeds 0 1 --targets 0.2 0.4 --timesteps 250000 --jobs 2
"""

import argparse
import ast
import inspect
import json
import multiprocessing
import shlex
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from mpe2 import simple_spread_v3
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.utils import LinearSchedule

from benchmarks.common import RESULTS_DIR, write_results
from sb3_lazyact import LazyMAPPO
from sb3_lazyact.common.semi_mdp import decisions_per_rollout, epochs_at_target
from sb3_lazyact.common.validation import check_lr_decay
from sb3_lazyact.mappo import evaluate_lazy_mappo, plot_decision_grid

# The MAPPO's settings; n_steps is its rollout in primitive steps per agent (one decision each), converted to
# decisions at the target for the lazy rows (decisions_per_rollout; from_mappo converts it likewise)
TRAIN_KWARGS: dict[str, Any] = dict(
    n_envs=8,
    n_steps=100,
    batch_size=800,
    n_epochs=5,
    learning_rate=7e-4,
    gamma=0.99,
)
# the lazy rows set K only: the skip head and the multiplier are LazyMAPPO's defaults (LazyPPO's rule)
LAZY_KWARGS: dict[str, Any] = dict(max_skip=2)
DET_EPISODES, STOCH_EPISODES = 100, 50
# LazyMAPPO's learning-rate decays the command can set (--skip-lr-decay, --lr-decay); the result records each value
DECAY_ARGUMENTS = ("skip_lr_decay", "lr_decay")


class SpreadFactory:
    """A picklable ParallelEnv factory: ``simple_spread_v3.parallel_env(N=n_agents, max_cycles=25)``."""

    def __init__(self, n_agents: int) -> None:
        self.n_agents = n_agents

    def __call__(self) -> Any:
        return simple_spread_v3.parallel_env(N=self.n_agents, max_cycles=25, continuous_actions=False)


class CurveCallback(BaseCallback):
    """
    At the end of each rollout that completes ``curve_every`` primitive steps since the previous point (and at the
    last one), a curve point: the mean training episode return, the skip ratio of the rollout and alpha.

    :param timesteps: The primitive steps of the ``learn`` call
    :param curve_every: Primitive steps between points
    :param offset: Primitive steps the model was trained for before (added to the x values)
    """

    def __init__(self, timesteps: int, curve_every: int, offset: int = 0) -> None:
        super().__init__()
        self.timesteps, self.curve_every, self.offset = timesteps, curve_every, offset
        self.points: list[dict[str, float]] = []

    def _on_training_start(self) -> None:
        self.start_steps = self.last_point = self.model.num_timesteps

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        model = self.model
        if (
            model.num_timesteps - self.last_point < self.curve_every
            and model.num_timesteps - self.start_steps < self.timesteps
        ):
            return
        self.last_point = model.num_timesteps
        steps = model.rollout_buffer.data["primitive_steps"]
        returns = [info["r"] for info in model.ep_info_buffer]
        self.points.append(
            dict(
                timesteps=self.offset + model.num_timesteps,
                train_return=float(np.mean(returns)) if returns else float("nan"),
                train_skip_ratio=float(1.0 - len(steps) / max(1, int(np.sum(steps)))),
                alpha=model.alpha,
            )
        )


def train_with_curve(model: LazyMAPPO, timesteps: int, curve_every: int, offset: int = 0) -> list[dict[str, float]]:
    """
    One ``learn(timesteps, reset_num_timesteps=False)`` call (one call, so that LazyMAPPO's default pre-training is
    half of it, as a user's ``learn`` gets), with a :class:`CurveCallback`.

    :param offset: Primitive steps the model was trained for before (added to the curve's x values)
    :return: One point per ``curve_every`` primitive steps
    """
    callback = CurveCallback(timesteps, curve_every, offset)
    model.learn(timesteps, callback=callback, reset_num_timesteps=False)
    return callback.points


def evaluate(model: LazyMAPPO, env_fn: SpreadFactory, seed: int, det_episodes: int = DET_EPISODES) -> dict[str, Any]:
    """
    :param det_episodes: Deterministic episodes (the same seeded starts for every model of a seed)
    :return: Deterministic and stochastic evaluation numbers of ``model``
    """
    det = evaluate_lazy_mappo(model, env_fn, n_eval_episodes=det_episodes, seed=1000 + seed)
    stoch = evaluate_lazy_mappo(model, env_fn, n_eval_episodes=STOCH_EPISODES, deterministic=False, seed=2000 + seed)
    return dict(
        det_return=det["mean_reward"],
        det_return_std=det["std_reward"],
        det_skip_ratio=det["skip_ratio"],
        det_inferences_per_agent_step=det["inferences"] / det["steps"],
        det_flops=det["flops"],
        stoch_return=stoch["mean_reward"],
        stoch_skip_ratio=stoch["skip_ratio"],
    )


def run_seed(job: dict[str, Any]) -> dict[str, Any]:
    """
    Train and evaluate every model of one seed.

    :param job: ``seed``, ``agents``, ``targets``, ``timesteps``, ``curve_every``, ``overrides`` and optionally
        ``det_episodes`` (default ``DET_EPISODES``), ``scratch`` (default True: also train a LazyMAPPO from scratch
        per target, beside the fine-tuned one),
        ``skip_entropy_anneal`` (default None: LazyMAPPO's ``skip_ent_coef``; a float c: the lazy rows get
        ``LinearSchedule(0.0, c, 1.0)``, the schedule ``LazyPPO.from_ppo`` defaults to with c = -0.01),
        ``skip_lr_decay`` and ``lr_decay`` (default None: LazyMAPPO's default; a float f: the lazy rows get
        ``skip_lr_decay=f`` / ``lr_decay=f``) and
        ``earlier_mappo_curve`` (default None: the MAPPO trains the whole budget and has its row here; a curve from
        ``--mappo-rows``: the MAPPO trains to B/2 only, and the job stops there unless its curve retraces that one)
    :return: ``rows`` (one per model), ``curves`` (per model) and the decision grid of the highest target
    """
    th.set_num_threads(1)
    seed, timesteps, curve_every = job["seed"], job["timesteps"], job["curve_every"]
    env_fn = SpreadFactory(job["agents"])
    kwargs = {**TRAIN_KWARGS, **job["overrides"]}
    rows, curves = [], {}
    lazy_kwargs = dict(LAZY_KWARGS)
    if job.get("skip_entropy_anneal") is not None:
        lazy_kwargs["skip_ent_coef"] = LinearSchedule(0.0, job["skip_entropy_anneal"], 1.0)
    for decay in DECAY_ARGUMENTS:
        if job.get(decay) is not None:
            lazy_kwargs[decay] = job[decay]

    def finish(name: str, target: float, model: LazyMAPPO, curve: list[dict[str, float]], seconds: float) -> None:
        row = dict(
            seed=seed,
            model=name,
            target=target,
            alpha=model.alpha,
            train_seconds=seconds,
            **evaluate(model, env_fn, seed, job.get("det_episodes", DET_EPISODES)),
        )
        rows.append(row)
        curves[f"{name} {target}"] = curve
        print(f"seed {seed} {name} target {target}: {row}", flush=True)

    fine_tune = not job.get("scratch_only", False)
    if fine_tune:
        start = time.perf_counter()
        mappo = LazyMAPPO("MlpPolicy", env_fn, max_skip=0, seed=seed, **kwargs)
        mappo_curve = train_with_curve(mappo, timesteps // 2, curve_every)
        # the MAPPO at B/2, the start of the fine-tuned rows (a private temporary folder per job)
        snapshot_dir = tempfile.TemporaryDirectory()
        snapshot = Path(snapshot_dir.name) / "mappo.pt"
        mappo.save(str(snapshot))
        earlier_curve = job.get("earlier_mappo_curve")
        if earlier_curve is not None:  # its row is an earlier run's (see --mappo-rows): stop now if it differs
            check_mappo_prefix([seed], [mappo_curve], [earlier_curve])
        else:
            mappo_curve += train_with_curve(mappo, timesteps - timesteps // 2, curve_every)
            finish("MAPPO", 0.0, mappo, mappo_curve, time.perf_counter() - start)
    grid = None
    for target in job["targets"]:
        if job.get("scratch", True):
            start = time.perf_counter()
            # the MAPPO's rollout and epochs converted at the target, as from_mappo converts them
            scratch_kwargs = {
                **kwargs,
                "n_steps": decisions_per_rollout(kwargs["n_steps"], target),
                "n_epochs": epochs_at_target(kwargs["n_epochs"], target),
            }
            scratch = LazyMAPPO("MlpPolicy", env_fn, target_skip_ratio=target, seed=seed, **scratch_kwargs, **lazy_kwargs)
            finish(
                "LazyMAPPO scratch",
                target,
                scratch,
                train_with_curve(scratch, timesteps, curve_every),
                time.perf_counter() - start,
            )
        if not fine_tune:
            continue
        start = time.perf_counter()
        tuned = LazyMAPPO.from_mappo(
            str(snapshot),
            env_fn,
            target_skip_ratio=target,
            **lazy_kwargs,
        )
        curve = train_with_curve(tuned, timesteps - timesteps // 2, curve_every, offset=timesteps // 2)
        finish("LazyMAPPO fine-tuned", target, tuned, curve, time.perf_counter() - start)
        if target == max(job["targets"]):
            result = evaluate_lazy_mappo(tuned, env_fn, n_eval_episodes=1, seed=1000 + seed, return_decision_grids=True)
            grid = result["decision_grids"][0]
    if fine_tune:
        snapshot_dir.cleanup()
    return dict(rows=rows, curves=curves, grid=None if grid is None else grid.tolist())


def plot_curves(curves: dict[str, list[list[dict[str, float]]]], path: Any, title: str) -> None:
    """
    Plot training return, training skip ratio and alpha against primitive steps: per model, the mean over seeds.

    :param curves: Per model, one curve per seed
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(1, 3, figsize=(15, 4))
    for name, seed_curves in curves.items():
        steps = [point["timesteps"] for point in seed_curves[0]]
        for axis, key in zip(axes, ("train_return", "train_skip_ratio", "alpha"), strict=True):
            values = np.mean([[point[key] for point in curve] for curve in seed_curves], axis=0)
            axis.plot(steps, values, label=name)
    for axis, label in zip(axes, ("training episode return", "skip ratio of the rollout", "alpha"), strict=True):
        axis.set_xlabel("primitive steps")
        axis.set_ylabel(label)
    axes[0].legend(fontsize=7)
    figure.suptitle(title)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def build_parser() -> argparse.ArgumentParser:
    """:return: The command line's parser (``benchmarks.compare_runs`` reads a result's settings from its command)"""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--agents", type=int, default=3, help="N of simple_spread_v3")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--targets", type=float, nargs="+", default=[0.2, 0.4])
    parser.add_argument("--timesteps", type=int, default=400_000, help="primitive-step budget B of every model")
    parser.add_argument("--curve-every", type=int, default=40_000, help="primitive steps between curve points")
    parser.add_argument("--jobs", type=int, default=1, help="seeds trained in parallel processes")
    parser.add_argument(
        "--det-episodes",
        type=int,
        default=DET_EPISODES,
        help="deterministic evaluation episodes per model (the same seeded starts for every model of a seed)",
    )
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="override hyperparameters (Python literals)")
    parser.add_argument("--name", default=None, help="base name of the result files (default mappo_spread<N>)")
    parser.add_argument(
        "--no-scratch", action="store_true", help="train no LazyMAPPO from scratch (the MAPPO and the fine-tuned rows)"
    )
    parser.add_argument(
        "--skip-entropy-anneal",
        type=float,
        default=None,
        metavar="C",
        help="the lazy rows' skip_ent_coef: LinearSchedule(0.0, C, 1.0) (default: LazyMAPPO's, 0)",
    )
    parser.add_argument(
        "--skip-lr-decay",
        type=float,
        nargs="?",
        const=1.0,
        default=None,
        metavar="F",
        help="the lazy rows anneal the skip head's learning rate over the last F of the constrained phase "
        "(skip_lr_decay=F; the flag alone: 1, the whole phase; default: LazyMAPPO's, which the result records). "
        "A result whose command lacks the flag ran at LazyMAPPO's default of its time, which its JSON records "
        "from commit 6c05c3c on; before that, the *_lrdecay results ran at 1 (LazyMAPPO's default from fa877ad "
        "to 6c05c3c) and every other at 0",
    )
    parser.add_argument(
        "--lr-decay",
        type=float,
        nargs="?",
        const=1.0,
        default=None,
        metavar="F",
        help="the lazy rows anneal the learning rate of every parameter over the last F of the constrained phase "
        "(lr_decay=F; the flag alone: 1; default: LazyMAPPO's, which the result records; a result that records "
        "none ran at 0)",
    )
    parser.add_argument(
        "--scratch-only",
        action="store_true",
        help="train the rows from scratch alone, the MAPPO rows taken from --mappo-rows",
    )
    parser.add_argument(
        "--mappo-rows",
        type=Path,
        nargs="+",
        default=None,
        metavar="RESULT.json",
        help="earlier results of this benchmark (same --agents, --timesteps and --set) that hold the MAPPO rows and "
        "curves of every seed between them; without --scratch-only the MAPPO trains to B/2 only (the fine-tuned "
        "rows' start), and its curve there is checked against theirs",
    )
    return parser


def result_arguments(raw: dict[str, Any]) -> argparse.Namespace:
    """
    :param raw: A result JSON of this benchmark
    :return: The command line that wrote it, parsed (the parser's defaults where the command does not say)
    """
    words = shlex.split(raw["command"])
    args = build_parser().parse_args(words[words.index("benchmarks.mappo_benchmark") + 1 :])
    for decay in DECAY_ARGUMENTS:  # LazyMAPPO's default when it ran, recorded in the result (see --skip-lr-decay)
        if getattr(args, decay) is None:
            setattr(args, decay, float(raw.get(decay) or 0.0))
    return args


def earlier_mappo_rows(
    paths: list[Path], args: argparse.Namespace
) -> tuple[list[dict[str, Any]], list[list[dict[str, float]]]]:
    """
    The MAPPO rows and curves of ``args.seeds`` from earlier results of this benchmark.

    :param paths: The earlier results' JSONs
    :param args: This run's command line
    :return: The MAPPO rows and their curves, in the order of ``args.seeds``
    :raises ValueError: an earlier run has other agents, budget, overrides or evaluation episodes, two of them
        hold different MAPPO rows of one seed, or none holds a seed
    """
    mappo_rows: dict[int, dict[str, Any]] = {}
    curves: dict[int, list[dict[str, float]]] = {}
    for path in paths:
        raw = json.loads(path.read_text())
        earlier = result_arguments(raw)
        for key in ("agents", "timesteps", "curve_every", "set", "det_episodes"):
            if getattr(earlier, key) != getattr(args, key):
                flag = "--" + key.replace("_", "-")
                raise ValueError(f"--mappo-rows {path}: its {flag} is {getattr(earlier, key)!r}, here {getattr(args, key)!r}")
        file_curves = dict(zip(earlier.seeds, raw["curves"]["MAPPO 0.0"], strict=True))
        for row in raw["rows"]:
            if row["model"] != "MAPPO":
                continue
            seed = row["seed"]
            if seed in mappo_rows and mappo_rows[seed] != row:
                raise ValueError(f"--mappo-rows: two files hold different MAPPO rows of seed {seed} ({path} is one)")
            mappo_rows[seed], curves[seed] = row, file_curves[seed]
    missing = [seed for seed in args.seeds if seed not in mappo_rows]
    if missing:
        names = ", ".join(str(path) for path in paths)
        raise ValueError(f"--mappo-rows {names}: no MAPPO row for seeds {missing} (they hold {sorted(mappo_rows)})")
    return [mappo_rows[seed] for seed in args.seeds], [curves[seed] for seed in args.seeds]


def check_mappo_prefix(
    seeds: list[int], half_curves: list[list[dict[str, float]]], curves: list[list[dict[str, float]]]
) -> None:
    """
    Check that the MAPPO trained here to B/2 retraced the earlier MAPPO whose rows this run takes (``--mappo-rows``).

    :param seeds: The seeds, in the order of the curves
    :param half_curves: Per seed, the curve of the MAPPO trained here to B/2
    :param curves: Per seed, the earlier MAPPO's whole curve
    :raises ValueError: naming the first seed whose curve differs from the earlier one's first points
    """
    for seed, half, whole in zip(seeds, half_curves, curves, strict=True):
        if whole[: len(half)] != half:
            raise ValueError(
                f"seed {seed}: the MAPPO trained here to B/2 differs from the one in --mappo-rows (first points "
                f"{half[:1]} against {whole[:1]}): the MAPPO's code path changed, so the earlier rows are not this "
                "code's; run without --mappo-rows"
            )


def main() -> None:
    args = build_parser().parse_args()
    if args.scratch_only and args.mappo_rows is None:
        raise SystemExit("--scratch-only needs --mappo-rows (the MAPPO rows come from the earlier result)")
    if args.scratch_only and args.no_scratch:
        raise SystemExit("--scratch-only and --no-scratch leave nothing to train")
    mappo_rows, mappo_curves = earlier_mappo_rows(args.mappo_rows, args) if args.mappo_rows else ([], [])
    overrides = {key: ast.literal_eval(value) for key, value in (item.split("=", 1) for item in args.set)}
    name = args.name or f"mappo_spread{args.agents}"
    for decay in DECAY_ARGUMENTS:  # LazyMAPPO's default, recorded so that the result says what ran
        if getattr(args, decay) is None:
            setattr(args, decay, check_lr_decay(decay, inspect.signature(LazyMAPPO).parameters[decay].default))
    jobs = [
        dict(
            seed=seed,
            agents=args.agents,
            targets=args.targets,
            timesteps=args.timesteps,
            curve_every=args.curve_every,
            det_episodes=args.det_episodes,
            overrides=overrides,
            scratch=not args.no_scratch,
            skip_entropy_anneal=args.skip_entropy_anneal,
            skip_lr_decay=args.skip_lr_decay,
            lr_decay=args.lr_decay,
            scratch_only=args.scratch_only,
            earlier_mappo_curve=mappo_curves[index] if mappo_curves and not args.scratch_only else None,
        )
        for index, seed in enumerate(args.seeds)
    ]
    if args.jobs > 1:
        with multiprocessing.get_context("spawn").Pool(args.jobs) as pool:
            results = pool.map(run_seed, jobs)
    else:
        results = [run_seed(job) for job in jobs]
    rows = mappo_rows + [row for result in results for row in result["rows"]]

    markdown = summary_table(rows, args)
    print(markdown)
    curves = {key: [result["curves"][key] for result in results] for key in results[0]["curves"]}
    if mappo_curves:
        curves = {"MAPPO 0.0": mappo_curves, **curves}
    plot_curves(
        curves,
        RESULTS_DIR / f"{name}_curves.png",
        f"simple_spread_v3 N={args.agents}: budget {args.timesteps} primitive steps, mean over seeds {args.seeds}",
    )
    grid = results[0]["grid"]
    if grid is not None:
        plot_decision_grid(
            np.array(grid, dtype=bool),
            RESULTS_DIR / f"{name}_grid.png",
            agent_names=[f"agent_{i}" for i in range(args.agents)],
            title=f"simple_spread N={args.agents}, LazyMAPPO fine-tuned eps={max(args.targets)}, "
            f"seed {args.seeds[0]}: filled = inference",
        )
    raw = {
        "rows": rows,
        "curves": curves,
        "grid": grid,
        "train_kwargs": {**TRAIN_KWARGS, **overrides},
        "lazy_kwargs": LAZY_KWARGS,
        "skip_entropy_anneal": args.skip_entropy_anneal,
        "skip_lr_decay": args.skip_lr_decay,
        "lr_decay": args.lr_decay,
        "mappo_rows_from": None if args.mappo_rows is None else [str(path) for path in args.mappo_rows],
    }
    md_path, _ = write_results(name, markdown, raw)
    print(f"wrote {md_path}")


def summary_table(rows: list[dict[str, Any]], args: argparse.Namespace) -> str:
    """:return: The per-run table, the per-model means and the issue's check (within 5 % of MAPPO, SR >= 0.35 at 0.4)"""
    lines = [
        f"simple_spread_v3 N={args.agents}, max_cycles 25, budget {args.timesteps} primitive steps per model, "
        f"seeds {args.seeds}; "
        f"evaluation {args.det_episodes} deterministic / {STOCH_EPISODES} stochastic episodes, return summed over agents; "
        "'vs MAPPO' is (return - MAPPO's) / |MAPPO's|, + is better.",
        "",
        "| model | target | seed | det. return | det. skip ratio | det. inferences / agent-step | stoch. return "
        "| stoch. skip ratio | alpha | train s |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        lines.append(
            f"| {row['model']} | {row['target']} | {row['seed']} | {row['det_return']:.2f} +- {row['det_return_std']:.2f} | "
            f"{row['det_skip_ratio']:.3f} | {row['det_inferences_per_agent_step']:.3f} | {row['stoch_return']:.2f} | "
            f"{row['stoch_skip_ratio']:.3f} | {row['alpha']:.3f} | {row['train_seconds']:.0f} |"
        )
    lines += [
        "",
        "| model | target | det. return, mean over seeds (std) | vs MAPPO | det. skip ratio (min) "
        "| fewer inferences than MAPPO |",
        "|---|---|---|---|---|---|",
    ]
    groups: dict[tuple[str, float], list[dict[str, Any]]] = {}
    for row in rows:
        groups.setdefault((row["model"], row["target"]), []).append(row)
    baseline = float(np.mean([r["det_return"] for r in groups[("MAPPO", 0.0)]]))
    for (model, target), group in groups.items():
        mean = float(np.mean([r["det_return"] for r in group]))
        relative = (mean - baseline) / abs(baseline)
        skip = [r["det_skip_ratio"] for r in group]
        saved = 1.0 - float(np.mean([r["det_inferences_per_agent_step"] for r in group]))
        lines.append(
            f"| {model} | {target} | {mean:.2f} ({np.std([r['det_return'] for r in group]):.2f}) | {relative:+.1%} | "
            f"{np.mean(skip):.3f} ({min(skip):.3f}) | {saved:.1%} |"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    main()
