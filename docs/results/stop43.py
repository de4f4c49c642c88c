"""Stop 43's cells from the committed records: how the Hopper policies' episodes end, the Hopper-gravity-0.5
planner ranked by the env's termination rule or by a target-data critic (probes), the cpu preset's
planner ranked by that critic (`--set planner_rank=critic`, 5 deterministic episodes cut at 300 steps),
and the critic's training log beside stop 36's IQL on the target data (the same networks).

    python3 docs/results/stop43.py
"""

import csv
import os

from heldout_stop34 import HERE
from stop41 import print_planner

STOP43 = os.path.join(HERE, "runs_avx2zen3_stop43", "Hopper-gravity-0.5")
PROBES = ("termination_probe_hopper_stop43.txt", "planner_probe_Hopper-gravity-0.5_rank_stop43.txt")


def last_losses(log: str) -> list[str]:
    """The last row's step and losses of an IQL log.csv (step, time, rate, then the losses)."""
    with open(log) as f:
        rows = list(csv.reader(f))
    header, last = rows[0], rows[-1]
    return [f"{k}={v}" for k, v in zip(header, last) if k in ("step", "v_loss", "q_loss", "actor_loss")]


if __name__ == "__main__":
    for name in PROBES:
        print(f"{name}:")
        print(open(os.path.join(HERE, name)).read().rstrip() + "\n")
    print("Hopper-gravity-0.5, episodes cut at 300 steps")
    print_planner("CEDGE-Planner, ranked by the target critic", os.path.join(STOP43, "cedge-planner_critic-cpu-seed0"),
                  "eval_max300steps")
    for label, log in (("critic (this stop)", os.path.join(STOP43, "cedge-planner_critic-cpu-seed0", "critic", "log.csv")),
                       ("IQL target (rebuilt)", os.path.join(STOP43, "iql-target-cpu-seed0", "iql", "log.csv")),
                       ("IQL target (stop 36)", os.path.join(HERE, "runs_avx2zen3_stop36", "Hopper-gravity-0.5",
                                                              "iql-target-cpu-seed0", "iql", "log.csv"))):
        if os.path.isfile(log):
            print(f"  {label:24s} " + " ".join(last_losses(log)))
