"""Stop 37's CEDGE-Policy at four shares of synthetic rows in IQL's batches, beside IQL on the same
target data, from the committed run records (40 episodes each: the run's own 10 and 10 more for
each of env seeds 1, 2, 3).

    python3 docs/results/synthetic_batch_stop37.py

`synthetic.synthetic_batch=N` gives N synthetic rows per IQL step beside 256 target rows (the
paper's and the default: 256 each). The IQL rows of HalfCheetah-friction-0.1 are stop 36's runs
on the same target data (the same code path: IQL is untouched by the new field).
"""

import os

from heldout_stop34 import HERE, print_scores

SHARES = {f"CEDGE-Policy, {n} synthetic + 256 target": f"cedge-policy{'' if n == 256 else f'-syn{n}'}-cpu-seed0"
          for n in (256, 128, 64, 16)}
IQL = {"IQL source + target": "iql-source_target-cpu-seed0", "IQL target": "iql-target-cpu-seed0"}


def report(task: str, iql_root: str, stop_dir: str = "runs_avx2zen3_stop37") -> None:
    """The shares' scores from `stop_dir`, then IQL's from `iql_root`; runs not recorded are skipped."""
    root = os.path.join(HERE, stop_dir, task)
    print(task)
    print_scores(root, {k: v for k, v in SHARES.items() if os.path.isdir(os.path.join(root, v))}, low=20)
    print_scores(iql_root, {k: v for k, v in IQL.items() if os.path.isdir(os.path.join(iql_root, v))}, low=20)


if __name__ == "__main__":
    # the gravity tasks' stop-37 records were lost; synthetic_batch_stop38.py prints their rerun
    report("HalfCheetah-friction-0.1", os.path.join(HERE, "runs_avx2zen3_stop36", "HalfCheetah-friction-0.1"))
