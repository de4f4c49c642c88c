"""How much of the state space kept synthetic transitions cover: the torso's pitch angle
(observation 1; |pitch| > 1 is a cheetah on its back), the forward velocity (observation 8) and the
rewards, of the source data, the target data and each run's synthetic data
(HalfCheetah-gravity-0.5, data seed 0; needs the runs' synthetic.hdf5, which are not committed).

    python docs/results/synthetic_coverage_stop32.py runs/HalfCheetah-gravity-0.5/RUN [RUN ...]
"""
import os
import sys

import h5py
import numpy as np

from odrl_envs import datasets

TASK = "HalfCheetah-gravity-0.5"


def row(name: str, d) -> str:
    o, r = np.asarray(d["observations"]), np.asarray(d["rewards"])
    p = np.percentile(o[:, 1], [0.1, 1, 99, 99.9])
    return (f"{name:48s} {len(o):7d}  pitch p0.1 {p[0]:+.2f} p1 {p[1]:+.2f} p99 {p[2]:+.2f} p99.9 {p[3]:+.2f}"
            f"  |pitch|>1 {np.mean(np.abs(o[:, 1]) > 1):.4f}  vx {o[:, 8].mean():.2f}  reward p1 {np.percentile(r, 1):+.2f}"
            f" mean {r.mean():.2f}")


source = datasets.load(TASK, "source", n_transitions=200_000, seed=0, build=False, progress=False)
target = datasets.load(TASK, "target", seed=0, build=False, progress=False)
print(row("source data", source))
print(row("target data", target))
for run in sys.argv[1:]:
    with h5py.File(os.path.join(run, "synthetic", "synthetic.hdf5"), "r") as f:
        print(row(os.path.basename(run.rstrip("/")), {k: f[k][:] for k in ("observations", "rewards")}))
