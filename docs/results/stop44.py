"""Stop 44's cells from the committed run records: the Hopper planners ranked by a target critic
(`planner_rank=critic`, from this stop the cpu preset's ranking on Hopper) over full 1,000-step
episodes, guided and unguided, on the dev task Hopper-gravity-0.5 and the held-out
Hopper-friction-2.0, beside the return-ranked planners and Diffuser of stops 40-42 (5 deterministic
episodes each; their lengths, and the prior's and energies' content hashes: equal hashes, equal networks).

    python3 docs/results/stop44.py
"""

import os

from heldout_stop34 import HERE
from stop41 import print_planner

STOP = {n: os.path.join(HERE, f"runs_avx2zen3_stop{n}") for n in (40, 41, 42, 43, 44)}
PLANNERS = {
    "Hopper-gravity-0.5": [
        ("unguided, one candidate (stop 40)", STOP[40], "cedge-planner-none-cpu-seed0"),
        ("CEDGE-Planner, return-ranked (stop 41)", STOP[41], "cedge-planner-cpu-seed0"),
        ("Diffuser (stop 42; every episode over by 200 steps)", STOP[42], "diffuser-cpu-seed0", "eval_max200steps"),
        ("unguided, critic-ranked", STOP[44], "cedge-planner-none_critic-cpu-seed0"),
        ("CEDGE-Planner, critic-ranked", STOP[44], "cedge-planner_critic-cpu-seed0"),
    ],
    "Hopper-friction-2.0": [
        ("unguided, one candidate (stop 41)", STOP[41], "cedge-planner-none-cpu-seed0"),
        ("CEDGE-Planner, return-ranked (stop 41)", STOP[41], "cedge-planner-cpu-seed0"),
        ("unguided, critic-ranked", STOP[44], "cedge-planner-none_critic-cpu-seed0"),
        ("CEDGE-Planner, critic-ranked", STOP[44], "cedge-planner_critic-cpu-seed0"),
    ],
}

if __name__ == "__main__":
    for task, runs in PLANNERS.items():
        print(task)
        for label, root, run, *results in runs:
            print_planner(label, os.path.join(root, task, run), *results)
    print("Hopper-gravity-0.5, the critic-ranked CEDGE-Planner, evaluation seed 1 (other env starts and planner noise)")
    print_planner("CEDGE-Planner, critic-ranked", os.path.join(STOP[44], "Hopper-gravity-0.5",
                                                             "cedge-planner_critic-cpu-seed0"), "eval_seed1")
    print("Hopper-gravity-0.5, the critic-ranked CEDGE-Planner cut at 300 steps (stop 43)")
    print_planner("CEDGE-Planner, critic-ranked", os.path.join(STOP[43], "Hopper-gravity-0.5",
                                                             "cedge-planner_critic-cpu-seed0"), "eval_max300steps")
