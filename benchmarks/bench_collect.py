"""Collection throughput (transitions/s) and SAC fine-tuning rate (steps/s) on this machine.

    python benchmarks/bench_collect.py                    # all robots, 16 envs, 1 and 2 workers, 60,000 transitions
    python benchmarks/bench_collect.py --robots Hopper --n-envs 8 16 32 --transitions 50000

Uses the shipped medium policy of a robot where one exists, else a freshly initialised SAC of the
same architecture (same forward cost; a random-weights Hopper falls sooner, so it resets more
often than a medium one). Each rate includes starting the worker processes and gathering their
episodes. Target: >= 5,000 transitions/s on 2 cores. The fine-tuning rate fixes
the default number of fine-tune steps (one target <= 10 minutes).
"""

from __future__ import annotations

import argparse
import os
import time

import gymnasium
import torch

import odrl_envs  # noqa: F401
from odrl_envs.datasets import shipped as S
from odrl_envs.datasets.collection import DEFAULT_FINETUNE_STEPS, BatchedActor, finetune, rollout
from odrl_envs.tasks import ROBOTS


def policy_for(robot: str):
    if os.path.exists(os.path.join(S.POLICY_DIR, robot, S.WEIGHTS_FILE)):
        model, _ = S.load_behaviour_policy(robot)
        return model, "shipped medium policy"
    config = S.BehaviourConfig(robot=robot, buffer_size=1_000)
    return S.build_sac(config, gymnasium.make(S.source_env_id(robot))), "freshly initialised SAC"


def _env_only_rate(robot: str, n_envs: int, n: int) -> float:
    """Transitions/s of the same vectorized envs under uniform random actions and no policy."""
    envs = gymnasium.vector.SyncVectorEnv(
        [lambda: gymnasium.make(f"{robot}-source") for _ in range(n_envs)],
        autoreset_mode=gymnasium.vector.AutoresetMode.SAME_STEP,
    )
    envs.reset(seed=0)
    envs.action_space.seed(0)
    actions = [envs.action_space.sample() for _ in range(64)]
    started = time.perf_counter()
    steps = max(1, n // n_envs)
    for t in range(steps):
        envs.step(actions[t % 64])
    wall = time.perf_counter() - started
    envs.close()
    return steps * n_envs / wall


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", nargs="+", default=list(ROBOTS))
    parser.add_argument("--n-envs", nargs="+", type=int, default=[16])
    parser.add_argument("--workers", nargs="+", type=int, default=[1, 2])
    parser.add_argument("--transitions", type=int, default=60_000)
    parser.add_argument("--finetune-steps", type=int, default=300, help="0 skips the fine-tuning measurement")
    parser.add_argument("--threads", type=int, default=1, help="torch threads for fine-tuning (the CLI's default)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch threads {torch.get_num_threads()}, cpu count {os.cpu_count()}")
    for robot in args.robots:
        model, what = policy_for(robot)
        for n_envs in args.n_envs:
            envs_only = _env_only_rate(robot, n_envs, args.transitions // 6)
            print(f"source {robot:11s} n_envs={n_envs:3d}: env stepping alone, one process {envs_only:.0f}/s ({what})")
            for workers in args.workers:
                actor = BatchedActor(model, seed=0)
                rollout(actor, f"{robot}-source", 2 * n_envs, n_envs=n_envs, progress=False)  # warm-up
                started = time.perf_counter()
                arrays, stats = rollout(
                    actor, f"{robot}-source", args.transitions, n_envs=n_envs, seed=0, progress=False, workers=workers
                )
                wall = time.perf_counter() - started
                n = len(arrays["rewards"])
                print(
                    f"source {robot:11s} n_envs={n_envs:3d} workers={workers}: {n / wall:8.0f} transitions/s "
                    f"({n} in {wall:.2f} s, {len(stats['returns'])} finished episodes)"
                )
    if args.finetune_steps:
        robot = args.robots[0]
        task = next((t for t in gymnasium.registry if t.startswith(f"{robot}-gravity")), f"{robot}-source")
        model, what = policy_for(robot)
        model.set_env(gymnasium.make(task))
        started = time.perf_counter()
        finetune(model, task, args.finetune_steps, warmup=1_000, progress=False)
        wall = time.perf_counter() - started
        rate = args.finetune_steps / wall
        print(
            f"fine-tune SAC in {task}: {rate:.1f} steps/s ({args.finetune_steps} steps + 1000 warm-up in {wall:.1f} s); "
            f"default {DEFAULT_FINETUNE_STEPS} steps -> about {DEFAULT_FINETUNE_STEPS / rate / 60:.1f} min per target"
        )


if __name__ == "__main__":
    main()
