"""Where synthetic segments start: CEDGE-Policy with unconditioned segments (the paper's, "noise"),
with first states drawn from the target data ("target") and from source + target data
("source+target"), beside IQL on source + target. HalfCheetah-gravity-0.5, cpu preset, the AMD
AVX-512 machine, 40 episodes per run (eval/ seed 0 + eval30/ seeds 1-3), each seed on its own prior
(a variant reuses that seed's prior and energies).

    python3 docs/results/start_states_stop32.py
"""
import numpy as np

from seed_table import print_seed_table, roots  # this directory's shared table

VARIANTS = {"noise (paper)": "cedge-policy_dyn-cpu-seed{}", "target": "cedge-policy_dyn_starttarget-cpu-seed{}",
            "source+target": "cedge-policy_dyn_startdata-cpu-seed{}",
            "source+target, 1M generated": "cedge-policy_dyn_startdata_1M-cpu-seed{}",
            "IQL source + target": "iql-source_target-cpu-seed{}"}

table = print_seed_table(VARIANTS, roots("runs_avx512amd_stop32", "runs_avx512amd_stop31", "runs_avx512amd_stop30", "runs_avx512amd_stop29", "runs"))
base, iql = table["noise (paper)"], table["IQL source + target"]
for name in ("target", "source+target", "source+target, 1M generated"):
    for ref_name, ref in (("noise (paper)", base), ("IQL source + target", iql)):
        paired = [s for s in table[name] if s in ref]
        if paired:
            d = [table[name][s].mean() - ref[s].mean() for s in paired]
            print(f"{name} - {ref_name}, paired seeds {paired}: {np.mean(d):+.2f} ({', '.join(f'{x:+.2f}' for x in d)})")
