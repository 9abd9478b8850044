"""
Command line (also installed as ``sb3-lazyact``): ``demo``, ``eval MODEL.zip --env ENV_ID``,
``grid MODEL --env PETTINGZOO_ENV`` (a LazyMAPPO decision grid as PNG), and rl-zoo's ``train`` / ``enjoy`` with the
lazy algorithms registered.
"""

import argparse
import ast
import pickle
import sys
import zipfile
from pathlib import Path
from typing import Any

import torch as th


def _int_at_least(minimum: int) -> Any:
    """
    :param minimum: Smallest allowed value (seeds: 0, as gymnasium and numpy refuse negative ones; counts: 1)
    :return: An argparse ``type`` that refuses, before any work, what is not an int >= ``minimum``
    """

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = minimum - 1
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be an int >= {minimum}, got {text!r}")
        return value

    return parse


_positive_int = _int_at_least(1)
_non_negative_int = _int_at_least(0)


def _finite_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if value != value or value in (float("inf"), float("-inf")):
        raise argparse.ArgumentTypeError(f"must be a finite float, got {text!r}")
    return value


def _one_line(error: BaseException) -> str:
    return " ".join(str(error).split())


# What SB3's loading raises besides ValueError / FileNotFoundError on a damaged zip: torch's reader (RuntimeError),
# its own asserts ("No data found in the saved file"), pickled parts, a truncated archive
DAMAGED_ZIP_ERRORS = (RuntimeError, AssertionError, KeyError, EOFError, pickle.UnpicklingError, zipfile.BadZipFile)


class CommandError(Exception):
    """A user error of the command line: printed without a traceback, exit status 2."""


def _load_error(flag: str, path: str, error: BaseException) -> CommandError:
    # one line naming the flag and the path, whatever the loader's message says
    message = _one_line(error)
    if isinstance(error, DAMAGED_ZIP_ERRORS):
        message = f"{path} is damaged or not an SB3 model zip ({type(error).__name__}: {message}); save the model again"
    if path in message:
        return CommandError(message if flag == "MODEL" else f"{flag}: {message}")
    return CommandError(f"{flag} {path}: {message}")


def _existing_zip(path: str, what: str) -> str:
    # SB3 appends ".zip" to a path without it
    if not (Path(path).is_file() or Path(path + ".zip").is_file()):
        raise CommandError(f"{what} {path} does not exist")
    return path


def make_raw_env(env_id: str, seed: int | None = None) -> Any:
    """
    The raw (not LazyAct-wrapped) env of a gymnasium id, monitored, in a one-env ``DummyVecEnv``; MinAtar ids
    (``MinAtar/...``) are registered first.

    :param env_id: Gymnasium env id
    :param seed: Seed of the first reset (None: unseeded)
    :return: The VecEnv
    """
    import gymnasium as gym
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    if env_id.startswith("MinAtar/") and env_id not in gym.registry:
        try:
            from minatar.gym import register_envs
        except ImportError as error:
            raise CommandError(f"--env {env_id} needs the minatar package (pip install minatar): {error}") from error
        register_envs()
    try:
        env = gym.make(env_id)
    except gym.error.Error as error:
        raise CommandError(f"--env {env_id!r} cannot be made: {error}") from error
    vec_env = DummyVecEnv([lambda: Monitor(env)])
    if seed is not None:
        vec_env.seed(seed)
    return vec_env


def load_lazy_model(path: str) -> Any:
    """
    Load a single-agent lazy model for evaluation: a LazyIMPALA zip (it has V-trace settings) with
    :meth:`sb3_lazyact.impala.LazyIMPALA.load` (on its saved env id, needs no Ray), anything else with
    :meth:`sb3_lazyact.LazyPPO.load`.

    :param path: The zip
    :return: The model, on the CPU
    """
    from sb3_lazyact.ppo import LazyPPO
    from sb3_lazyact.ppo.lazy_ppo import read_model_data

    if "vtrace_rho_bar" in read_model_data(path, device="cpu"):
        from sb3_lazyact.impala import LazyIMPALA

        return LazyIMPALA.load(path, device="cpu")
    return LazyPPO.load(path, device="cpu")


