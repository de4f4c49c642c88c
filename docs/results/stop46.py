"""Stop 46's prior probes on HalfCheetah (the cpu preset's source prior, float32, one core each):
the model error (generated transitions' RMSE against the source simulator, the same 256 first
states) along training for the preset's prior (stop 37's log: width 32, 5,000 steps of 1,024), the
same network over 15,000 steps (3x the segments, its cosine schedule stretched to match) and a
network of twice the width (64 base channels, the preset's 5,000 steps and schedule). Rows at equal
steps of the 5,000-step schedule compare the widths at equal segments seen and learning rate.

It also prints each prior's synthetic data (CEDGE-Policy's generator at the cpu preset:
target-dynamics RMSE of unguided, guided and guided + filtered transitions) and the width-64
prior's CEDGE-Policy score (40 episodes), beside stop 38's cells for the preset's prior.

    python3 docs/results/stop46.py
"""

import csv
import json
import os
import statistics

HERE = os.path.dirname(os.path.abspath(__file__))
LOGS = [
    ("width 32, 5,000 steps (cpu preset, stop 37)", os.path.join(HERE, "runs_avx2zen3_stop37", "priors",
                                                                 "HalfCheetah-source_prior_train.csv")),
    ("width 64, 5,000 steps", os.path.join(HERE, "runs_avx2zen3_stop46", "priors",
                                           "HalfCheetah-source-width64_prior_train.csv")),
    ("width 32, 15,000 steps", os.path.join(HERE, "runs_avx2zen3_stop46", "priors",
                                            "HalfCheetah-source-steps15000_prior_train.csv")),
]


def curve(path: str) -> dict[int, tuple[float, float]]:
    """step -> (model error, a0 error at k = 1) of a prior's training log ({} where it is missing)."""
    if not os.path.isfile(path):
        return {}
    return {int(r["step"]): (float(r["model_error"]), float(r["a0_error_k1"]))
            for r in csv.DictReader(open(path)) if r.get("model_error")}


RUNS = [
    ("width 32, 5,000 steps (stop 38)", os.path.join(HERE, "runs_avx2zen3_stop38", "HalfCheetah-gravity-0.5",
                                                     "cedge-policy-syn16-cpu-seed0"), ["eval", "eval30/seed1",
                                                                                       "eval30/seed2", "eval30/seed3"]),
    ("width 64, 5,000 steps", os.path.join(HERE, "runs_avx2zen3_stop46", "HalfCheetah-gravity-0.5", "policy-width64"),
     ["eval"]),
    ("width 32, 15,000 steps", os.path.join(HERE, "runs_avx2zen3_stop46", "HalfCheetah-gravity-0.5",
                                            "policy-steps15000"), []),
]


def policy_scores(run_dir: str, results: list[str]) -> list[float]:
    """Every episode's normalized score over the run's results directories that exist."""
    out = []
    for name in results:
        path = os.path.join(run_dir, name, "results.json")
        if os.path.isfile(path):
            out += [float(x) for per_seed in json.load(open(path))["normalized_scores"] for x in per_seed]
    return out


def print_downstream() -> None:
    print("HalfCheetah-gravity-0.5 synthetic data (target-dynamics RMSE) and CEDGE-Policy (cpu preset, 16 rows)")
    for label, run_dir, results in RUNS:
        q = json.load(open(os.path.join(run_dir, "run.json"))).get("synthetic_quality") or {}
        cells = " / ".join(f"{q[k]:.3f}" for k in ("source_replayed_dynamics_rmse", "unguided_dynamics_rmse",
                                                   "guided_dynamics_rmse", "guided_filtered_dynamics_rmse") if k in q)
        s = policy_scores(run_dir, results)
        policy = (f"{statistics.mean(s):.2f} ± {statistics.stdev(s) / len(s) ** 0.5:.2f} over {len(s)} episodes"
                  if len(s) > 1 else "not trained to the end")
        print(f"  {label:34s} replayed / unguided / guided / filtered {cells}; CEDGE-Policy {policy}")


if __name__ == "__main__":
    curves = [(label, curve(path)) for label, path in LOGS]
    steps = sorted({s for _, c in curves for s in c})
    print("step    " + "".join(f"{label:>46s}" for label, _ in curves))
    for s in steps:
        cells = [f"{c[s][0]:.3f} (a0 {c[s][1]:.4f})" if s in c else "-" for _, c in curves]
        print(f"{s:<8d}" + "".join(f"{cell:>46s}" for cell in cells))
    print("model error (a0 error at k = 1); HalfCheetah-gravity-0.5's gap (source data replayed in the target "
          "world) is 0.133, HalfCheetah-friction-0.1's 0.175")
    print_downstream()
