"""CEDGE-Policy with the plain and the large-batch energy recipe beside IQL on source + target,
HalfCheetah-gravity-0.5, cpu preset, the AMD AVX-512 machine (stops 28 and 29): 40 episodes per run.

    python3 docs/results/energy_recipe_stop29.py
"""
import json
import os

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
STOP28 = os.path.join(HERE, "runs", "HalfCheetah-gravity-0.5")                   # seeds 1 and 2
STOP29 = os.path.join(HERE, "runs_avx512amd_stop29", "HalfCheetah-gravity-0.5")  # seed 0 and the new recipe


def episodes(run: str) -> np.ndarray:
    root = STOP29 if os.path.isdir(os.path.join(STOP29, run)) else STOP28
    out = []
    for e in ("eval", "eval30"):
        with open(os.path.join(root, run, e, "results.json")) as f:
            out += [x for row in json.load(f)["normalized_scores"] for x in row]
    return np.array(out)


def cell(a: np.ndarray) -> str:
    return f"{a.mean():6.2f} ± {a.std(ddof=1) / np.sqrt(len(a)):4.2f}"


print(f"{'seed':>4} {'CEDGE-Policy, plain energies':>29} {'CEDGE-Policy, large batch':>26} {'IQL source + target':>20}")
means = []
for seed in (0, 1, 2):
    runs = (f"cedge-policy_dyn-cpu-seed{seed}", f"cedge-policy_dyn_fastenergies-cpu-seed{seed}",
            f"iql-source_target-cpu-seed{seed}")
    scores = [episodes(r) for r in runs]
    means.append([s.mean() for s in scores])
    print(f"{seed:>4} {cell(scores[0]):>29} {cell(scores[1]):>26} {cell(scores[2]):>20}   ({len(scores[0])} episodes each)")
m = np.array(means)
print("over seeds (mean ± std): " + ", ".join(f"{name} {m[:, i].mean():.2f} ± {m[:, i].std(ddof=1):.2f}" for i, name in
                                              enumerate(("plain", "large batch", "IQL s+t"))))
print(f"large batch - plain {m[:, 1].mean() - m[:, 0].mean():+.2f}; large batch - IQL {m[:, 1].mean() - m[:, 2].mean():+.2f}; "
      f"plain - IQL {m[:, 0].mean() - m[:, 2].mean():+.2f}")
