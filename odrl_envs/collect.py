"""Command line for building the project's data: behaviour policies, source and target datasets.

    python -m odrl_envs.collect behaviour --robot HalfCheetah
    python -m odrl_envs.collect policies
    python -m odrl_envs.collect source --robot HalfCheetah --transitions 1000000
    python -m odrl_envs.collect target --task HalfCheetah-gravity-0.5 --transitions 5000

`source` and `target` write into the data store (``$ODRL_DATA_DIR`` or the user cache directory)
under the name ``odrl_envs.datasets.load`` looks for, or to ``--out``; an existing file is never
overwritten unless ``--overwrite`` is given.
"""

from __future__ import annotations

import argparse
import os
import sys

from odrl_envs.argtypes import cli_int
from odrl_envs.atomic import check_writable_dir
from odrl_envs.datasets import write_dataset
from odrl_envs.datasets.behaviour import format_policy_table, policy_table_row, train_behaviour, warm_start_config
from odrl_envs.datasets.collection import (
    DEFAULT_FINETUNE_STEPS,
    DEFAULT_SOURCE_ENVS,
    EXPERT_FINETUNE_STEPS,
    collect_source,
    collect_target,
    default_finetune_steps,
)
from odrl_envs.datasets.shipped import BehaviourConfig, default_export_dir, shipped_robots
from odrl_envs.datasets.store import dataset_path, default_target_policy, target_quality_note
from odrl_envs.tasks import resolve_task_id

_COUNT = cli_int(1, 100_000_000)
_SEED = cli_int(0, 2**31 - 1)
_THREADS = cli_int(1, 512)
_EVAL_EVERY = cli_int(100, 10_000_000)  # behaviour.MIN_EVAL_EVERY; not imported here, since that module loads torch


def _behaviour(args) -> int:
    import torch

    torch.set_num_threads(args.threads)
    if (args.robot is None) == (args.task is None):
        raise ValueError("name either --robot R (a policy of the source world) or --task T (one of a target world), not both")
    if (args.eval_episodes is not None or args.eval_every is not None) and args.select == "deterministic":
        raise ValueError("--eval-episodes and --eval-every set the evaluations of --select data or expert; add one or drop them")
    episodes = {} if args.eval_episodes is None else {"eval_episodes": args.eval_episodes}
    if args.eval_every is not None:
        episodes["eval_every"] = args.eval_every
    if args.select == "expert" and args.task is None:
        raise ValueError("--select expert trains a target-world expert policy; name its world with --task T instead of --robot")
    if args.task is not None:
        if args.select == "deterministic":
            raise ValueError(f"--task {args.task}: a target-world policy is selected by its data's score; add --select "
                             "data (ODRL's medium quality) or --select expert")
        matching = BehaviourConfig.matching_target_expert if args.select == "expert" else BehaviourConfig.matching_target_medium
        config = matching(args.task, seed=args.seed, max_timesteps=args.max_timesteps, **episodes)
    elif args.select == "data":
        config = BehaviourConfig.matching_d4rl(args.robot, seed=args.seed, max_timesteps=args.max_timesteps, **episodes)
    else:
        config = BehaviourConfig(robot=args.robot, seed=args.seed, max_timesteps=args.max_timesteps)
    if args.init_from:
        config = warm_start_config(config, args.init_from)
    mode = {"data": "-data", "expert": "-expert"}.get(args.select, "")  # the selections are different runs
    mode += "-warm" if args.init_from else ""
    name = config.world or config.robot
    run_dir = args.run_dir or os.path.join(".behaviour_runs", f"{name}{mode}-seed{args.seed}")
    export_dir = args.export_dir or default_export_dir(config)
    record = train_behaviour(config, run_dir, export_dir=export_dir, init_dir=args.init_from)
    print(
        f"{name}: {config.target_quality or 'medium'} policy at {record['timesteps']} steps, {record['config']['eval_actions']} return "
        f"{sum(record['eval_returns']) / len(record['eval_returns']):.1f}, normalized score "
        f"{record['eval_normalized_score']:.1f} ({config.env_id}'s reference returns); written to {export_dir}"
    )
    return 0


def _policies(args) -> int:
    import torch

    torch.set_num_threads(args.threads)
    robots = args.robots or shipped_robots()
    print(format_policy_table([policy_table_row(r, data_transitions=args.transitions) for r in robots]))
    return 0


