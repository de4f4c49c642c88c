"""Interleaved A/B in one process: the compiled planner built with inductor's C++ wrapper or its Python one, each with and without the
guard skip (torch.compiler.set_stance skip_guard_eval_unsafe).  python docs/results/cpp_wrapper_ab_stop31.py ROBOT ENVS REPS"""
import sys, time, statistics, numpy as np, torch, contextlib
import os
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "benchmarks"))
from bench_sampler import build, DIMS
from cedge_agent.memory import keep_freed_memory
import torch._inductor.config as ic
torch.set_num_threads(2); torch.set_flush_denormal(True); keep_freed_memory()
robot, n_env, reps = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
obs = np.random.default_rng(0).normal(size=(n_env, DIMS[robot][0])).astype(np.float32)
ps = {}
for v in ("py", "cpp"):
    ic.cpp_wrapper = v == "cpp"
    t = time.perf_counter(); p = build(robot, "bfloat16", "paper", compiled=True); p.predict(obs); print(v, "compile+first", round(time.perf_counter() - t, 1), flush=True)
    for _ in range(3): p.predict(obs)
    ps[v] = p
ic.cpp_wrapper = False
res = {}
for r in range(reps):
    for v in ("py", "cpp"):
        for skip in (False, True):
            ctx = torch.compiler.set_stance("default", skip_guard_eval_unsafe=True) if skip else contextlib.nullcontext()
            t = time.perf_counter()
            with ctx:
                ps[v].predict(obs)
            res.setdefault(v + ("+skip" if skip else ""), []).append(time.perf_counter() - t)
for v, ts in res.items():
    m = statistics.median(ts)
    print(f"{robot} {n_env} {v:9s} median {m:.4f} s  env-dec/s {n_env / m:.2f}")
