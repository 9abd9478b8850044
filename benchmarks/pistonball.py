"""
Pistonball (``pettingzoo.butterfly.pistonball_v6``, the PettingZoo + SB3 tutorial task) with the tutorial's SuperSuit
preprocessing: ``color_reduction_v0(mode="B")``, ``resize_v1`` to SIZE x SIZE, ``frame_stack_v1(FRAME_STACK)``.
Two models under the same budget of primitive steps, same PPO settings, one seed:

- ``MAPPO``: ``LazyMAPPO("CnnPolicy", ..., max_skip=0)``, an inference for every agent at every step;
- ``LazyMAPPO eps 0.4``: ``LazyMAPPO("CnnPolicy", ..., target_skip_ratio=0.4)``, every skip and multiplier
  setting at its default (max_skip 2, alpha_lr, update interval, skip-head initialisation).

Choices, measured on this machine (2 cores shared with another developer's runs, torch with one thread):

- The env itself is the bottleneck: pistonball renders its whole screen and each of the 20 pistons copies a
  457 x 120 crop of it every step: 200 to 250 agent-steps per second with the preprocessing and random actions, for
  any number of pistons (the time per step scales with the pistons). So the 20 pistons are kept and the budget is
  small: TIMESTEPS primitive steps (TIMESTEPS x 20 agent-steps, MAX_CYCLES-step episodes) per model.
- SIZE = 36 is the smallest input SB3's NatureCNN (the CnnPolicy's extractor) accepts; 32 x 32 does not fit its
  three convolutions. Grayscale (the tutorial's blue channel), 3 frames stacked.
- Discrete actions (``continuous=False``: down, stay, up), the action space of the paper's multi-agent tasks.
- The critic's global state: pistonball's ``state()`` is the full 560 x 880 RGB screen; :class:`ScreenState` gives the
  critic its blue channel sampled on a STATE_SHAPE grid (SuperSuit's wrappers leave ``state()`` untouched).
- PPO settings in TRAIN_KWARGS (gamma 0.95 and a learning rate near the tutorial's 6.2e-4), the same for both
  models; the lazy model's ``n_steps`` is the MAPPO's converted to decisions at the target
  (``decisions_per_rollout``), so both rollouts span about the same primitive steps.

Curves (training episode return summed over the agents, skip ratio, actor inferences per agent-step and agent-steps
per second, the last two over each chunk of CURVE_EVERY primitive steps, against primitive agent-steps) are plotted
in one PNG; each trained model is then evaluated deterministically with per-agent action queues
(``evaluate_lazy_mappo``), and a uniform random policy is run on the same wrapped env for the return to beat.

    python -m benchmarks.pistonball
    python -m benchmarks.pistonball --pistons 10 --timesteps 14000 --curve-every 1000 --name pistonball_10pistons

Writes ``benchmarks/results/<name>.md``, ``.json`` and ``<name>_curves.png`` (name ``pistonball`` by default). The
second command is the same benchmark on 10 pistons: half the screen, so about twice the primitive steps and episodes
in the same time, the shared reward split among half the agents.
"""

import argparse
import time
from importlib import metadata
from typing import Any

import numpy as np
import supersuit as ss
import torch as th
from gymnasium import spaces
from pettingzoo.butterfly import pistonball_v6
from pettingzoo.utils.env import ParallelEnv
from pettingzoo.utils.wrappers import BaseParallelWrapper
from stable_baselines3.common.callbacks import BaseCallback

from benchmarks.common import RESULTS_DIR, write_results
from sb3_lazyact import LazyMAPPO
from sb3_lazyact.common.semi_mdp import decisions_per_rollout
from sb3_lazyact.mappo import evaluate_lazy_mappo

