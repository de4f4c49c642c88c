"""The U-Net's 'same' temporal convolution: our one-matmul (im2col) form against torch's conv1d.

    python benchmarks/bench_conv.py                      # 1 thread, float32 and bfloat16
    python benchmarks/bench_conv.py --threads 2 --rows 64 640

Shapes are the prior's levels (kernel 5): HalfCheetah (H = 4) 32/128/256 channels at L = 4/2/1,
Walker2d and Hopper (H = 32) 32/64/128/256 at L = 32/16/8/4; rows 64 (one env's 64 candidates,
or a training batch) and 640 (10 envs). Each is timed forward only (the denoiser at sampling)
and forward + backward (training, and the energies' gradients in guidance), in the layout the
U-Net keeps, (B, L, C): torch's kernel pays the transposes in and out. Printed: ms per call of
each path, the path ``TemporalConv`` takes (``conv_path``), and whether it is the faster one.
"""

from __future__ import annotations

import argparse
import os
import sys

import torch

from cedge_agent.models.nets import TemporalConv, conv_path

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


if __name__ == "__main__":
    main()
