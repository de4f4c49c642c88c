"""Stop 41's cells from the committed run records: the Hopper planners with and without the target
dynamics model's pull (5 deterministic episodes each, their lengths), beside stop 40's runs on the
same prior and energies (their content hashes are printed: equal hashes, equal networks), and the
guidance sweeps from the target data's states.

    python3 docs/results/stop41.py
"""

import json
import os

from heldout_stop34 import HERE

STOP40 = os.path.join(HERE, "runs_avx2zen3_stop40")
STOP41 = os.path.join(HERE, "runs_avx2zen3_stop41")
PLANNERS = {
    "Hopper-gravity-0.5": [
        ("unguided planner (stop 40)", os.path.join(STOP40, "Hopper-gravity-0.5", "cedge-planner-none-cpu-seed0")),
        ("CEDGE-Planner +dyn (stop 40)", os.path.join(STOP40, "Hopper-gravity-0.5", "cedge-planner-cpu-seed0")),
        ("CEDGE-Planner, no dynamics model", os.path.join(STOP41, "Hopper-gravity-0.5", "cedge-planner-cpu-seed0")),
    ],
    "Hopper-friction-2.0": [
        ("unguided planner", os.path.join(STOP41, "Hopper-friction-2.0", "cedge-planner-none-cpu-seed0")),
        ("CEDGE-Planner, no dynamics model", os.path.join(STOP41, "Hopper-friction-2.0", "cedge-planner-cpu-seed0")),
    ],
}
SWEEPS = ("guidance_sweep_Hopper-gravity-0.5_target_starts.txt", "guidance_sweep_Hopper-gravity-0.5_planner_choice.txt")


def print_planner(label: str, run_dir: str, results: str = "eval") -> None:
    """Mean, each episode's score and length, and the prior's and energies' content hashes
    (of RUN/results: eval, or a cut evaluation's eval_maxNsteps[-TASK], whose cut is printed)."""
    path = os.path.join(run_dir, results, "results.json")
    if not os.path.isfile(path):
        return
    result = json.load(open(path))
    scores = [float(x) for per_seed in result["normalized_scores"] for x in per_seed]
    lengths = [int(n) for per_seed in result["lengths"] for n in per_seed]
    stages = json.load(open(os.path.join(run_dir, "run.json")))["stages"]
    hashes = "prior {} energies {}".format(stages["prior"]["outputs"]["content_hash"],
                                           stages["energies"]["outputs"]["content_hash"])
    cut = result.get("extra", {}).get("max_episode_steps")
    if results != "eval" and cut:
        hashes = f"cut {cut}; {hashes}"
    print(f"  {label:40s} {sum(scores) / len(scores):6.2f}: "
          + ", ".join(f"{s:.1f} ({n})" for s, n in zip(scores, lengths)) + f"  [{hashes}]")


if __name__ == "__main__":
    for task, runs in PLANNERS.items():
        print(task)
        for label, run_dir in runs:
            print_planner(label, run_dir)
    for name in SWEEPS:
        path = os.path.join(HERE, name)
        if os.path.isfile(path):
            print(f"\n{name}:")
            print(open(path).read().rstrip())
