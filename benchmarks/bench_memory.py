"""What handing freed memory back to the operating system costs here, and what keeping it saves.

    python benchmarks/bench_memory.py                      # page faults, then a Walker2d decision
    python benchmarks/bench_memory.py --robot HalfCheetah --envs 1 10

1. Faulting memory back in: a 512 MiB block is freed and touched again at once and after a pause,
   with glibc's defaults (the block is unmapped at free) and with ``keep_freed_memory`` (it stays
   in the heap). On a VM that reports free pages to its host, the paused re-touch is slow.
2. A planner decision (paper-size networks, 64 candidates x 20 steps, bfloat16 compiled, 2
   threads) in ONE process: timed with glibc's defaults, then with freed memory kept, so the
   process's CPU speed is the same for both (it varies between processes on a shared VM).
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time

import numpy as np
import torch

from cedge_agent.runtime.memory import keep_freed_memory

TOUCH = r"""
import sys, time
import numpy as np
if sys.argv[1] == "kept":
    from cedge_agent.runtime.memory import keep_freed_memory
    keep_freed_memory()
n = 512 * 2**20 // 8
a = np.ones(n); del a
t = time.perf_counter(); a = np.ones(n); at_once = time.perf_counter() - t; del a
time.sleep(float(sys.argv[2]))
t = time.perf_counter(); a = np.ones(n); later = time.perf_counter() - t
print(f"{at_once:.3f} {later:.3f}")
"""


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--robot", default="Walker2d")
    ap.add_argument("--envs", nargs="+", type=int, default=[10])
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--pause", type=float, default=5.0, help="seconds between freeing and touching again")
    ap.add_argument("--decision-pause", type=float, default=0.0,
                    help="seconds between decisions (0: back to back, as in an evaluation)")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    print(f"re-touching a freed 512 MiB block (seconds), at once / after {args.pause:g} s:")
    for mode in ("default", "kept"):
        out = subprocess.run([sys.executable, "-c", TOUCH, mode, str(args.pause)], capture_output=True, text=True,
                             check=True, env={**os.environ, "PYTHONPATH": os.getcwd()})
        at_once, later = out.stdout.split()
        print(f"  glibc {mode:8s} {at_once} / {later}")
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    import bench_sampler

    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    p = bench_sampler.build(args.robot, "bfloat16", "paper", compiled=True)
    print(f"{args.robot}, {args.threads} threads, one process: seconds per decision (median of {args.reps})")
    obs = {n: np.random.default_rng(0).normal(size=(n, bench_sampler.DIMS[args.robot][0])).astype(np.float32)
           for n in args.envs}
    for n_env in args.envs:
        p.predict(obs[n_env])  # compilation for this batch size
    rows: dict[tuple[str, int], float] = {}
    for mode in ("glibc defaults", "freed memory kept"):  # the defaults first: keeping is for the whole process
        if mode == "freed memory kept":
            keep_freed_memory()
        for n_env in args.envs:
            times = []
            for _ in range(args.reps):
                time.sleep(args.decision_pause)
                t = time.perf_counter()
                p.predict(obs[n_env])
                times.append(time.perf_counter() - t)
            rows[mode, n_env] = statistics.median(times)
    for n_env in args.envs:
        d, k = rows["glibc defaults", n_env], rows["freed memory kept", n_env]
        print(f"  {n_env:3d} envs: glibc defaults {d:.3f}, freed memory kept {k:.3f} ({d / k:.2f}x)")
    p.close()


if __name__ == "__main__":
    main()
