"""Stop 45's cells from the committed run records: every Hopper-gravity-0.5 planner of the cpu
preset's comparison at a second evaluation seed (other env starts and planner noise), so that each
stands on ten deterministic episodes, and Diffuser on the held-out Hopper-friction-2.0 (its
source + target prior's model error, and 5 episodes). Each episode's score and length are printed,
with the prior's and energies' content hashes (equal hashes, equal networks).

    python3 docs/results/stop45.py
"""

import csv
import json
import os

from heldout_stop34 import HERE
from stop41 import print_planner

STOP = {n: os.path.join(HERE, f"runs_avx2zen3_stop{n}") for n in (40, 42, 44, 45)}
# label, seed 0's (records, results dir), seed 1's records; every run's seed 1 is RUN/eval_seed1
HOPPER_G05 = [
    ("unguided, one candidate", (STOP[40], "eval"), STOP[45], "cedge-planner-none-cpu-seed0"),
    ("unguided, critic-ranked", (STOP[44], "eval"), STOP[45], "cedge-planner-none_critic-cpu-seed0"),
    ("CEDGE-Planner, critic-ranked", (STOP[44], "eval"), STOP[44], "cedge-planner_critic-cpu-seed0"),
    ("Diffuser", (STOP[42], "eval_max200steps"), STOP[45], "diffuser-cpu-seed0"),
]
DIFFUSER_F20 = os.path.join(STOP[45], "Hopper-friction-2.0", "diffuser-cpu-seed0")


def scores(run_dir: str, results: str) -> list[float]:
    """Every episode's normalized score of RUN/results/results.json ([] where it is missing)."""
    path = os.path.join(run_dir, results, "results.json")
    if not os.path.isfile(path):
        return []
    return [float(x) for per_seed in json.load(open(path))["normalized_scores"] for x in per_seed]


def last_model_error(prior_dir: str) -> str:
    """The last logged model error of a prior's training log, with its step."""
    path = os.path.join(prior_dir, "prior_train.csv")
    if not os.path.isfile(path):
        return "no log"
    rows = [r for r in csv.DictReader(open(path)) if r.get("model_error")]
    return f"{float(rows[-1]['model_error']):.3f} at step {rows[-1]['step']}" if rows else "not logged"


if __name__ == "__main__":
    task = "Hopper-gravity-0.5"
    print(f"{task} (dev, data 48.8): evaluation seeds 0 and 1, 5 episodes each")
    for label, (root0, results0), root1, run in HOPPER_G05:
        print_planner(f"{label}, seed 0", os.path.join(root0, task, run), results0)
        print_planner(f"{label}, seed 1", os.path.join(root1, task, run), "eval_seed1")
        both = scores(os.path.join(root0, task, run), results0) + scores(os.path.join(root1, task, run), "eval_seed1")
        if both:
            print(f"  {label + ', ' + str(len(both)) + ' episodes':40s} {sum(both) / len(both):6.2f}")
    print("Hopper-friction-2.0 (held out, data 11.1): Diffuser")
    prior = os.path.join(STOP[45], "priors")
    for name in sorted(os.listdir(prior)) if os.path.isdir(prior) else []:
        print(f"  its prior {name}: model error {last_model_error(os.path.join(prior, name))}")
    print_planner("Diffuser", DIFFUSER_F20)
