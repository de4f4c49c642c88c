"""What a prior's training costs on this CPU: one training step at the cpu preset's batch, in
float32 and in bfloat16 autocast, at the preset's width and wider ones, and the wall time of a
training run of a given length from it.

    python benchmarks/bench_prior_training.py                                  # HalfCheetah, 1 and 2 threads
    python benchmarks/bench_prior_training.py --widths 32 64 --steps 5000 15000 30000

The step is ``train_prior``'s (loss, AdamW, EMA), on random segments of the robot's horizon, median
of ``--reps``. bfloat16 is timed only where it is native (``cedge_agent.runtime.precision``): emulated, it
is 10-20x slower and no preset uses it. Printed per case: ms per step, segments per second, and the
hours that each ``--steps`` budget takes at that rate (the model-error probes of a real run, a few
seconds every 500 steps, are not included).
"""

from __future__ import annotations

import argparse
import os

import torch
from bench_peer_training import DIMS, our_steps

from cedge_agent.experiments.presets import make_config
from cedge_agent.runtime.memory import keep_freed_memory
from cedge_agent.runtime.precision import native_bfloat16


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--robot", default="HalfCheetah", choices=sorted(DIMS))
    ap.add_argument("--widths", nargs="+", type=int, default=[32, 64], help="prior base_channels")
    ap.add_argument("--threads", nargs="+", type=int, default=[1, 2])
    ap.add_argument("--steps", nargs="+", type=int, default=[5_000, 15_000],
                    help="training lengths to price at the measured rate")
    ap.add_argument("--reps", type=int, default=15)
    args = ap.parse_args()
    torch.set_flush_denormal(True)
    keep_freed_memory()  # as train.py runs (cedge_agent.runtime.memory)
    batch = make_config("cpu", args.robot).prior.batch_size
    dtypes = ["float32", "bfloat16"] if native_bfloat16("cpu") else ["float32"]
    print(f"{args.robot}, batch {batch} (the cpu preset's), load average {os.getloadavg()[0]:.2f}, native "
          f"bfloat16: {native_bfloat16('cpu')}; median of {args.reps} steps")
    for threads in args.threads:
        torch.set_num_threads(threads)
        for width in args.widths:
            for dtype in dtypes:
                ms, _ = our_steps(args.robot, batch, dtype, args.reps, width=width)
                hours = ", ".join(f"{n:,} steps {n * ms / 3.6e6:.2f} h" for n in args.steps)
                print(f"  threads {threads}, width {width}, {dtype}: {ms:.1f} ms/step, {batch / ms * 1e3:,.0f} "
                      f"segments/s; {hours}", flush=True)


if __name__ == "__main__":
    main()
