"""Stop 42's cells from the committed run records: Hopper-gravity-0.5's planners over a source + target
prior (CEDGE-Planner, Diffuser), 5 deterministic episodes cut at 200 steps
(`evaluate.py --max-episode-steps 200`), each episode's score and length, the prior's and energies'
content hashes (equal hashes, equal networks), beside the probes of the prior alone.

    python3 docs/results/stop42.py
"""

import os

from heldout_stop34 import HERE
from stop41 import print_planner

STOP42 = os.path.join(HERE, "runs_avx2zen3_stop42", "Hopper-gravity-0.5")
PLANNERS = [
    ("CEDGE-Planner, source + target prior", "cedge-planner_st-prior-cpu-seed0"),
    ("Diffuser (its source + target prior)", "diffuser-cpu-seed0"),
]
PROBES = ("planner_probe_Hopper-gravity-0.5_prior_stop42.txt", "planner_probe_Hopper-source_prior_stop42.txt")


if __name__ == "__main__":
    print("Hopper-gravity-0.5, episodes cut at 200 steps")
    for label, run in PLANNERS:
        print_planner(label, os.path.join(STOP42, run), "eval_max200steps")
    print("Hopper-source (the source world), episodes cut at 250 steps")
    print_planner("CEDGE-Planner (cpu preset), source prior", os.path.join(STOP42, "cedge-planner-cpu-seed0"),
                  "eval_max250steps-Hopper-source")
    for name in PROBES:
        path = os.path.join(HERE, name)
        if os.path.isfile(path):
            print(f"\n{name}:")
            print(open(path).read().rstrip())
