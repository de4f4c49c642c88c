"""The synthetic filter's ratios with segments that start at source + target states, and IQL's
datasets: CEDGE-Policy keeping (keep_domain, keep_return) = the paper's (0.1, 0.5), (0.5, 1.0) or
every generated transition (1.0, 1.0), and the last also with the source data as a third IQL
dataset (`synthetic.downstream=synthetic+source+target`), beside IQL on source + target.
HalfCheetah-gravity-0.5, cpu preset, the AMD AVX-512 machine, 40 episodes per run (eval/ seed 0 +
eval30/ seeds 1-3), each seed on its own prior (a variant reuses that seed's prior and energies);
then the same for HalfCheetah-friction-0.1, seed 3.

    python3 docs/results/filter_ratio_stop33.py
"""
import numpy as np

from seed_table import print_seed_table, roots  # this directory's shared table

VARIANTS = {"noise (paper), (0.1, 0.5)": "cedge-policy_dyn-cpu-seed{}",
            "data starts, (0.1, 0.5)": "cedge-policy_dyn_startdata-cpu-seed{}",
            "data starts, (0.5, 1.0)": "cedge-policy_dyn_startdata_k05r10-cpu-seed{}",
            "data starts, (1.0, 1.0)": "cedge-policy_dyn_startdata_k10r10-cpu-seed{}",
            "(1.0, 1.0) + source": "cedge-policy_dyn_startdata_k10r10_source-cpu-seed{}",
            "IQL source + target": "iql-source_target-cpu-seed{}"}

table = print_seed_table(VARIANTS, roots("runs_avx512amd_stop33", "runs_avx512amd_stop32", "runs_avx512amd_stop31",
                                         "runs_avx512amd_stop30", "runs_avx512amd_stop29", "runs"), seeds=(0, 3, 4))
refs = ("data starts, (0.1, 0.5)", "IQL source + target")
for name in ("data starts, (0.5, 1.0)", "data starts, (1.0, 1.0)", "(1.0, 1.0) + source"):
    for ref_name in refs + (("data starts, (1.0, 1.0)",) if name == "(1.0, 1.0) + source" else ()):
        paired = [s for s in table[name] if s in table[ref_name]]
        if paired:
            d = [table[name][s].mean() - table[ref_name][s].mean() for s in paired]
            print(f"{name} - {ref_name}, paired seeds {paired}: {np.mean(d):+.2f} ({', '.join(f'{x:+.2f}' for x in d)})")

print("\nHalfCheetah-friction-0.1")
F01 = {k: VARIANTS[k] for k in ("data starts, (0.1, 0.5)", "data starts, (1.0, 1.0)", "IQL source + target")}
f01 = print_seed_table(F01, roots("runs_avx512amd_stop33", task="HalfCheetah-friction-0.1"), seeds=(3,), low=5)
d = f01["data starts, (1.0, 1.0)"][3].mean() - f01["data starts, (0.1, 0.5)"][3].mean()
print(f"data starts, (1.0, 1.0) - data starts, (0.1, 0.5), seed 3: {d:+.2f}")