def _report(path: str, meta: dict) -> None:
    size = os.path.getsize(path)
    score = meta.get("normalized_score")
    print(
        f"{meta['kind']} dataset of {meta['task']}: {path} ({size / 2**20:.1f} MiB), "
        f"{meta['n_transitions']} transitions, {meta['n_episodes']} episodes "
        f"({meta.get('n_complete_episodes', meta['n_episodes'])} ended by the world), "
        f"mean return {meta['return_mean']:.1f} +- {meta['return_std']:.1f}, normalized score "
        f"{'n/a' if score is None else f'{score:.1f}'}"
    )


def _check_out(path: str, overwrite: bool) -> None:
    """Refuse before collecting for minutes: an existing file (unless --overwrite), a directory, or
    a place that cannot be written."""

    if os.path.isdir(path):
        raise ValueError(f"--out {path} is a directory; name the .hdf5 file to write")
    if os.path.exists(path) and not overwrite:
        raise ValueError(f"{path} exists; pass --overwrite to replace it, or --out for another file")
    check_writable_dir(os.path.dirname(os.path.abspath(path)), "the output directory",
                       "pass --out somewhere writable or set ODRL_DATA_DIR")


def _source(args) -> int:
    import torch

    torch.set_num_threads(args.threads)
    path = args.out or dataset_path(args.robot, "source", args.transitions, args.seed)
    _check_out(path, args.overwrite)
    ds = collect_source(
        args.robot, args.transitions, seed=args.seed, n_envs=args.n_envs, policy_dir=args.policy_dir, workers=args.workers
    )
    meta = write_dataset(path, ds, ds.metadata)
    _report(path, meta)
    return 0