def run_eval(args: argparse.Namespace) -> str:
    """
    The ``eval`` subcommand: evaluate a LazyPPO (and optionally a plain PPO beside it) on the raw env.

    :param args: Parsed arguments
    :return: The report to print
    :raises CommandError: for a missing or wrong model file, an unknown env or mismatched spaces
    """
    from stable_baselines3 import PPO

    from sb3_lazyact.common.evaluation import evaluate_lazy_policy, format_evaluation_table

    try:
        model = load_lazy_model(_existing_zip(args.model, "MODEL"))
    except (ValueError, FileNotFoundError, *DAMAGED_ZIP_ERRORS) as error:  # not a zip, not a LazyPPO model, damaged
        raise _load_error("MODEL", args.model, error) from error
    baseline = None
    if args.baseline is not None:
        from stable_baselines3.common.save_util import load_from_zip_file

        path = _existing_zip(args.baseline, "--baseline")
        try:
            data, _, _ = load_from_zip_file(path, device="cpu", load_data=True)
            if data is not None and "max_skip" in data:
                raise CommandError(f"--baseline must be a plain PPO model, {args.baseline} is a LazyPPO model")
            baseline = PPO.load(path, device="cpu")
        except (ValueError, FileNotFoundError, *DAMAGED_ZIP_ERRORS) as error:  # not a zip, not an SB3 model, damaged
            raise _load_error("--baseline", args.baseline, error) from error

    suffix = " (int8)" if args.quantize else ""
    options = dict(n_eval_episodes=args.episodes, deterministic=not args.stochastic, quantize=args.quantize)
    rows = []
    try:
        rows.append((type(model).__name__ + suffix, evaluate_lazy_policy(model, make_raw_env(args.env, args.seed), **options)))
        if baseline is not None:
            rows.append(("PPO" + suffix, evaluate_lazy_policy(baseline, make_raw_env(args.env, args.seed), **options)))
    except ValueError as error:
        raise CommandError(str(error)) from error

    mode = "stochastic" if args.stochastic else "deterministic"
    quantized = ", int8 dynamic quantisation of the Linear layers" if args.quantize else ""
    lines = [
        f"{args.model} on {args.env}: {args.episodes} episodes, {mode}, env seed {args.seed}, "
        f"torch threads {th.get_num_threads()}{quantized}",
        "",
        format_evaluation_table(rows),
    ]
    if baseline is not None:
        lines += ["", format_per_step_comparison(rows[0][1], rows[1][1])]
    if args.quantize:
        lines += ["", "FLOPs are those of the float model: torch.utils.flop_counter does not count int8 kernels."]
    return "\n".join(lines)


def format_per_step_comparison(lazy: dict[str, Any], baseline: dict[str, Any]) -> str:
    """
    The line comparing a LazyPPO evaluation with a PPO one: FLOPs and inference time per primitive step (totals
    over episodes of different lengths would make a policy that fails sooner look cheaper).

    :param lazy: ``evaluate_lazy_policy`` result of the LazyPPO
    :param baseline: ``evaluate_lazy_policy`` result of the PPO
    :return: The line
    """
    from sb3_lazyact.common.evaluation import per_step_ratio

    flops_ratio = per_step_ratio(lazy, baseline, "flops")
    time_ratio = per_step_ratio(lazy, baseline, "inference_seconds")
    return (
        f"LazyPPO / PPO per primitive step: FLOPs {flops_ratio:.3f}, inference time {time_ratio:.3f} "
        f"(physical limit 1 - SR = {1.0 - lazy['skip_ratio']:.3f})"
    )


