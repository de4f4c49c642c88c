"""Where synthetic segments start: CEDGE-Policy with unconditioned segments (the paper's, "noise"),
with first states drawn from the target data ("target") and from source + target data
("source+target"), beside IQL on source + target. HalfCheetah-gravity-0.5, cpu preset, the AMD
AVX-512 machine, 40 episodes per run (eval/ seed 0 + eval30/ seeds 1-3), each seed on its own prior
(a variant reuses that seed's prior and energies).

    python3 docs/results/start_states_stop32.py
"""
import json
import os

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOTS = [os.path.join(HERE, d, "HalfCheetah-gravity-0.5") for d in
         ("runs_avx512amd_stop32", "runs_avx512amd_stop31", "runs_avx512amd_stop30", "runs_avx512amd_stop29",
          "runs")]
VARIANTS = {"noise (paper)": "cedge-policy_dyn-cpu-seed{}", "target": "cedge-policy_dyn_starttarget-cpu-seed{}",
            "source+target": "cedge-policy_dyn_startdata-cpu-seed{}",
            "source+target, 1M generated": "cedge-policy_dyn_startdata_1M-cpu-seed{}",
            "IQL source + target": "iql-source_target-cpu-seed{}"}


def run_dir(run: str) -> str | None:
    return next((os.path.join(r, run) for r in ROOTS if os.path.isfile(os.path.join(r, run, "eval30", "results.json"))), None)


def episodes(path: str) -> np.ndarray:
    out = []
    for e in ("eval", "eval30"):
        with open(os.path.join(path, e, "results.json")) as f:
            out += [x for row in json.load(f)["normalized_scores"] for x in row]
    return np.array(out)


def filtered_rmse(path: str) -> str:
    with open(os.path.join(path, "run.json")) as f:
        q = json.load(f)["stages"].get("synthetic", {}).get("outputs", {}).get("quality")
    return f"{q['guided_filtered_dynamics_rmse']:.3f}" if q else ""


print(f"{'seed':>4} " + " ".join(f"{name:>28}" for name in VARIANTS))
table: dict[str, dict[int, np.ndarray]] = {name: {} for name in VARIANTS}
for seed in range(5):
    cells = []
    for name, pattern in VARIANTS.items():
        path = run_dir(pattern.format(seed))
        if path is None:
            cells.append(f"{'-':>28}")
            continue
        a = table[name][seed] = episodes(path)
        rmse = filtered_rmse(path)
        cells.append(f"{f'{a.mean():.2f} ± {a.std(ddof=1) / np.sqrt(len(a)):.2f} ({(a < 40).sum()} < 40)' + (f' {rmse}' if rmse else ''):>28}")
    print(f"{seed:>4} " + " ".join(cells))
print("per cell: mean ± standard error over 40 episodes, (episodes below 40), guided + filtered target-dynamics RMSE")
for name, by_seed in table.items():
    m = np.array([a.mean() for a in by_seed.values()])
    if len(m):
        print(f"{name}: seeds {sorted(by_seed)}, mean {m.mean():.2f} ± {m.std(ddof=1) if len(m) > 1 else 0:.2f} (std over seeds)")
base, iql = table["noise (paper)"], table["IQL source + target"]
for name in ("target", "source+target", "source+target, 1M generated"):
    for ref_name, ref in (("noise (paper)", base), ("IQL source + target", iql)):
        paired = [s for s in table[name] if s in ref]
        if paired:
            d = [table[name][s].mean() - ref[s].mean() for s in paired]
            print(f"{name} - {ref_name}, paired seeds {paired}: {np.mean(d):+.2f} ({', '.join(f'{x:+.2f}' for x in d)})")