# settings
N_PISTONS = 20
MAX_CYCLES = 125  # primitive steps per episode (pistonball's default)
SIZE = 36  # actor input SIZE x SIZE, grayscale
FRAME_STACK = 3
STATE_SHAPE = (40, 64)  # the critic's view of the whole screen, (height, width)
TIMESTEPS = 8_000  # primitive steps per model (x N_PISTONS agent-steps)
CURVE_EVERY = 500  # primitive steps between curve points
TARGET = 0.4
SEED = 0
EVAL_EPISODES = 8  # deterministic evaluation episodes per model
RANDOM_EPISODES = 20  # episodes of the random policy (its return varies widely: the ball's drop is random)
TRAIN_KWARGS: dict[str, Any] = dict(
    n_envs=2,
    n_steps=64,  # the MAPPO's rollout, primitive steps (= decisions) per agent of each env copy
    batch_size=512,
    n_epochs=4,
    learning_rate=6e-4,
    gamma=0.95,
)
EXTRA_PACKAGES = ("supersuit", "pymunk", "pygame-ce", "matplotlib")


class ScreenState(BaseParallelWrapper):
    """
    Gives the critic a small global state: the blue channel of pistonball's full screen (``state()``, 560 x 880 RGB)
    sampled at ``shape[0] x shape[1]`` evenly spaced pixels (nearest neighbour), as uint8 of shape ``(*shape, 1)``.

    :param env: A pistonball ParallelEnv, possibly wrapped by SuperSuit (``state()`` reaches the raw env)
    :param shape: ``(height, width)`` of the state, pixels
    """

    def __init__(self, env: ParallelEnv, shape: tuple[int, int]) -> None:
        super().__init__(env)
        height, width = shape
        screen = self.env.unwrapped
        self._rows = np.linspace(0, screen.screen_height - 1, height).round().astype(np.int64)
        self._cols = np.linspace(0, screen.screen_width - 1, width).round().astype(np.int64)
        self.state_space = spaces.Box(0, 255, shape=(height, width, 1), dtype=np.uint8)

    def state(self) -> np.ndarray:
        screen = self.env.unwrapped.state()  # (screen_height, screen_width, 3)
        return np.ascontiguousarray(screen[np.ix_(self._rows, self._cols, [2])])


class PistonballFactory:
    """
    A picklable ``env_fn``: pistonball with the tutorial's SuperSuit preprocessing and :class:`ScreenState`.

    :param n_pistons: Agents (pistonball needs at least 2)
    :param max_cycles: Primitive steps per episode
    :param size: Side of the agents' square grayscale observations, pixels (at least 36 for NatureCNN)
    :param frame_stack: Frames stacked in each observation
    """

    def __init__(
        self, n_pistons: int = N_PISTONS, max_cycles: int = MAX_CYCLES, size: int = SIZE, frame_stack: int = FRAME_STACK
    ) -> None:
        if size < 36:
            raise ValueError(f"size={size} is below 36 pixels, the smallest input NatureCNN (CnnPolicy) accepts")
        self.n_pistons, self.max_cycles, self.size, self.frame_stack = n_pistons, max_cycles, size, frame_stack

    def __call__(self) -> ParallelEnv:
        env = pistonball_v6.parallel_env(n_pistons=self.n_pistons, continuous=False, max_cycles=self.max_cycles)
        env = ss.color_reduction_v0(env, mode="B")
        env = ss.resize_v1(env, x_size=self.size, y_size=self.size)
        env = ss.frame_stack_v1(env, self.frame_stack)
        return ScreenState(env, STATE_SHAPE)


class RolloutCounter(BaseCallback):
    """Adds up the decisions (actor inferences) and agent-steps of the decisions each rollout finished."""

    def __init__(self) -> None:
        super().__init__()
        self.decisions = 0
        self.agent_steps = 0

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        steps = self.model.rollout_buffer.data["primitive_steps"]
        self.decisions += len(steps)
        self.agent_steps += int(np.sum(steps))


def standard_error(values: list[float]) -> float:
    """:return: The standard error of the mean of ``values`` (nan for fewer than 2)"""
    return float(np.std(values, ddof=1) / np.sqrt(len(values))) if len(values) > 1 else float("nan")


def compare(value: float, sem: float, other: float, other_sem: float) -> str:
    """
    :return: ``"above"`` / ``"below"`` where ``value - other`` exceeds twice the standard error of the difference,
        else ``"within noise of"``
    """
    margin = 2.0 * float(np.sqrt(sem**2 + other_sem**2))
    if not np.isfinite(margin) or abs(value - other) <= margin:
        return "within noise of"
    return "above" if value > other else "below"


