"""The U-Net's 'same' temporal convolution: our one-matmul (im2col) form against torch's conv1d.

    python benchmarks/bench_conv.py                      # 1 thread, float32 and bfloat16
    python benchmarks/bench_conv.py --threads 2 --rows 64 640
    python benchmarks/bench_conv.py --training-steps Walker2d:256 HalfCheetah:1024   # whole steps, each CPU's rule

Shapes are the prior's levels (kernel 5): HalfCheetah (H = 4) 32/128/256 channels at L = 4/2/1,
Walker2d and Hopper (H = 32) 32/64/128/256 at L = 32/16/8/4; rows 64 (one env's 64 candidates,
or a training batch) and 640 (10 envs). Each is timed forward only (the denoiser at sampling)
and forward + backward (training, and the energies' gradients in guidance), in the layout the
U-Net keeps, (B, L, C): torch's kernel pays the transposes in and out. Printed: ms per call of
each path, the path ``TemporalConv`` takes (``conv_path``), and whether it is the faster one.

``--training-steps ROBOT:BATCH`` also times whole float32 training steps of the prior and of the
return energy (``bench_peer_training.our_steps``: loss, optimizer, EMA) under the rule of an AVX-512
CPU and of a narrower one, in alternating rounds in one process (this VM's speed drifts between
processes and over minutes, so only interleaved rounds compare the two).
"""

from __future__ import annotations

import argparse
import os
import sys

import torch

import cedge_agent.nets as nets
from cedge_agent.nets import TemporalConv, conv_path

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_energies import ms  # noqa: E402  (the benchmarks' timing helper: 3 warm-ups, mean of reps)

LEVELS = {"HalfCheetah": [(4, 32), (2, 128), (1, 256)], "Walker2d": [(32, 32), (16, 64), (8, 128), (4, 256)]}


def _paths(conv: TemporalConv, x: torch.Tensor, backward: bool):
    def ours():
        y = conv.im2col(x)
        if backward:
            y.sum().backward()

    def native():
        y = conv.native(x)
        if backward:
            y.sum().backward()

    return ours, native


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--rows", type=int, nargs="+", default=[64, 640])
    ap.add_argument("--dtypes", nargs="+", default=["float32", "bfloat16"], choices=["float32", "bfloat16"])
    ap.add_argument("--reps", type=int, default=20)
    ap.add_argument("--training-steps", nargs="*", default=[], metavar="ROBOT:BATCH",
                    help="whole float32 training steps under each CPU's rule, e.g. Walker2d:256")
    ap.add_argument("--rounds", type=int, default=4, help="alternating rounds of --training-steps")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    print(f"torch {torch.__version__}, CPU capability {torch.backends.cpu.get_cpu_capability()}, "
          f"{args.threads} thread(s)")
    print(f"{'robot':<12}{'dtype':<10}{'rows':>5}{'L':>4}{'C':>5}  {'pass':<9}{'im2col ms':>10}{'conv1d ms':>10}"
          f"  {'taken':<7}{'best?':<5}")
    n_ok = n_all = 0
    for dtype_name in args.dtypes:
        dtype = getattr(torch, dtype_name)
        for robot, levels in LEVELS.items():
            for rows in args.rows:
                for length, c in levels:
                    conv = TemporalConv(c, c, 5)
                    for backward in (False, True):
                        x = torch.randn(rows, length, c, requires_grad=backward)
                        conv.requires_grad_(backward)
                        ours, native = _paths(conv, x, backward)
                        with torch.set_grad_enabled(backward), torch.autocast("cpu", dtype, enabled=dtype != torch.float32):
                            t_ours, t_native = ms(ours, args.reps), ms(native, args.reps)
                            taken = conv_path(x, c, 5)
                        best = (taken == "im2col") == (t_ours <= t_native)
                        n_ok += best
                        n_all += 1
                        print(f"{robot:<12}{dtype_name:<10}{rows:>5}{length:>4}{c:>5}  "
                              f"{'fwd+bwd' if backward else 'fwd':<9}{t_ours:>10.3f}{t_native:>10.3f}  "
                              f"{taken:<7}{'yes' if best else 'NO':<5}")
    print(f"TemporalConv takes the faster path in {n_ok} of {n_all} cases")
    for spec in args.training_steps:
        training_steps(spec, args.rounds)


def training_steps(spec: str, rounds: int, reps: int = 5) -> None:
    """Median ms of the prior's and the return energy's float32 training steps under each rule."""
    from bench_peer_training import DIMS, our_steps

    robot, _, batch = spec.partition(":")
    if robot not in DIMS or not batch.isdigit():
        raise SystemExit(f"--training-steps {spec!r}: expected ROBOT:BATCH with ROBOT one of {sorted(DIMS)}")
    own = nets.CPU_CAPABILITY
    times: dict[str, list[tuple[float, float]]] = {"AVX512": [], "AVX2": []}
    try:
        for _ in range(rounds):
            for rule in times:
                nets.CPU_CAPABILITY = rule
                times[rule].append(our_steps(robot, int(batch), "float32", reps))
    finally:
        nets.CPU_CAPABILITY = own
    med = {rule: [sorted(t[i] for t in v)[len(v) // 2] for i in (0, 1)] for rule, v in times.items()}
    for rule, (p, r) in med.items():
        mark = " (this CPU's)" if own.startswith("AVX512") == (rule == "AVX512") else ""
        print(f"{robot} batch {batch}, rule of {rule}{mark}: prior step {p:.1f} ms, return-energy step {r:.1f} ms "
              f"(medians of {rounds} rounds x {reps} steps)")
    print(f"{robot} batch {batch}: the AVX2 rule takes {med['AVX2'][0] / med['AVX512'][0]:.2f}x the AVX-512 rule's "
          f"prior step and {med['AVX2'][1] / med['AVX512'][1]:.2f}x its return-energy step")


if __name__ == "__main__":
    main()
