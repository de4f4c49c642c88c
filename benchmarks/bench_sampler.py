"""Decision latency/throughput of the CEDGE planner, and how close the denoiser runs to the
machine's measured matmul throughput.

    python benchmarks/bench_sampler.py                # H=4 and H=32, 1/10 envs, float32/bfloat16
    python benchmarks/bench_sampler.py --threads 2 --robots HalfCheetah
    python benchmarks/bench_sampler.py --preset cpu    # the cpu preset's narrower return energy

Networks are the paper-size architectures with random weights (timing does not depend on the
weights); every decision is 64 candidates x 20 denoising steps with all three energies guiding.
Figures depend on the machine's load: say so when quoting them.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from cedge_agent import CEDGEPlanner
from cedge_agent.config import GuidanceConfig, make_config
from cedge_agent.data import GaussianNormalizer
from cedge_agent.diffusion import TrajectoryPrior
from cedge_agent.energies import EnergySet

DIMS = {"HalfCheetah": (17, 6), "Walker2d": (17, 6)}


def matmul_gflops(dtype: torch.dtype, n: int = 1024, reps: int = 10) -> float:
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    for _ in range(2):
        a @ b
    t = time.perf_counter()
    for _ in range(reps):
        a @ b
    return 2 * n**3 * reps / (time.perf_counter() - t) / 1e9


def build(robot: str, dtype: str, preset: str = "paper", compiled: bool = False) -> CEDGEPlanner:
    cfg = make_config(preset, robot)
    od, ad = DIMS[robot]
    torch.manual_seed(0)
    prior = TrajectoryPrior(cfg.prior, od, ad, GaussianNormalizer(torch.zeros(od), torch.ones(od)))
    es = EnergySet(cfg.energy, prior)
    return CEDGEPlanner(prior, es, GuidanceConfig(dtype=dtype, n_candidates=64, compile=compiled), seed=0)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--robots", nargs="+", default=["HalfCheetah", "Walker2d"])
    ap.add_argument("--envs", nargs="+", type=int, default=[1, 10])
    ap.add_argument("--dtypes", nargs="+", default=["float32", "bfloat16"])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--reps", type=int, default=2)
    ap.add_argument("--preset", default="paper", help="architecture preset (paper; cpu has a narrower return net)")
    ap.add_argument("--modes", nargs="+", default=["eager", "compiled"], choices=["eager", "compiled"],
                    help="compiled: GuidanceConfig(compile=True); compilation is timed separately (first decision)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)  # saved weights hold denormal floats: measured as train.py and evaluate.py run
    peak = {"float32": matmul_gflops(torch.float32), "bfloat16": matmul_gflops(torch.bfloat16)}
    print(f"preset={args.preset} threads={args.threads}; measured 1024^3 matmul: float32 {peak['float32']:.1f} GFLOP/s, "
          f"bfloat16 {peak['bfloat16']:.1f} GFLOP/s")
    print(f"{'robot':12s} {'H':>3s} {'envs':>4s} {'dtype':9s} {'latency_s':>9s} {'env-dec/s':>9s} "
          f"{'samples/s':>9s} {'denoiser GFLOP/s':>16s} {'% of matmul':>11s} {'denoiser share':>14s} {'mode':>8s} "
          f"{'compile_s':>9s}")
    for robot, dtype, mode in [(r, d, m) for r in args.robots for d in args.dtypes for m in args.modes]:
        if True:
            p = build(robot, dtype, args.preset, compiled=mode == "compiled")
            H, C = p.prior.horizon, p.prior.transition_dim
            for n_env in args.envs:
                obs = np.random.default_rng(0).normal(size=(n_env, DIMS[robot][0])).astype(np.float32)
                n = n_env * 64
                x = torch.randn(n, H, C)
                lvl = torch.full((1,), 10.0)
                known = torch.zeros(n, H, 1)
                with FlopCounterMode(display=False) as fc:
                    p.prior.denoise(x, lvl, known)
                flops = fc.get_total_flops()
                ac = torch.autocast("cpu", dtype=torch.bfloat16, enabled=dtype == "bfloat16")
                with torch.no_grad(), ac:
                    p.prior.denoise(x, lvl, known)
                    t = time.perf_counter()
                    p.prior.denoise(x, lvl, known)
                    t_den = time.perf_counter() - t
                t = time.perf_counter()
                p.predict(obs)  # warm-up (and compilation for this batch size)
                t_first = time.perf_counter() - t
                t = time.perf_counter()
                for _ in range(args.reps):
                    p.predict(obs)
                lat = (time.perf_counter() - t) / args.reps
                gf = flops / t_den / 1e9
                print(f"{robot:12s} {H:3d} {n_env:4d} {dtype:9s} {lat:9.3f} {n_env / lat:9.2f} {n / lat:9.1f} "
                      f"{gf:16.1f} {100 * gf / peak[dtype]:10.1f}% {100 * 20 * t_den / lat:13.0f}% {mode:>8s} "
                      f"{max(t_first - lat, 0.0):9.1f}", flush=True)


if __name__ == "__main__":
    main()
