"""Where a prior's physics error sits: by temperature, conditioning, time step and dimension.

    python benchmarks/prior_error_breakdown.py --prior runs/priors/HalfCheetah-source-KEY/prior \
        --task HalfCheetah-gravity-0.5

Samples --segments segments (first states inpainted from the task's source data, or
unconditioned) at each --temperatures value and replays their transitions through the true
simulator of the robot's SOURCE world. Prints the mean and median per-transition RMSE (raw
units), the mean per time step inside the segment, the four dimensions with the largest RMSE,
and the fraction of actions the prior puts outside [-1, 1].
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from cedge_agent.config import GuidanceConfig
from cedge_agent.data import SegmentDataset, unnormalize_trajectories
from cedge_agent.diffusion import TrajectoryPrior
from cedge_agent.prior_quality import source_task
from cedge_agent.sampler import GuidedSampler
from odrl_envs import datasets
from odrl_envs.dynamics import TrueDynamics


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--prior", required=True)
    ap.add_argument("--task", required=True, help="a task of the prior's robot (its source data give the first states)")
    ap.add_argument("--source-transitions", type=int, default=200_000)
    ap.add_argument("--segments", type=int, default=256)
    ap.add_argument("--temperatures", type=float, nargs="+", default=[1.0, 0.5, 0.0])
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    prior = TrajectoryPrior.load(args.prior)
    src = datasets.load(args.task, kind="source", n_transitions=args.source_transitions)
    seg = SegmentDataset(src, prior.horizon, prior.normalizer)
    x0 = seg.segments(seg.sample_segment_idx(args.segments, torch.Generator().manual_seed(0)))
    dyn = TrueDynamics(source_task(args.task.split("-")[0]))
    od, n = prior.obs_dim, args.segments
    for temp in args.temperatures:
        for cond in (True, False):
            sampler = GuidedSampler(prior.denoise, prior.schedule(), prior.horizon, od, prior.act_dim, None,
                                    GuidanceConfig(temperature=temp))
            gen = torch.Generator().manual_seed(1)
            x = sampler.sample(n=None if cond else n, first_obs=x0[:, 0, :od] if cond else None, generator=gen).trajectories
            obs, act = unnormalize_trajectories(x, prior.normalizer)
            obs, act = obs.numpy(), act.numpy().clip(-1, 1)
            h = obs.shape[1]
            err = dyn.transition_errors(obs[:, :-1].reshape(-1, od), act[:, :-1].reshape(-1, act.shape[2]),
                                        obs[:, 1:].reshape(-1, od))
            rmse, exact = err.rmse.reshape(n, h - 1), err.exact.reshape(n, h - 1)
            diff = obs[:, 1:].reshape(-1, od) - err.true_next_obs
            per_dim = np.sqrt((diff[err.exact] ** 2).mean(0))
            worst = np.argsort(-per_dim)[:4]
            per_t = [round(float(rmse[:, t][exact[:, t]].mean()), 3) for t in range(min(h - 1, 4))]
            print(f"temperature {temp} {'conditioned' if cond else 'unconditioned'}: mean {rmse[exact].mean():.3f} "
                  f"median {np.median(rmse[exact]):.3f} per step {per_t} worst dims {worst.tolist()} "
                  f"{per_dim[worst].round(3).tolist()} |a|>1 {(np.abs(x[..., od:].numpy()) > 1).mean():.3f}", flush=True)


if __name__ == "__main__":
    main()
