"""Command line for building the project's data: behaviour policies, source and target datasets.

    python -m odrl_envs.collect behaviour --robot HalfCheetah
"""

from __future__ import annotations

import argparse
import os
import sys


def _behaviour(args) -> int:
    import torch

    from odrl_envs.datasets.behaviour import BehaviourConfig, train_behaviour

    torch.set_num_threads(args.threads)
    config = BehaviourConfig(robot=args.robot, seed=args.seed, max_timesteps=args.max_timesteps)
    run_dir = args.run_dir or os.path.join(".behaviour_runs", f"{args.robot}-seed{args.seed}")
    record = train_behaviour(config, run_dir, export_dir=args.export_dir)
    print(
        f"{args.robot}: medium policy at {record['timesteps']} steps, deterministic return "
        f"{sum(record['eval_returns']) / len(record['eval_returns']):.1f}, normalized score "
        f"{record['eval_normalized_score']:.1f} (D4RL reference); written to "
        f"{args.export_dir or 'the package policies/' + args.robot}"
    )
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m odrl_envs.collect", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    b = sub.add_parser("behaviour", help="train a medium SAC behaviour policy in a source world (resumable)")
    b.add_argument("--robot", required=True, choices=["HalfCheetah", "Hopper", "Walker2d", "Ant"])
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--max-timesteps", type=int, default=1_000_000)
    b.add_argument("--run-dir", default=None, help="checkpoints and logs (default .behaviour_runs/ROBOT-seedN)")
    b.add_argument("--export-dir", default=None, help="where the finished policy goes (default: inside the package)")
    b.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    b.set_defaults(func=_behaviour)
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
