"""Stop 49's HalfCheetah-gravity-0.5 cells on a 2-core AMD EPYC (family 26, native bfloat16): the
cpu preset's pipeline on its own 5,000-step prior and on a 30,000-step one (6x the segments), and
IQL on source + target, from the records in runs_avx512zen5_stop49/. Per prior: its final model
error (RMSE against the source simulator from 256 fixed first states), the synthetic data's
target-dynamics RMSE (source replayed / unguided / guided / guided + filtered) and CEDGE-Policy over
40 episodes (the run's 10, then evaluate.py seeds 1-3); the 30,000-step prior's model error along
its training.

    python3 docs/results/stop49.py
"""

import csv
import json
import os
import statistics

HERE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "runs_avx512zen5_stop49")
RUNS = os.path.join(HERE, "HalfCheetah-gravity-0.5")


def model_errors(name: str) -> list[tuple[int, float]]:
    with open(os.path.join(HERE, "priors", f"HalfCheetah-{name}-prior_train.csv"), newline="") as f:
        return [(int(r["step"]), float(r["model_error"])) for r in csv.DictReader(f) if r["model_error"]]


def scores(run: str) -> tuple[float, float, list[float]]:
    """Mean, standard error and per-file means of a run's 40 evaluation episodes."""
    files = [os.path.join(RUNS, run, "eval", "results.json")]
    files += [os.path.join(RUNS, run, "eval30", f"seed{s}", "results.json") for s in (1, 2, 3)]
    episodes, per_file = [], []
    for path in files:
        with open(path, encoding="utf-8") as f:
            got = [x for row in json.load(f)["normalized_scores"] for x in row]
        episodes += got
        per_file.append(statistics.fmean(got))
    return statistics.fmean(episodes), statistics.stdev(episodes) / len(episodes) ** 0.5, per_file


def main() -> None:
    print("| prior | model error | source replayed / unguided / guided / guided + filtered | CEDGE-Policy (40 episodes) | per 10 |")
    print("|---|---|---|---|---|")
    for steps in (5000, 30000):
        run = f"cedge-policy-cpu-prior{steps // 1000}k-seed0"
        with open(os.path.join(RUNS, run, "run.json"), encoding="utf-8") as f:
            q = json.load(f)["synthetic_quality"]
        keys = ("source_replayed_dynamics_rmse", "unguided_dynamics_rmse", "guided_dynamics_rmse",
                "guided_filtered_dynamics_rmse")
        mean, se, per = scores(run)
        print(f"| width 32, {steps:,} steps | {model_errors(f'steps{steps}')[-1][1]:.3f} | "
              f"{' / '.join(f'{q[k]:.3f}' for k in keys)} | {mean:.2f} ± {se:.2f} | {', '.join(f'{p:.1f}' for p in per)} |")
    mean, se, per = scores("iql-source_target-cpu-seed0")
    print(f"| IQL on source + target | | | {mean:.2f} ± {se:.2f} | {', '.join(f'{p:.1f}' for p in per)} |")
    print("\nthe 30,000-step prior's model error along training (step: error)")
    print(", ".join(f"{s:,}: {e:.3f}" for s, e in model_errors("steps30000") if s % 2500 == 0))


if __name__ == "__main__":
    main()
