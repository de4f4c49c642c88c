"""Stop 39's cells from the committed run records: Diffuser (its own source + target prior, guided
and ranked by its return-to-go value) on the HalfCheetah tasks' target-world medium data beside
stop 38's planners on the same data (5 deterministic episodes each), CEDGE-Planner over a prior trained on source + target data
(`--set prior_data=source+target`, the Diffuser run's prior reused), and CEDGE-Policy on
Hopper-gravity-0.5 with 16 synthetic rows per IQL batch beside stop 36's runs on the same target
data (40 episodes each: the run's own 10 and 10 more for each of env seeds 1, 2, 3).

    python3 docs/results/stop39.py
"""

import os

from heldout_stop34 import HERE, print_scores
from synthetic_batch_stop37 import IQL, SHARES
from synthetic_batch_stop38 import print_planner

PLANNERS = {"unguided planner": ("runs_avx2zen3_stop38", "cedge-planner-none-cpu-seed0"),
            "CEDGE-Planner (+dyn)": ("runs_avx2zen3_stop38", "cedge-planner-cpu-seed0"),
            "Diffuser (source + target prior, value)": ("runs_avx2zen3_stop39", "diffuser-cpu-seed0"),
            "CEDGE-Planner (+dyn, source + target prior)": ("runs_avx2zen3_stop39", "cedge-planner-st-prior-cpu-seed0")}
# HalfCheetah-friction-0.1's CEDGE-Planner on these data is stop 36's run (its label still named +dyn)
ELSEWHERE = {("HalfCheetah-friction-0.1", "CEDGE-Planner (+dyn)"): ("runs_avx2zen3_stop36", "cedge-planner_dyn-cpu-seed0")}


def report_planners(task: str) -> None:
    """Each planner's 5 deterministic episodes, mean and each; planners not recorded are skipped."""
    print(task)
    for label, where in PLANNERS.items():
        stop_dir, run = ELSEWHERE.get((task, label), where)
        print_planner("  " + label, os.path.join(HERE, stop_dir, task, run), width=46)


if __name__ == "__main__":
    for task in ("HalfCheetah-gravity-0.5", "HalfCheetah-friction-0.1", "HalfCheetah-gravity-2.0"):
        report_planners(task)
    task = "Hopper-gravity-0.5"
    print(task, "(target data 48.8)")
    stop36 = os.path.join(HERE, "runs_avx2zen3_stop36", task)
    stop39 = os.path.join(HERE, "runs_avx2zen3_stop39", task)
    print_scores(stop36, {"CEDGE-Policy, 256 synthetic + 256 target": "cedge-policy_dyn_data-starts-cpu-seed0"}, low=20)
    print_scores(stop39, {k: v for k, v in SHARES.items() if "16 synthetic" in k
                          and os.path.isdir(os.path.join(stop39, v))}, low=20)
    print_scores(stop36, IQL, low=20)
