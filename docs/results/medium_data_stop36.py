"""Stop 36's 40-episode policy scores on the dev tasks' new medium target data, from the committed
run records (the target data of HalfCheetah-friction-0.1's and Hopper-gravity-0.5's shipped
target-world policies, the store's default for those tasks from this stop on).

    python3 docs/results/medium_data_stop36.py

The same layout as stop 34's (`heldout_stop34.py`): each run's own 10 episodes and 10 more for
each of env seeds 1, 2, 3. Seed 1 of HalfCheetah-friction-0.1 is a second downstream seed
(synthetic sampling, reward model, IQL) on the same prior and energies (`--seed 1 --set
cedge.seed=0`), and a second IQL seed.
"""

import os

from heldout_stop34 import HERE, RUNS, print_scores

SEED1 = {"CEDGE-Policy, downstream seed 1": "cedge-policy_dyn_data-starts-cpu-seed1",
         "IQL source + target, seed 1": "iql-source_target-cpu-seed1"}
PLUS_SOURCE = {"CEDGE-Policy, synthetic + source + target": "cedge-policy_dyn_data-starts_source-cpu-seed0"}

if __name__ == "__main__":
    root = os.path.join(HERE, "runs_avx2zen3_stop36")
    print("HalfCheetah-friction-0.1 (target data 34.4)")
    print_scores(os.path.join(root, "HalfCheetah-friction-0.1"), {**RUNS, **SEED1}, low=20)
    print("Hopper-gravity-0.5 (target data 48.8)")
    print_scores(os.path.join(root, "Hopper-gravity-0.5"), {**RUNS, **PLUS_SOURCE}, low=20)