def _target(args) -> int:
    import torch

    torch.set_num_threads(args.threads)

    args.task = resolve_task_id(args.task)
    if args.task.endswith("-source"):
        raise ValueError(f"--task {args.task} is a source world; target data need a target task such as "
                         "HalfCheetah-gravity-0.5 (source data: `collect source --robot ROBOT`)")

    target_policy = default_target_policy(args.task, args.quality, args.finetune_steps, args.policy_dir)
    if target_policy is not None:  # the store's data of this task and quality: its target-world policy as it is
        args.finetune_steps, args.policy_dir = 0, target_policy
    if args.finetune_steps is None:
        args.finetune_steps = default_finetune_steps(args.quality)
    if args.quality == "random":
        args.finetune_steps = 0
    path = args.out or dataset_path(args.task, "target", args.transitions, args.seed,
                                    None if target_policy else args.finetune_steps, quality=args.quality)
    _check_out(path, args.overwrite)
    ds = collect_target(
        args.task,
        args.transitions,
        quality=args.quality,
        finetune_steps=args.finetune_steps,
        seed=args.seed,
        n_envs=args.n_envs,
        policy_dir=args.policy_dir,
        workers=args.workers,
    )
    meta = write_dataset(path, ds, ds.metadata)
    _report(path, meta)
    if args.finetune_steps:
        print(f"fine-tuned {args.finetune_steps} SAC steps in {meta['finetune_wall_s']:.0f} s before collecting")

    note = target_quality_note(meta)
    if note:
        print(f"note: {note}", file=sys.stderr)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m odrl_envs.collect", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    b = sub.add_parser("behaviour", help="train a medium SAC behaviour policy in a source or target world (resumable)")
    b.add_argument("--robot", default=None, choices=["HalfCheetah", "Hopper", "Walker2d", "Ant"],
                   help="train in this robot's source world")
    b.add_argument("--task", default=None,
                   help="train in this target world instead (with --select data: until its sampled actions score "
                        "a third of the way from random to expert, ODRL's medium target quality; with --select "
                        "expert: until they score near the expert return, 100 +- 8)")
    b.add_argument("--seed", type=_SEED, default=0)
    b.add_argument("--max-timesteps", type=_COUNT, default=1_000_000)
    b.add_argument("--run-dir", default=None, help="checkpoints and logs (default .behaviour_runs/ROBOT-seedN or TASK-..., ROBOT-data-seedN with --select data)")
    b.add_argument("--export-dir", default=None, help="where the finished policy goes (default: inside the package, policies/ROBOT, policies/targets/TASK or, with --select expert, policies/experts/TASK)")
    b.add_argument("--threads", type=_THREADS, default=1, help="torch CPU threads")
    b.add_argument("--select", choices=["deterministic", "data", "expert"], default="deterministic",
                   help="deterministic: stop when the mean-action score is medium [35, 65]; data: when the "
                        "sampled-action score (what the data hold) reaches D4RL's medium-v2 dataset score +- 8 "
                        "(with --task: ODRL's medium target quality); expert (with --task): ODRL's expert quality")
    b.add_argument("--eval-episodes", type=cli_int(1, 1000), default=None,
                   help="episodes per evaluation with --select data or expert (default 30)")
    b.add_argument("--eval-every", type=_EVAL_EVERY, default=None,
                   help="SAC steps between evaluations with --select data or expert (default 10,000; fewer for a warm start "
                        "that crosses the band within a few thousand steps)")
    b.add_argument("--init-from", default=None, metavar="POLICY_DIR",
                   help="start from this policy directory's weights (e.g. the shipped one, copied first: the export "
                        "replaces it) instead of from scratch; its replay buffer starts with its own actions")
    b.set_defaults(func=_behaviour)

    pol = sub.add_parser("policies", help="measure the shipped behaviour policies (the README's table)")
    pol.add_argument("--robots", nargs="+", default=None, choices=["HalfCheetah", "Hopper", "Walker2d", "Ant"])
    pol.add_argument("--transitions", type=_COUNT, default=1_000_000,
                     help="source data collected (16 envs, as the data store does) to score each policy (D4RL's size)")
    pol.add_argument("--threads", type=_THREADS, default=1, help="torch CPU threads")
    pol.set_defaults(func=_policies)

    s = sub.add_parser("source", help="roll the medium policy out in {Robot}-source (stochastic actions)")
    s.add_argument("--robot", required=True, choices=["HalfCheetah", "Hopper", "Walker2d", "Ant"])
    s.add_argument("--transitions", type=_COUNT, default=1_000_000)
    s.add_argument("--seed", type=_SEED, default=0)
    s.add_argument("--n-envs", type=cli_int(1, 1024), default=DEFAULT_SOURCE_ENVS, help="vectorized envs (changes the data)")
    s.add_argument("--policy-dir", default=None, help="behaviour policy directory (default: the shipped one)")
    s.add_argument("--out", default=None, help="output hdf5 (default: the data store's file)")
    s.add_argument("--overwrite", action="store_true", help="replace an existing output file")
    s.add_argument("--threads", type=_THREADS, default=1, help="torch CPU threads")
    s.add_argument(
        "--workers", type=cli_int(1, 256), default=None,
        help="processes stepping the envs (default: one per core from 20,000 transitions; the data do not depend on it)",
    )
    s.set_defaults(func=_source)

    t = sub.add_parser("target", help="fine-tune the medium policy in a target world, then collect there")
    t.add_argument("--task", required=True, help="target task id, e.g. HalfCheetah-gravity-0.5")
    t.add_argument("--transitions", type=_COUNT, default=5_000)
    t.add_argument("--quality", default="medium", choices=["random", "medium", "expert"],
                   help="ODRL's target qualities: uniform actions, a medium policy, or an expert one (a long "
                        "fine-tuning where no expert policy ships)")
    t.add_argument(
        "--finetune-steps", type=cli_int(0, 100_000_000), default=None,
        help="SAC steps of the source policy in the target world before collecting (default for medium and "
             "expert: the task's shipped target-world policy of that quality as it is where one ships, else "
             f"{DEFAULT_FINETUNE_STEPS} for medium and {EXPERT_FINETUNE_STEPS} for expert; 0: the source policy as is)",
    )
    t.add_argument("--seed", type=_SEED, default=0)
    t.add_argument("--n-envs", type=cli_int(1, 1024), default=None, help="vectorized envs (default: one per 1000 transitions, <= 8)")
    t.add_argument("--policy-dir", default=None, help="behaviour policy directory (default: the shipped one)")
    t.add_argument("--out", default=None, help="output hdf5 (default: the data store's file)")
    t.add_argument("--overwrite", action="store_true", help="replace an existing output file")
    t.add_argument("--threads", type=_THREADS, default=1, help="torch CPU threads")
    t.add_argument(
        "--workers", type=cli_int(1, 256), default=None,
        help="processes stepping the envs (default: one per core from 20,000 transitions; the data do not depend on it)",
    )
    t.set_defaults(func=_target)
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, KeyError, OSError) as exc:  # bad task, unwritable output, damaged policy files
        msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        print(f"python -m odrl_envs.collect: error: {msg}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
