"""Synthetic-generation throughput (transitions/s) of guided, unconditioned sampling + energies.

    python benchmarks/bench_generation.py [--segments 1024 --repeats 2 --threads 1]

Paper architecture: HalfCheetah H = 4, channels 32/128/256; Walker2d H = 32,
channels 32/64/128/256; T = 20 steps, all three energies guiding. Weights are freshly initialised
(speed does not depend on training). One segment gives H - 1 transitions, so H = 32 yields ~10x
more transitions per segment than H = 4. Background jobs on the same cores lower the figures.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

import numpy as np
import torch

from cedge_agent.experiments.presets import make_config
from cedge_agent.models.data import GaussianNormalizer
from cedge_agent.models.diffusion import TrajectoryPrior
from cedge_agent.models.energies import EnergySet
from cedge_agent.sampling.synthetic import sampler_fns

DIMS = {"HalfCheetah": (17, 6), "Walker2d": (17, 6)}


def bench(robot: str, dtype: str, segments: int, repeats: int) -> tuple[float, float]:
    obs_dim, act_dim = DIMS[robot]
    cfg = make_config("paper", robot)
    torch.manual_seed(0)
    prior = TrajectoryPrior(cfg.prior, obs_dim, act_dim, GaussianNormalizer(torch.zeros(obs_dim), torch.ones(obs_dim)))
    energies = EnergySet(cfg.energy, prior)
    prior.eval(), energies.eval()
    fns = sampler_fns(prior, energies, dataclasses.replace(cfg.guidance, dtype=dtype))
    fns.energy(*fns.sample(8, 0))  # warm-up
    rates = []
    for r in range(repeats):
        t0 = time.perf_counter()
        o, a = fns.sample(segments, r)
        fns.energy(o, a)
        rates.append(segments * (prior.horizon - 1) / (time.perf_counter() - t0))
    return float(np.median(rates)), float(max(rates))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--segments", type=int, nargs=2, default=[1024, 128], help="segments per call: H=4, H=32")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    print(f"load average: {os.getloadavg()}; torch threads: {args.threads}")
    print("robot        H  segments  dtype      transitions/s (median, max)")
    for (robot, h), n in zip((("HalfCheetah", 4), ("Walker2d", 32)), args.segments):
        for dtype in ("float32", "bfloat16"):
            med, best = bench(robot, dtype, n, args.repeats)
            print(f"{robot:<11s} {h:>2d}  {n:>8d}  {dtype:<9s}  {med:9.0f}  {best:9.0f}")


if __name__ == "__main__":
    main()
