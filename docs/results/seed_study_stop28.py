"""Seed table of CEDGE-Policy against IQL on source + target (HalfCheetah-gravity-0.5): 40 episodes per run."""
import json, sys, numpy as np
root = sys.argv[1] if len(sys.argv) > 1 else "docs/results/runs/HalfCheetah-gravity-0.5"
def eps(run):
    s = []
    for e in ("eval", "eval30"):
        r = json.load(open(f"{root}/{run}/{e}/results.json"))
        s += [x for row in r["normalized_scores"] for x in (row if isinstance(row, list) else [row])]
    return np.array(s)
print(f"{'seed':>4} {'CEDGE-Policy (+dyn)':>22} {'IQL source + target':>22} {'difference':>11}")
rows = []
for seed in (0, 1, 2):
    c, i = eps(f"cedge-policy_dyn-cpu-seed{seed}"), eps(f"iql-source_target-cpu-seed{seed}")
    rows.append((c.mean(), i.mean()))
    f = lambda a: f"{a.mean():6.2f} ± {a.std(ddof=1) / np.sqrt(len(a)):4.2f} ({len(a)} ep)"
    print(f"{seed:>4} {f(c):>22} {f(i):>22} {c.mean() - i.mean():>+11.2f}")
c, i = np.array(rows).T
print(f"mean over seeds: CEDGE-Policy {c.mean():.2f} ± {c.std(ddof=1):.2f}, IQL {i.mean():.2f} ± {i.std(ddof=1):.2f} (std over seeds), "
      f"difference {c.mean() - i.mean():+.2f}")