def train_with_curve(model: LazyMAPPO, timesteps: int, curve_every: int) -> list[dict[str, float]]:
    """
    ``learn`` in chunks of ``curve_every`` primitive steps (whole rollouts, so the run is the one of a single call),
    with one curve point after each chunk.

    :param model: A new LazyMAPPO model
    :param timesteps: Primitive steps to train for
    :param curve_every: Primitive steps per chunk
    :return: Per chunk: ``timesteps`` (primitive steps so far), ``agent_steps`` (primitive agent-steps of the finished
        decisions so far), ``train_return`` (mean return, summed over agents, of the training episodes that ended in
        the chunk), ``train_return_sem`` (its standard error), ``train_episodes``,
        ``skip_ratio``, ``inferences_per_agent_step`` and ``agent_steps_per_second`` (all three over the chunk) and
        ``alpha``
    """
    counter = RolloutCounter()
    curve = []
    while model.num_timesteps < timesteps:
        decisions, agent_steps, start = counter.decisions, counter.agent_steps, time.perf_counter()
        earlier = list(model.ep_info_buffer or [])  # held, so that their ids stay theirs
        known = {id(info) for info in earlier}
        model.learn(min(curve_every, timesteps - model.num_timesteps), callback=counter, reset_num_timesteps=False)
        seconds = time.perf_counter() - start
        chunk_decisions, chunk_agent_steps = counter.decisions - decisions, max(1, counter.agent_steps - agent_steps)
        returns = [info["r"] for info in model.ep_info_buffer if id(info) not in known]
        curve.append(
            dict(
                timesteps=model.num_timesteps,
                agent_steps=counter.agent_steps,
                train_return=float(np.mean(returns)) if returns else float("nan"),
                train_return_sem=standard_error(returns),
                train_episodes=len(returns),
                skip_ratio=1.0 - chunk_decisions / chunk_agent_steps,
                inferences_per_agent_step=chunk_decisions / chunk_agent_steps,
                agent_steps_per_second=chunk_agent_steps / seconds,
                alpha=model.alpha,
            )
        )
        print(f"{type(model).__name__} max_skip {model.max_skip}: {curve[-1]}", flush=True)
    return curve


def train_mappo(
    env_fn: PistonballFactory, timesteps: int, curve_every: int, seed: int, **overrides: Any
) -> tuple[LazyMAPPO, list[dict[str, float]], float]:
    """
    MAPPO: LazyMAPPO's CnnPolicy with ``max_skip=0`` (no skipping).

    :param env_fn: The env factory
    :param timesteps: Budget, primitive steps
    :param curve_every: Primitive steps between curve points
    :param seed: Seed
    :param overrides: Replace entries of TRAIN_KWARGS
    :return: The model, its curve and its training time, seconds
    """
    start = time.perf_counter()
    model = LazyMAPPO("CnnPolicy", env_fn, max_skip=0, seed=seed, **{**TRAIN_KWARGS, **overrides})
    curve = train_with_curve(model, timesteps, curve_every)
    return model, curve, time.perf_counter() - start


