"""Interleaved A/B in one process: the compiled planner with the warm-graph guard skip against the same planner with every guard."""
import sys, time, statistics, numpy as np, torch
import os
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "benchmarks"))
from bench_sampler import build, DIMS, matmul_gflops
from cedge_agent.memory import keep_freed_memory
torch.set_num_threads(2); torch.set_flush_denormal(True); keep_freed_memory()
robot, n_env, reps = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
obs = np.random.default_rng(0).normal(size=(n_env, DIMS[robot][0])).astype(np.float32)
class Never(set):
    def __contains__(self, k): return False
ps = {}
for v in ("skip", "guards"):
    p = build(robot, "bfloat16", "paper", compiled=True)
    if v == "guards": p.sampler._warm_graphs = Never()
    t = time.perf_counter(); p.predict(obs); print(v, "compile+first", round(time.perf_counter() - t, 1), flush=True)
    for _ in range(3): p.predict(obs)
    ps[v] = p
a = {v: ps[v].predict(obs)[0] for v in ps}
print("same actions:", np.allclose(a["skip"], a["guards"], atol=1e-4), float(np.abs(a["skip"] - a["guards"]).max()))
res = {v: [] for v in ps}
for r in range(reps):
    for v in ps:
        t = time.perf_counter(); ps[v].predict(obs); res[v].append(time.perf_counter() - t)
print(f"matmul bf16 now {matmul_gflops(torch.bfloat16):.0f} GFLOP/s")
for v, ts in res.items():
    m = statistics.median(ts); print(f"{robot} {n_env} env(s) {v:7s} median {m:.4f} s/decision, {n_env / m:.2f} env-dec/s")
print(f"ratio guards/skip {statistics.median(res['guards']) / statistics.median(res['skip']):.3f}")
