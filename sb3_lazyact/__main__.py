"""Command line: ``python -m sb3_lazyact demo``."""

import argparse
import sys

import torch as th


def main(argv: list[str] | None = None) -> int:
    """
    Entry point of ``python -m sb3_lazyact``.

    :param argv: Arguments (default: ``sys.argv[1:]``)
    :return: Exit status
    """
    parser = argparse.ArgumentParser(prog="python -m sb3_lazyact", description="sb3-lazyact command line")
    commands = parser.add_subparsers(dest="command", required=True)
    demo = commands.add_parser("demo", help="pre-train PPO on CartPole-v1, convert to LazyPPO, fine-tune, evaluate")
    demo.add_argument("--target-skip-ratio", type=float, default=0.8)
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--pretrain-timesteps", type=int, default=100_000)
    demo.add_argument("--finetune-timesteps", type=int, default=100_000)
    demo.add_argument("--episodes", type=int, default=20)
    demo.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest on small shared machines)")
    args = parser.parse_args(argv)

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
    return 0


if __name__ == "__main__":
    sys.exit(main())