def train_lazy_mappo(
    env_fn: PistonballFactory, timesteps: int, curve_every: int, seed: int, target: float = TARGET, **overrides: Any
) -> tuple[LazyMAPPO, list[dict[str, float]], float]:
    """
    LazyMAPPO at ``target_skip_ratio=target`` with every skip and multiplier setting at its default; ``n_steps``
    (TRAIN_KWARGS', primitive steps) converted to decisions at the target; ``pretrain_fraction=0`` and
    ``lr_decay=False`` unless overridden (``learn()`` runs in chunks, one curve point each).

    :param env_fn: The env factory
    :param timesteps: Budget, primitive steps
    :param curve_every: Primitive steps between curve points
    :param seed: Seed
    :param target: eps, the skip ratio the multiplier enforces
    :param overrides: Replace entries of TRAIN_KWARGS
    :return: The model, its curve and its training time, seconds
    """
    start = time.perf_counter()
    kwargs = {**TRAIN_KWARGS, **overrides}
    kwargs["n_steps"] = decisions_per_rollout(kwargs["n_steps"], target)
    # constrained from the first step, as the committed results were trained (before LazyMAPPO's default
    # pre-training, which train_with_curve's learn() in chunks would fix at half the first chunk)
    kwargs.setdefault("pretrain_fraction", 0.0)
    # and at constant learning rates: learn() in chunks would anneal them over the end of every chunk (lr_decay)
    kwargs.setdefault("lr_decay", False)
    model = LazyMAPPO("CnnPolicy", env_fn, target_skip_ratio=target, seed=seed, **kwargs)
    curve = train_with_curve(model, timesteps, curve_every)
    return model, curve, time.perf_counter() - start


def random_policy(env_fn: PistonballFactory, n_episodes: int, seed: int) -> dict[str, float]:
    """
    Uniform random actions on the wrapped env (the env alone: no network runs).

    :param env_fn: The env factory
    :param n_episodes: Episodes, resets seeded ``seed``, ``seed + 1``, ...
    :param seed: Seed of the first reset and of the action spaces
    :return: ``mean_return``, ``std_return`` and ``sem_return`` (summed over agents) and ``agent_steps_per_second``
    """
    env = env_fn()
    returns, agent_steps, start = [], 0, time.perf_counter()
    for episode in range(n_episodes):
        env.reset(seed=seed + episode)
        for i, agent in enumerate(env.possible_agents):
            env.action_space(agent).seed(seed + 1000 * episode + i)
        total = 0.0
        while env.agents:
            actions = {agent: env.action_space(agent).sample() for agent in env.agents}
            agent_steps += len(actions)
            _, rewards, _, _, _ = env.step(actions)
            total += float(sum(rewards.values()))
        returns.append(total)
    seconds = time.perf_counter() - start
    env.close()
    return dict(
        mean_return=float(np.mean(returns)),
        std_return=float(np.std(returns)),
        sem_return=standard_error(returns),
        agent_steps_per_second=agent_steps / seconds,
    )


def evaluate(model: LazyMAPPO, env_fn: PistonballFactory, n_episodes: int, seed: int) -> dict[str, Any]:
    """:return: The deterministic deployment numbers of ``model`` (``evaluate_lazy_mappo``, per-agent action queues)"""
    start = time.perf_counter()
    result = evaluate_lazy_mappo(model, env_fn, n_eval_episodes=n_episodes, seed=seed)
    seconds = time.perf_counter() - start
    return dict(
        det_return=result["mean_reward"],
        det_return_std=result["std_reward"],
        det_return_sem=standard_error(result["episode_rewards"]),
        det_skip_ratio=result["skip_ratio"],
        det_inferences_per_agent_step=result["inferences"] / result["agent_steps"],
        det_agent_steps_per_second=result["agent_steps"] / seconds,
        det_flops_per_agent_step=result["flops"] / result["agent_steps"],
    )


