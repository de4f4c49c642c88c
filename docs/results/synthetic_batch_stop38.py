"""Stop 38's CEDGE-Policy cells on HalfCheetah-gravity-0.5 (dev) and HalfCheetah-gravity-2.0 (held
out), on their target-world medium data, beside IQL on the same data, from the committed run
records (40 episodes each: the run's own 10 and 10 more for each of env seeds 1, 2, 3), with the
synthetic data's target-dynamics errors and the planners' 5 episodes; then stop 37's
HalfCheetah-friction-0.1 shares.

    python3 docs/results/synthetic_batch_stop38.py

`synthetic.synthetic_batch=N` gives N synthetic rows per IQL step beside 256 target rows (256 each
is the paper's and the default).
"""

import json
import os

from heldout_stop34 import HERE
from synthetic_batch_stop37 import SHARES, report

QUALITY = ("source_replayed_dynamics_rmse", "unguided_dynamics_rmse", "guided_dynamics_rmse",
           "guided_filtered_dynamics_rmse")


def quality_line(quality: dict) -> str:
    """A run's recorded synthetic_quality as one line."""
    return ("target-dynamics RMSE source replayed / unguided / guided / guided + filtered "
            + " / ".join(f"{quality[k]:.3f}" for k in QUALITY))


def report_stop38(task: str) -> None:
    root = os.path.join(HERE, "runs_avx2zen3_stop38", task)
    report(task, root, stop_dir="runs_avx2zen3_stop38")
    shown = []
    for label, run in SHARES.items():
        if not os.path.isdir(os.path.join(root, run)):
            continue
        quality = json.load(open(os.path.join(root, run, "run.json"))).get("synthetic_quality")
        if quality and quality not in shown:  # runs that differ only in IQL's batches share their data
            shown.append(quality)
            print(f"  {label}: {quality_line(quality)}")


PLANNERS = {"unguided planner": "cedge-planner-none-cpu-seed0", "CEDGE-Planner (+dyn)": "cedge-planner-cpu-seed0"}


def print_planner(label: str, run_dir: str, width: int = 34) -> None:
    """A planner run's deterministic episodes, mean and each; a run not recorded is skipped."""
    path = os.path.join(run_dir, "eval", "results.json")
    if os.path.isfile(path):
        scores = [float(x) for per_seed in json.load(open(path))["normalized_scores"] for x in per_seed]
        print(f"{label:{width}s} {sum(scores) / len(scores):6.2f} over {len(scores)} episodes: "
              + " ".join(f"{x:.1f}" for x in scores))


def report_planners(task: str) -> None:
    """The planners' 5 deterministic episodes, mean and each."""
    root = os.path.join(HERE, "runs_avx2zen3_stop38", task)
    for label, run in PLANNERS.items():
        print_planner(label, os.path.join(root, run))


if __name__ == "__main__":
    for task in ("HalfCheetah-gravity-0.5", "HalfCheetah-gravity-2.0"):
        report_stop38(task)
        report_planners(task)
    report("HalfCheetah-friction-0.1", os.path.join(HERE, "runs_avx2zen3_stop36", "HalfCheetah-friction-0.1"))
    report_planners("HalfCheetah-friction-0.1")
