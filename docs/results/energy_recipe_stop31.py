"""Five seeds of CEDGE-Policy with the plain energies, the large batch whose dynamics model trains
briefly (stop 29), and the large batch with the dynamics model at its plain length (stops 30-31),
beside IQL on source + target: HalfCheetah-gravity-0.5, cpu preset, the AMD AVX-512 machine,
40 episodes per run (eval/ seed 0 + eval30/ seeds 1-3), each seed on its own prior.

    python3 docs/results/energy_recipe_stop31.py
"""
import numpy as np

from seed_table import print_seed_table, roots  # this directory's shared table

RECIPES = {"plain": "cedge-policy_dyn-cpu-seed{}", "large batch, short dynamics": "cedge-policy_dyn_fastenergies-cpu-seed{}",
           "large batch, plain dynamics": "cedge-policy_dyn_bigbatch_dynplain-cpu-seed{}",
           "IQL source + target": "iql-source_target-cpu-seed{}"}

table = print_seed_table(RECIPES, roots("runs_avx512amd_stop31", "runs_avx512amd_stop30", "runs_avx512amd_stop29", "runs"))
paired = [s for s in table["plain"] if s in table["large batch, plain dynamics"]]
if paired:
    d = [table["large batch, plain dynamics"][s].mean() - table["plain"][s].mean() for s in paired]
    print(f"large batch with plain dynamics - plain, paired seeds {paired}: {np.mean(d):+.2f} ({', '.join(f'{x:+.2f}' for x in d)})")
both = [s for s in table["plain"] if s in table["IQL source + target"]]
d = [table["plain"][s].mean() - table["IQL source + target"][s].mean() for s in both]
print(f"plain - IQL source + target, seeds {both}: {np.mean(d):+.2f}")