def plot_curves(curves: dict[str, list[dict[str, float]]], random_return: float, path: Any, title: str) -> None:
    """
    One PNG, four panels against primitive agent-steps: training return (with the random policy's as a line), skip
    ratio, actor inferences per agent-step and agent-steps per second.

    :param curves: Per model, its curve (:func:`train_with_curve`)
    :param random_return: The random policy's mean return
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = ("train_return", "skip_ratio", "inferences_per_agent_step", "agent_steps_per_second")
    labels = ("training episode return (sum over agents)", "skip ratio", "actor inferences / agent-step", "agent-steps / s")
    figure, axes = plt.subplots(1, 4, figsize=(20, 4))
    for name, curve in curves.items():
        steps = [point["agent_steps"] for point in curve]
        for axis, key in zip(axes, keys, strict=True):
            axis.plot(steps, [point[key] for point in curve], marker=".", label=name)
    axes[0].axhline(random_return, color="grey", linestyle="--", label="random policy")
    for axis, label in zip(axes, labels, strict=True):
        axis.set_xlabel("primitive agent-steps")
        axis.set_ylabel(label)
    axes[0].legend(fontsize=8)
    figure.suptitle(title)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def summary_table(rows: list[dict[str, Any]], random: dict[str, float], args: argparse.Namespace) -> str:
    """:return: The table of both models and the random policy, with the settings and the verdict"""
    agent_steps = args.timesteps * args.pistons
    lines = [
        "# Pistonball: LazyMAPPO (eps 0.4) against MAPPO, CnnPolicy",
        "",
        f"pistonball_v6, {args.pistons} pistons, discrete actions, max_cycles {args.max_cycles}; SuperSuit "
        f"color_reduction_v0(B), resize_v1 {args.size}x{args.size}, frame_stack_v1({FRAME_STACK}); critic state: the "
        f"screen's blue channel on a {STATE_SHAPE[0]}x{STATE_SHAPE[1]} grid. Budget {args.timesteps} primitive steps "
        f"({agent_steps} agent-steps) per model, seed {args.seed}, PPO settings {TRAIN_KWARGS} for both (the lazy "
        "model's n_steps converted to decisions at its target); LazyMAPPO's skip and multiplier settings at their "
        f"defaults. Evaluation: {args.eval_episodes} deterministic episodes with per-agent action queues "
        f"(evaluate_lazy_mappo), return summed over agents; random policy: {args.random_episodes} episodes of "
        "uniform actions on the same wrapped env. One torch thread, 2-core machine shared with another developer's runs: "
        "speeds are for this machine at the time of the run.",
        "",
        "| model | target | det. return | det. skip ratio | det. inferences / agent-step | det. agent-steps / s "
        "| training skip ratio (last chunk) | training agent-steps / s | alpha | train s |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        lines.append(
            f"| {row['model']} | {row['target']} | {row['det_return']:.2f} +- {row['det_return_std']:.2f} | "
            f"{row['det_skip_ratio']:.3f} | {row['det_inferences_per_agent_step']:.3f} | "
            f"{row['det_agent_steps_per_second']:.0f} | {row['train_skip_ratio']:.3f} | "
            f"{row['train_agent_steps_per_second']:.0f} | {row['alpha']:.3f} | {row['train_seconds']:.0f} |"
        )
    lines.append(
        f"| random policy | - | {random['mean_return']:.2f} +- {random['std_return']:.2f} | - | 0 (no network) | "
        f"{random['agent_steps_per_second']:.0f} (env alone) | - | - | - | - |"
    )
    mappo, lazy = rows
    lines += [
        "",
        "Verdict (written by the script from the numbers above; 'above' / 'below' where a difference exceeds twice its "
        "standard error, else 'within noise of'):",
        "",
    ]
    chance = (random["mean_return"], random["sem_return"])
    for row in rows:
        last = row["curve"][-1]
        lines.append(
            f"- {row['model']}: deterministic return {row['det_return']:.2f} (standard error {row['det_return_sem']:.2f}) "
            f"is {compare(row['det_return'], row['det_return_sem'], *chance)} the random policy's "
            f"{random['mean_return']:.2f} ({random['sem_return']:.2f}); the training return of the last chunk, "
            f"{last['train_return']:.2f} ({last['train_return_sem']:.2f}, {last['train_episodes']} episodes), is "
            f"{compare(last['train_return'], last['train_return_sem'], *chance)} it (first chunk "
            f"{row['curve'][0]['train_return']:.2f}, peak {max(point['train_return'] for point in row['curve']):.2f})."
        )
    met = lazy["det_skip_ratio"] >= TARGET
    relation = compare(lazy["det_return"], lazy["det_return_sem"], mappo["det_return"], mappo["det_return_sem"])
    lines.append(
        f"- LazyMAPPO's deterministic skip ratio {lazy['det_skip_ratio']:.3f} "
        f"{'meets' if met else 'MISSES'} the target {TARGET}; it runs "
        f"{1.0 - lazy['det_inferences_per_agent_step'] / mappo['det_inferences_per_agent_step']:.1%} fewer actor "
        f"inferences per agent-step than MAPPO, and its deterministic return ({lazy['det_return']:+.2f} against "
        f"{mappo['det_return']:+.2f}) is {relation} MAPPO's."
    )
    lines.append(
        f"- Training speed: LazyMAPPO {lazy['train_agent_steps_mean_per_second']:.0f} agent-steps / s over the whole run, "
        f"MAPPO {mappo['train_agent_steps_mean_per_second']:.0f} (the env alone: "
        f"{random['agent_steps_per_second']:.0f} with random actions)."
    )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--timesteps", type=int, default=TIMESTEPS, help="primitive-step budget of each model")
    parser.add_argument("--curve-every", type=int, default=CURVE_EVERY, help="primitive steps between curve points")
    parser.add_argument("--pistons", type=int, default=N_PISTONS)
    parser.add_argument("--max-cycles", type=int, default=MAX_CYCLES)
    parser.add_argument("--size", type=int, default=SIZE, help="side of the agents' observations, pixels")
    parser.add_argument("--seed", type=int, default=SEED)
    parser.add_argument("--eval-episodes", type=int, default=EVAL_EPISODES)
    parser.add_argument("--random-episodes", type=int, default=RANDOM_EPISODES)
    parser.add_argument("--name", default="pistonball", help="base name of the result files")
    args = parser.parse_args()
    th.set_num_threads(1)
    run_start = time.perf_counter()
    env_fn = PistonballFactory(args.pistons, args.max_cycles, args.size)
    random = random_policy(env_fn, args.random_episodes, seed=1000 + args.seed)
    print(f"random policy: {random}", flush=True)

    rows, curves = [], {}
    for name, target, train in (("MAPPO", 0.0, train_mappo), ("LazyMAPPO", TARGET, train_lazy_mappo)):
        model, curve, seconds = train(env_fn, args.timesteps, args.curve_every, args.seed)
        agent_steps = curve[-1]["agent_steps"]
        row = dict(
            model=name,
            target=target,
            alpha=model.alpha,
            train_seconds=seconds,
            train_skip_ratio=curve[-1]["skip_ratio"],
            train_agent_steps_per_second=curve[-1]["agent_steps_per_second"],
            train_agent_steps_mean_per_second=agent_steps / seconds,
            decisions=model.num_decisions,
            **evaluate(model, env_fn, args.eval_episodes, seed=1000 + args.seed),
            curve=curve,
        )
        print(f"{name}: { {k: v for k, v in row.items() if k != 'curve'} }", flush=True)
        rows.append(row)
        curves[name if target == 0.0 else f"{name} eps {target}"] = curve
        model.env.close()

    markdown = summary_table(rows, random, args)
    wall = time.perf_counter() - run_start
    extra = ", ".join(f"{package} {metadata.version(package)}" for package in EXTRA_PACKAGES)
    markdown += f"\n\nWall time of the whole script: {wall / 60:.1f} min. Also: {extra}."
    print(markdown)
    plot_curves(
        curves,
        random["mean_return"],
        RESULTS_DIR / f"{args.name}_curves.png",
        f"pistonball_v6, {args.pistons} pistons, {args.size}x{args.size}x{FRAME_STACK}: budget {args.timesteps} "
        f"primitive steps per model, seed {args.seed}",
    )
    raw = dict(
        rows=rows,
        random_policy=random,
        settings=dict(
            pistons=args.pistons,
            max_cycles=args.max_cycles,
            size=args.size,
            frame_stack=FRAME_STACK,
            state_shape=STATE_SHAPE,
            timesteps=args.timesteps,
            curve_every=args.curve_every,
            seed=args.seed,
            eval_episodes=args.eval_episodes,
            random_episodes=args.random_episodes,
            target=TARGET,
            train_kwargs=TRAIN_KWARGS,
            torch_threads=1,
        ),
        wall_seconds=wall,
        extra_versions={package: metadata.version(package) for package in EXTRA_PACKAGES},
    )
    md_path, _ = write_results(args.name, markdown, raw)
    print(f"wrote {md_path}")


if __name__ == "__main__":
    main()
