"""Stop 34's 40-episode policy scores on HalfCheetah-gravity-2.0 from the committed run records.

    python3 docs/results/heldout_stop34.py

Each run's own evaluation (10 episodes, env seed 0) and `evaluate.py --seeds S` for S = 1, 2, 3
(10 episodes each, in RUN/eval30/seedS).
"""

import json
import os

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
RUNS = {"CEDGE-Policy (+dyn, data starts)": "cedge-policy_dyn_data-starts-cpu-seed0",
        "IQL source + target": "iql-source_target-cpu-seed0", "IQL target": "iql-target-cpu-seed0"}


def print_scores(root: str, runs: dict[str, str], low: float) -> None:
    """Mean ± standard error over every recorded episode of each run, and how many fall below `low`."""
    for label, run in runs.items():
        parts = [os.path.join(root, run, "eval")] + [os.path.join(root, run, "eval30", f"seed{s}") for s in (1, 2, 3)]
        scores = np.concatenate([np.ravel(json.load(open(os.path.join(p, "results.json")))["normalized_scores"])
                                 for p in parts])
        print(f"{label:34s} {scores.mean():6.2f} ± {scores.std(ddof=1) / np.sqrt(len(scores)):.2f} over {len(scores)} "
              f"episodes; {int((scores < low).sum())} below {low:g}")


if __name__ == "__main__":
    print_scores(os.path.join(HERE, "runs_avx2zen3_stop34", "HalfCheetah-gravity-2.0"), RUNS, low=30)
