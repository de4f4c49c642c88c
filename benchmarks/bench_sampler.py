"""Decision throughput of the CEDGE planner against the project's targets, where the time goes, and
how it holds up beside another busy process.

    python benchmarks/bench_sampler.py --threads 2                      # H=4 and H=32, 1/10 envs, bf16 compiled
    python benchmarks/bench_sampler.py --threads 2 --robots HalfCheetah --breakdown --load
    python benchmarks/bench_sampler.py --dtypes float32 bfloat16 --modes eager compiled
    python benchmarks/bench_sampler.py --peer /path/to/CleanDiffuser      # the peer's figure beside ours

Networks are the paper-size architectures with random weights (timing does not depend on the
weights); every decision is 64 candidates x 20 denoising steps with all three energies guiding.

Columns: env-decisions/s against the target (5x CleanDiffuser's figure on this CPU), and the
1024^3 matmul's GFLOP/s taken right after the case (the machine's speed at the time: a VM's drifts
by a third within minutes, so compare a case's figure with its own); with
``--breakdown`` the share of a decision spent in the denoiser (an unguided decision of the same
batch), in the energy gradients (guided minus unguided), in host overhead (the profiler's wall
time outside every kernel: Python, dynamo's guards, dispatch), the env stepping of one vector step
of the robot's MuJoCo world, and the achieved fraction of this CPU's measured matmul throughput;
with ``--load`` the throughput beside one busy process, and its ratio to the idle figure; with
``--peer`` CleanDiffuser's Diffuser decision (64 candidates x 20 DDPM steps, classifier-guided) timed
in the same process at the same threads, and ours against 5x it. The default dtype is the cpu
preset's for this CPU (bfloat16 where it is native, float32 where it is emulated).
Figures depend on the machine's load: say so when quoting them.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import subprocess
import sys
import time

import numpy as np
import torch
from torch.profiler import ProfilerActivity, profile
from torch.utils.flop_counter import FlopCounterMode

from cedge_agent import CEDGEPlanner
from cedge_agent.config import GuidanceConfig
from cedge_agent.experiments.presets import make_config
from cedge_agent.models.data import GaussianNormalizer
from cedge_agent.models.diffusion import TrajectoryPrior
from cedge_agent.models.energies import EnergySet
from cedge_agent.runtime.memory import keep_freed_memory
from cedge_agent.runtime.precision import native_bfloat16, preset_dtype

DIMS = {"HalfCheetah": (17, 6), "Walker2d": (17, 6), "Hopper": (11, 3)}
ENV_IDS = {r: f"{r}-source" for r in DIMS}
# env-decisions/s, guided, 64 candidates x 20 steps, 2 threads: 5x CleanDiffuser on this CPU
TARGETS = {("HalfCheetah", 1): 7.3, ("HalfCheetah", 10): 14.0, ("Walker2d", 1): 3.9, ("Walker2d", 10): 5.5}
WRAPPERS = ("TorchDynamo Cache Lookup", "Pregraph bytecode", "AOTDispatcher Runtime Wrapper Prologue",
            "Torch-Compiled Region")  # a compiled graph's own self time is its fused kernels


def matmul_gflops(dtype: torch.dtype, n: int = 1024, reps: int = 10) -> float:
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    for _ in range(2):
        a @ b
    t = time.perf_counter()
    for _ in range(reps):
        a @ b
    return 2 * n**3 * reps / (time.perf_counter() - t) / 1e9


def build(robot: str, dtype: str, preset: str = "paper", compiled: bool = False, guided: bool = True,
          processes: int = 1) -> CEDGEPlanner:
    """A planner of random weights; ``guided=False`` keeps 64 candidates but no energy term guides;
    ``processes`` > 1 splits each decision over that many 1-thread processes."""
    cfg = make_config(preset, robot)
    od, ad = DIMS[robot]
    torch.manual_seed(0)
    prior = TrajectoryPrior(cfg.prior, od, ad, GaussianNormalizer(torch.zeros(od), torch.ones(od)))
    es = EnergySet(cfg.energy, prior)
    g = GuidanceConfig(dtype=dtype, n_candidates=64, compile=compiled)
    if not guided:
        g = dataclasses.replace(g, use_domain=False, use_return=False, use_policy=False)
    return CEDGEPlanner(prior, es, g, seed=0, processes=processes)


def decision_rate(p: CEDGEPlanner, obs: np.ndarray, reps: int) -> tuple[float, float]:
    """(seconds per decision: median of ``reps``, seconds of the first decision)."""
    t = time.perf_counter()
    p.predict(obs)  # warm-up (and compilation for this batch size)
    first = time.perf_counter() - t
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        p.predict(obs)
        times.append(time.perf_counter() - t)
    return statistics.median(times), first


def decision_flops(p: CEDGEPlanner, n: int) -> float:
    """FLOPs of one decision: 20 x (denoiser + energy forward and input gradient), counted eagerly."""
    H, C = p.prior.horizon, p.prior.transition_dim
    x, lvl, known = torch.randn(n, H, C), torch.full((1,), 10.0), torch.zeros(n, H, 1)
    with FlopCounterMode(display=False) as fc:
        p.prior.denoise(x, lvl, known)
        with torch.enable_grad():
            xg = x.clone().requires_grad_(True)
            # FlopCounterMode cannot count autograd.grad; the planner froze the weights, so backward
            # computes the input gradient only, as the sampler does
            p.sampler.total_energy(xg, lvl).sum().backward()
    return 20.0 * fc.get_total_flops()


def host_overhead(p: CEDGEPlanner, obs: np.ndarray) -> float:
    """Seconds of one decision outside every kernel (Python, guards, dispatch), from the profiler."""
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        t = time.perf_counter()
        p.predict(obs)
        wall = time.perf_counter() - t
    kernels = sum(e.self_cpu_time_total for e in prof.key_averages()
                  if not e.key.startswith(WRAPPERS)) / 1e6
    return max(0.0, wall - kernels)


def env_step_seconds(robot: str, n_envs: int, steps: int = 200) -> float:
    """Seconds of one vector step of n_envs source worlds (DummyVecEnv, random actions)."""
    from odrl_envs.evaluation import make_vec_env

    vec = make_vec_env(ENV_IDS[robot], n_envs, 0)
    vec.reset()
    acts = np.random.default_rng(0).uniform(-1, 1, (steps, n_envs, vec.action_space.shape[0])).astype(np.float32)
    t = time.perf_counter()
    for a in acts:
        vec.step(a)
    vec.close()
    return (time.perf_counter() - t) / steps


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--robots", nargs="+", default=["HalfCheetah", "Walker2d"], choices=sorted(DIMS))
    ap.add_argument("--envs", nargs="+", type=int, default=[1, 10])
    ap.add_argument("--dtypes", nargs="+", default=[preset_dtype("cpu")])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--preset", default="paper", help="architecture preset (paper; cpu has a narrower return net)")
    ap.add_argument("--modes", nargs="+", default=["compiled"], choices=["eager", "compiled"],
                    help="compiled: GuidanceConfig(compile=True); compilation is timed separately (first decision)")
    ap.add_argument("--processes", nargs="+", type=int, default=[1],
                    help="planner processes per decision (P > 1: P single-thread processes share the rows)")
    ap.add_argument("--malloc-defaults", action="store_true",
                    help="leave glibc's malloc thresholds alone (train.py and evaluate.py keep freed memory)")
    ap.add_argument("--breakdown", action="store_true", help="denoiser / energy gradients / host / env stepping")
    ap.add_argument("--load", action="store_true", help="also measure beside one busy process")
    ap.add_argument("--peer", default=None, help="a CleanDiffuser checkout: time its Diffuser decision beside ours")
    args = ap.parse_args()
    peer = None
    if args.peer:
        sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
        import bench_peer_training

        peer = bench_peer_training.import_peer(args.peer)
    peer_rate: dict[tuple[str, int], float] = {}
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)  # saved weights hold denormal floats: measured as train.py and evaluate.py run
    kept = False if args.malloc_defaults else keep_freed_memory()
    peak = {"float32": matmul_gflops(torch.float32), "bfloat16": matmul_gflops(torch.bfloat16)}
    print(f"preset={args.preset} threads={args.threads} freed memory kept={kept} native bfloat16={native_bfloat16('cpu')}; measured 1024^3 matmul: float32 {peak['float32']:.1f} GFLOP/s, "
          f"bfloat16 {peak['bfloat16']:.1f} GFLOP/s")
    head = (f"{'robot':12s} {'H':>3s} {'envs':>4s} {'dtype':9s} {'mode':>8s} {'procs':>5s} {'latency_s':>9s} {'env-dec/s':>9s} "
            f"{'target':>6s} {'% of matmul':>11s} {'compile_s':>9s} {'matmul now':>10s}")
    if args.breakdown:
        head += f" {'denoiser':>8s} {'energies':>8s} {'host':>6s} {'env step':>8s}"
    if args.load:
        head += f" {'loaded dec/s':>12s} {'loaded/idle':>11s}"
    if peer:
        head += f" {'peer dec/s':>10s} {'vs 5x peer':>10s}"
    print(head)
    for robot, dtype, mode, procs in [(r, d, m, q) for r in args.robots for d in args.dtypes for m in args.modes
                                      for q in args.processes]:
        compiled = mode == "compiled"
        p = build(robot, dtype, args.preset, compiled=compiled, processes=procs)
        unguided = build(robot, dtype, args.preset, compiled=compiled, guided=False) if args.breakdown else None
        for n_env in args.envs:
            obs = np.random.default_rng(0).normal(size=(n_env, DIMS[robot][0])).astype(np.float32)
            lat, first = decision_rate(p, obs, args.reps)
            # this VM's own speed drifts by a third within minutes: its matmul right after the case
            now = matmul_gflops(getattr(torch, dtype))
            frac = decision_flops(p, n_env * 64) / lat / 1e9 / peak[dtype]
            target = TARGETS.get((robot, n_env))
            line = (f"{robot:12s} {p.prior.horizon:3d} {n_env:4d} {dtype:9s} {mode:>8s} {procs:5d} {lat:9.3f} {n_env / lat:9.2f} "
                    f"{target if target else '':>6} {100 * frac:10.1f}% {max(first - lat, 0.0):9.1f} {now:10.0f}")
            if args.breakdown:
                lat_u, _ = decision_rate(unguided, obs, args.reps)
                host = host_overhead(p, obs)
                env_s = env_step_seconds(robot, n_env)
                line += (f" {100 * lat_u / lat:7.0f}% {100 * max(lat - lat_u, 0.0) / lat:7.0f}% "
                         f"{100 * host / lat:5.0f}% {1e3 * env_s:6.1f}ms")
            if args.load:
                busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
                try:
                    time.sleep(0.5)
                    p.predict(obs)  # the planner's thread choice adapts within a decision or two
                    lat_l, _ = decision_rate(p, obs, args.reps)
                finally:
                    busy.kill()
                    busy.wait()
                line += f" {n_env / lat_l:12.2f} {lat / lat_l:11.2f}"
            if peer:
                if (robot, n_env) not in peer_rate:
                    ms = bench_peer_training.peer_decision_ms(peer, robot, n_env, max(2, args.reps // 2))
                    peer_rate[robot, n_env] = n_env / (ms / 1e3)
                pr = peer_rate[robot, n_env]
                line += f" {pr:10.2f} {(n_env / lat) / (5 * pr):9.2f}x"
            print(line, flush=True)
        p.close()  # its worker processes, if any


if __name__ == "__main__":
    main()