def _env_kwarg(text: str) -> tuple[str, Any]:
    # rl-zoo's KEY:VALUE convention (--env-kwargs N:5 max_cycles:25), the value a Python literal
    key, separator, value = text.partition(":")
    if not separator or not key:
        raise argparse.ArgumentTypeError(f"expected KEY:VALUE (e.g. N:5), got {text!r}")
    try:
        return key, ast.literal_eval(value)
    except (ValueError, SyntaxError):
        return key, value


def run_grid(args: argparse.Namespace) -> str:
    """
    The ``grid`` subcommand: run one evaluation episode of a saved LazyMAPPO and save its decision grid (agents
    x primitive steps, filled where the agent ran inference) as PNG.

    :param args: Parsed arguments
    :return: The report to print
    :raises CommandError: for a missing or unreadable model file, an unknown env or mismatched spaces
    """
    from sb3_lazyact.mappo import LazyMAPPO, evaluate_lazy_mappo, plot_decision_grid
    from sb3_lazyact.zoo import make_parallel_env_fn

    if not Path(args.model).is_file():
        raise CommandError(f"MODEL: no such file: {args.model}")
    try:
        env_fn = make_parallel_env_fn(args.env, dict(args.env_kwargs or []))
        model = LazyMAPPO.load(args.model, env_fn, n_envs=1)
    except (ValueError, TypeError) as error:
        raise CommandError(str(error)) from error
    except (KeyError, RuntimeError, pickle.UnpicklingError) as error:
        raise CommandError(f"MODEL: {args.model} is not a LazyMAPPO model saved with model.save() ({error})") from error
    try:
        result = evaluate_lazy_mappo(
            model, env_fn, n_eval_episodes=1, deterministic=not args.stochastic, seed=args.seed, return_decision_grids=True
        )
    except ValueError as error:
        raise CommandError(str(error)) from error
    grid = result["decision_grids"][0]
    agents = list(model.env.possible_agents)
    mode = "stochastic" if args.stochastic else "deterministic"
    title = (
        f"{args.env}, {mode}, seed {args.seed}: return {result['mean_reward']:.1f}, "
        f"skip ratio {result['skip_ratio']:.2f}, inference in {grid.mean():.0%} of agent-steps"
    )
    path = plot_decision_grid(grid, args.output, agent_names=agents, title=title)
    return (
        f"{title}\n{result['inferences']} inferences over {result['agent_steps']} agent-steps "
        f"({len(agents)} agents x {grid.shape[1]} steps); wrote {path}"
    )


