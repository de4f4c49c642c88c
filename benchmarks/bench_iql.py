"""IQL speed (updates/s at 256 + 256 per batch) and bfloat16 fidelity.

    python benchmarks/bench_iql.py     # IQL timings + bf16 fidelity
    (generation throughput: benchmarks/bench_generation.py)

Prints a table of updates/s per (threads, matmul dtype), the median of --repeats windows of
--window updates each, variants interleaved so background load hits them alike, next to this
machine's measured single-thread matmul throughput and the load average (background work on the
same cores lowers every figure). Target: >= 150 updates/s on 2 CPU cores.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
import torch

from cedge_agent.learners.iql import IQL, IQLConfig
from cedge_agent.learners.offline_rl import MixedSampler

OBS, ACT = 17, 6  # HalfCheetah


def matmul_gflops(dtype: torch.dtype, threads: int, n: int = 200) -> float:
    torch.set_num_threads(threads)
    x, w = torch.randn(512, 256, dtype=dtype), torch.randn(256, 256, dtype=dtype)
    for _ in range(10):
        x @ w
    t = time.perf_counter()
    for _ in range(n):
        x @ w
    return 2 * 512 * 256 * 256 * n / (time.perf_counter() - t) / 1e9


def make_learner(dtype: str, compiled: bool, seed: int = 0) -> tuple[IQL, MixedSampler]:
    torch.manual_seed(seed)
    learner = IQL(OBS, ACT, IQLConfig(matmul_dtype=dtype, compile=compiled, seed=seed))
    g = torch.Generator().manual_seed(seed)
    width = 2 * OBS + 2 * ACT + 2
    data = torch.randn(200_000, width, generator=g)
    return learner, MixedSampler([data[:100_000], data[100_000:]], [256, 256], seed)


def bench_updates(threads_list, variants, window: int, repeats: int) -> dict:
    """variants: (dtype, compiled) pairs; compilation happens in the warm-up, outside the timing."""
    setups = {(t, d, c): make_learner(d, c) for t in threads_list for d, c in variants}
    for (t, _, _), (learner, sampler) in setups.items():
        torch.set_num_threads(t)
        for _ in range(10):
            learner.update(sampler.sample())
    rates = {k: [] for k in setups}
    for _ in range(repeats):
        for k, (learner, sampler) in setups.items():
            torch.set_num_threads(k[0])
            t0 = time.perf_counter()
            for _ in range(window):
                learner.update(sampler.sample())
            rates[k].append(window / (time.perf_counter() - t0))
    return rates


def rollout_data(n: int, seed: int = 0) -> dict[str, np.ndarray]:
    """HalfCheetah transitions under a smooth random policy (real dynamics and rewards)."""
    import gymnasium

    import odrl_envs  # noqa: F401

    env = gymnasium.make("HalfCheetah-source")
    rng = np.random.default_rng(seed)
    keys = ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")
    out = {k: [] for k in keys}
    obs, _ = env.reset(seed=seed)
    a = np.zeros(ACT)
    for i in range(n):
        a = np.clip(0.8 * a + 0.5 * rng.normal(size=ACT), -1, 1)
        nxt, r, term, trunc, _ = env.step(a)
        trunc = trunc or (i + 1) % 200 == 0
        for k, v in zip(keys, (obs, a, r, nxt, term, trunc)):
            out[k].append(v)
        obs = env.reset()[0] if term or trunc else nxt
    env.close()
    return {k: np.asarray(v, np.float32 if k not in ("terminals", "timeouts") else bool) for k, v in out.items()}


def bf16_fidelity(steps: int) -> dict[str, float]:
    """Same init, same batches: how far bfloat16 training drifts from float32 after `steps`."""
    from cedge_agent.learners.offline_rl import fit_normalizer

    torch.set_num_threads(1)
    data = rollout_data(20_000)
    mean, std = fit_normalizer([data], [1])
    learners = {}
    for dtype in ("float32", "bfloat16"):
        torch.manual_seed(0)
        # bfloat16 as the cpu preset runs it: compiled
        learners[dtype] = IQL(OBS, ACT, IQLConfig(matmul_dtype=dtype, compile=dtype == "bfloat16", max_steps=steps),
                              mean, std)
    learners["bfloat16"].actor.load_state_dict(learners["float32"].actor.state_dict())
    for name in ("q", "q_target", "v"):
        getattr(learners["bfloat16"], name).load_state_dict(getattr(learners["float32"], name).state_dict())
    packed = learners["float32"].pack_transitions(data)
    sampler = MixedSampler([packed], [512], 0)
    batches = [sampler.sample() for _ in range(steps)]
    for learner in learners.values():
        for b in batches:
            learner.update(b)
    test = packed[torch.randperm(len(packed), generator=torch.Generator().manual_seed(1))[:4096]]
    o, a = OBS, ACT
    sa = torch.cat((test[:, :o], test[:, o : o + a]), 1)
    with torch.no_grad():
        q32, q16 = learners["float32"].q(sa).mean(0), learners["bfloat16"].q(sa).mean(0)
        v32, v16 = learners["float32"].v(test[:, :o]).squeeze(-1), learners["bfloat16"].v(test[:, :o]).squeeze(-1)
    obs_raw = data["observations"][:4096]
    a32, a16 = learners["float32"].act(obs_raw), learners["bfloat16"].act(obs_raw)
    return {
        "steps": steps,
        "q_rel_diff": float((q32 - q16).abs().mean() / q32.abs().mean()),
        "v_rel_diff": float((v32 - v16).abs().mean() / v32.abs().mean()),
        "q_corr": float(np.corrcoef(q32.numpy(), q16.numpy())[0, 1]),
        "action_mae": float(np.abs(a32 - a16).mean()),
        "action_corr": float(np.corrcoef(a32.ravel(), a16.ravel())[0, 1]),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--window", type=int, default=100)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    p.add_argument("--fidelity-steps", type=int, default=2000)
    p.add_argument("--no-compile", action="store_true", help="skip the torch.compile variants")
    args = p.parse_args()

    print(f"load average before: {os.getloadavg()}  (2 cores; background jobs share them)")
    for t in args.threads:
        print(f"matmul 512x256x256, {t} thread(s): float32 {matmul_gflops(torch.float32, t):.0f} GFLOP/s, "
              f"bfloat16 {matmul_gflops(torch.bfloat16, t):.0f} GFLOP/s")
    variants = [(d, c) for c in (False, True) for d in ("float32", "bfloat16")]
    if args.no_compile:
        variants = [v for v in variants if not v[1]]
    rates = bench_updates(args.threads, variants, args.window, args.repeats)
    print("\nIQL updates/s, batch 256 + 256, HalfCheetah dims (obs 17, act 6), hidden 256:")
    print("threads  dtype     mode      median    min    max")
    for (t, d, c), r in rates.items():
        mode = "compiled" if c else "eager"
        print(f"{t:>7d}  {d:<8s}  {mode:<8s} {np.median(r):7.1f} {min(r):6.1f} {max(r):6.1f}")
    # one update is ~1.1 GFLOP (7 MLP forwards, 4 backwards at 512 rows): the float32 ceiling is
    # about (single-thread float32 GFLOP/s) / 1.1 updates/s
    print(f"load average after: {os.getloadavg()}")
    if args.fidelity_steps > 0:
        print(f"\nbfloat16 (compiled) vs float32 (eager) after {args.fidelity_steps} identical updates on HalfCheetah rollouts:")
        for k, v in bf16_fidelity(args.fidelity_steps).items():
            print(f"  {k}: {v:.4g}" if isinstance(v, float) else f"  {k}: {v}")


if __name__ == "__main__":
    main()
