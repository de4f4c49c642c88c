"""Stop 40's cells from the committed run records: the Hopper-gravity-0.5 planners on its
target-world medium data (5 deterministic episodes each), the unguided planner over the source +
target prior on the HalfCheetah tasks beside stop 39's planners, and CEDGE-Policy over that
prior (16 synthetic rows, the cpu preset's share) beside stop 38's runs on the same target data
(40 episodes each: the run's own 10 and 10 more for each of env seeds 1, 2, 3), and CEDGE-Policy on
the held-out Hopper-friction-2.0 at the cpu preset as it now resolves there.

    python3 docs/results/stop40.py
"""

import json
import os

from heldout_stop34 import HERE, print_scores
from stop39 import report_planners as report_stop39_planners
from synthetic_batch_stop37 import IQL
from synthetic_batch_stop38 import print_planner, quality_line

STOP40 = os.path.join(HERE, "runs_avx2zen3_stop40")
HOPPER_PLANNERS = {"unguided planner (source prior)": "cedge-planner-none-cpu-seed0",
                   "CEDGE-Planner (+dyn, source prior)": "cedge-planner-cpu-seed0"}
ST_PRIOR_POLICY = {"CEDGE-Policy, 16 synthetic, source + target prior": "cedge-policy-syn16-st-prior-cpu-seed0"}
SOURCE_PRIOR_POLICY = {"CEDGE-Policy, 16 synthetic, source prior": "cedge-policy-syn16-cpu-seed0"}


def print_quality(run_dir: str) -> None:
    """The synthetic data's target-dynamics RMSE as the run recorded it."""
    quality = json.load(open(os.path.join(run_dir, "run.json"))).get("synthetic_quality")
    if quality:
        print("    " + quality_line(quality))


def report_halfcheetah(task: str) -> None:
    report_stop39_planners(task)
    print_planner("  unguided planner (source + target prior)",
                  os.path.join(STOP40, task, "cedge-planner-none-st-prior-cpu-seed0"), width=46)
    root = os.path.join(STOP40, task)
    recorded = {k: v for k, v in ST_PRIOR_POLICY.items() if os.path.isdir(os.path.join(root, v))}
    if recorded:
        print_scores(root, recorded, low=20)
        print_quality(os.path.join(root, next(iter(recorded.values()))))
    # stop 38's share runs (gravity-0.5) and stop 37's (friction-0.1), and IQL on the same target data
    stop38 = os.path.join(HERE, "runs_avx2zen3_stop38", task)
    source_run = next(iter(SOURCE_PRIOR_POLICY.values()))
    if os.path.isdir(os.path.join(stop38, source_run)):
        policy_root, iql_root = stop38, stop38
    else:
        policy_root = os.path.join(HERE, "runs_avx2zen3_stop37", task)
        iql_root = os.path.join(HERE, "runs_avx2zen3_stop36", task)
    print_scores(policy_root, SOURCE_PRIOR_POLICY, low=20)
    print_quality(os.path.join(policy_root, source_run))
    print_scores(iql_root, IQL, low=20)


if __name__ == "__main__":
    for task in ("HalfCheetah-gravity-0.5", "HalfCheetah-friction-0.1"):
        report_halfcheetah(task)
    task = "HalfCheetah-gravity-2.0"  # held out: the planners as the cpu preset now resolves, unchanged
    report_stop39_planners(task)
    print_planner("  unguided planner (source + target prior)",
                  os.path.join(STOP40, task, "cedge-planner-none-st-prior-cpu-seed0"), width=46)
    task = "Hopper-gravity-0.5"
    print(task, "(target data 48.8)")
    for label, run in HOPPER_PLANNERS.items():
        print_planner("  " + label, os.path.join(STOP40, task, run), width=46)
    task = "Hopper-friction-2.0"  # held out: CEDGE-Policy at the cpu preset as it now resolves (+syn16)
    print(task, "(target data 11.1)")
    root = os.path.join(STOP40, task)
    print_scores(root, {"CEDGE-Policy, 16 synthetic, source prior": "cedge-policy-syn16-cpu-seed0"}, low=20)
    print_quality(os.path.join(root, "cedge-policy-syn16-cpu-seed0"))
    stop35 = os.path.join(HERE, "runs_avx2zen3_stop35", task)
    print_scores(stop35, {"CEDGE-Policy, 256 synthetic (stop 35)": "cedge-policy_dyn_data-starts-cpu-seed0"}, low=20)
    print_scores(stop35, IQL, low=20)