def build_parser() -> argparse.ArgumentParser:
    """:return: The parser of ``python -m sb3_lazyact``"""
    parser = argparse.ArgumentParser(prog="python -m sb3_lazyact", description="sb3-lazyact command line")
    commands = parser.add_subparsers(dest="command", required=True)
    commands.add_parser("train", help="rl-zoo training with lazy_ppo registered (rl-zoo's flags; see sb3_lazyact.zoo)")
    commands.add_parser("enjoy", help="rl-zoo's enjoy with lazy_ppo registered (rl-zoo's flags)")
    demo = commands.add_parser("demo", help="pre-train PPO on CartPole-v1, convert to LazyPPO, fine-tune, evaluate")
    demo.add_argument("--target-skip-ratio", type=_finite_float, default=0.8, help="eps, in [0, 0.9) (K = 9; default 0.8)")
    demo.add_argument("--seed", type=_non_negative_int, default=0)
    demo.add_argument("--pretrain-timesteps", type=_positive_int, default=100_000, help="primitive steps, >= 1")
    demo.add_argument("--finetune-timesteps", type=_positive_int, default=100_000, help="primitive steps, >= 1")
    demo.add_argument("--episodes", type=_positive_int, default=20, help="evaluation episodes, >= 1")
    demo.add_argument("--threads", type=_positive_int, default=1, help="torch threads (1 is fastest on small shared machines)")

    evaluate = commands.add_parser(
        "eval",
        help="evaluate a saved LazyPPO on the raw env: return, skip ratio, inferences, FLOPs, inference time",
        description="Evaluate a saved LazyPPO model on the raw env (gym.make(ENV)) with the action-queue runner.",
    )
    evaluate.add_argument("model", metavar="MODEL.zip", help="a LazyPPO model saved with model.save()")
    evaluate.add_argument("--env", required=True, help="gymnasium env id (MinAtar/... ids are registered for you)")
    evaluate.add_argument("--episodes", type=_positive_int, default=10, help="episodes to run (default 10)")
    evaluate.add_argument("--baseline", metavar="PPO.zip", help="a plain SB3 PPO model to evaluate beside it")
    evaluate.add_argument("--quantize", action="store_true", help="act with int8 dynamic quantisation of the Linear layers")
    evaluate.add_argument("--stochastic", action="store_true", help="sample actions instead of taking the mode")
    evaluate.add_argument("--seed", type=_non_negative_int, default=0, help="seed of the env's first reset (default 0)")
    evaluate.add_argument("--threads", type=_positive_int, default=1, help="torch threads (default 1)")

    grid = commands.add_parser(
        "grid",
        help="save the decision grid (agents x steps, filled where the agent ran inference) of a LazyMAPPO as PNG",
        description="Run one evaluation episode of a saved LazyMAPPO model and save its decision grid as PNG.",
    )
    grid.add_argument("model", metavar="MODEL", help="a LazyMAPPO model saved with model.save()")
    grid.add_argument("--env", required=True, help="PettingZoo env: module path (mpe2.simple_spread_v3) or short name")
    grid.add_argument(
        "--env-kwargs", type=_env_kwarg, nargs="*", metavar="KEY:VALUE", help="arguments of parallel_env (e.g. N:5)"
    )
    grid.add_argument("--output", default="decision_grid.png", help="PNG path (default decision_grid.png)")
    grid.add_argument("--stochastic", action="store_true", help="sample actions instead of taking the mode")
    grid.add_argument("--seed", type=_non_negative_int, default=0, help="seed of the episode's reset (default 0)")
    grid.add_argument("--threads", type=_positive_int, default=1, help="torch threads (default 1)")
    return parser


def _check_demo_arguments(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    # checks that need the demo's K: before the minutes of training, in argparse's error style (exit status 2)
    import inspect

    from sb3_lazyact.common.lagrangian import check_target_skip_ratio
    from sb3_lazyact.quickstart import finetune_lazy

    max_skip = inspect.signature(finetune_lazy).parameters["max_skip"].default
    try:
        check_target_skip_ratio(args.target_skip_ratio, max_skip)
    except ValueError as error:
        parser.error(f"argument --target-skip-ratio: {error} (the demo fine-tunes with max_skip={max_skip})")


def main(argv: list[str] | None = None) -> int:
    """
    Entry point of ``python -m sb3_lazyact``.

    :param argv: Arguments (default: ``sys.argv[1:]``)
    :return: Exit status (2 for a user error, printed without a traceback)
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in ("train", "enjoy"):
        # rl-zoo's own command lines (see sb3_lazyact.zoo): its flags are parsed by rl-zoo
        from sb3_lazyact.zoo import main as zoo_main

        zoo_main(argv)
        return 0
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command == "demo":
        _check_demo_arguments(parser, args)
    th.set_num_threads(args.threads)
    if args.command == "demo":
        from sb3_lazyact.quickstart import format_demo, run_demo

        result = run_demo(
            target_skip_ratio=args.target_skip_ratio,
            seed=args.seed,
            pretrain_timesteps=args.pretrain_timesteps,
            finetune_timesteps=args.finetune_timesteps,
            n_eval_episodes=args.episodes,
        )
        print(format_demo(result))
    elif args.command in ("eval", "grid"):
        try:
            print(run_eval(args) if args.command == "eval" else run_grid(args))
        except CommandError as error:
            print(f"error: {error}", file=sys.stderr)
            return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
