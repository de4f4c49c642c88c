"""Where a prior's physics error sits: by temperature, conditioning, time step and dimension.

    python benchmarks/prior_error_breakdown.py --prior runs/priors/HalfCheetah-source-KEY/prior \
        --task HalfCheetah-gravity-0.5

Samples --segments segments (first states inpainted from the task's source data, or
unconditioned) at each --temperatures value and replays their transitions through the true
simulator of the robot's SOURCE world. Prints the mean and median per-transition RMSE (raw
units), the mean per time step inside the segment, the four dimensions with the largest RMSE,
and the fraction of actions the prior puts outside [-1, 1].

With ``--levels K...``, also where the denoiser itself loses the physics: data segments (first
state inpainted) are noised to each level k and denoised once; the script prints the physics error
of the noised segment (x_k / sqrt(abar_k), the naive estimate), of the denoiser's x0 estimate, and
of that estimate after ``--refine`` more rounds of re-noising to k and denoising. At k = 1 the
estimate IS the sampler's last step (its posterior variance is 0), so if the one-shot estimate of
real data is already as unphysical as the samples, the floor is the denoiser's precision at the
lowest noise level, not the sampling chain.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from cedge_agent.config import GuidanceConfig
from cedge_agent.diagnostics.prior_quality import source_task
from cedge_agent.models import diffusion
from cedge_agent.models.data import SegmentDataset, unnormalize_trajectories
from cedge_agent.models.diffusion import TrajectoryPrior, first_state_mask
from cedge_agent.sampling.sampler import GuidedSampler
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
    ap.add_argument("--levels", type=int, nargs="*", default=[], help="noise levels k of the one-shot denoising probe")
    ap.add_argument("--refine", type=int, default=3, help="re-noise/denoise rounds at the same level")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    prior = TrajectoryPrior.load(args.prior)
    src = datasets.load(args.task, kind="source", n_transitions=args.source_transitions)
    seg = SegmentDataset(src, prior.horizon, prior.normalizer)
    x0 = seg.segments(seg.sample_segment_idx(args.segments, torch.Generator().manual_seed(0)))
    dyn = TrueDynamics(source_task(args.task.split("-")[0]))
    od, n = prior.obs_dim, args.segments
    if args.levels:
        level_probe(prior, x0, dyn, args.levels, args.refine)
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


def segments_error(prior: TrajectoryPrior, x: torch.Tensor, dyn: TrueDynamics) -> float:
    """Mean RMSE (raw units) of the transitions inside normalized segments x against ``dyn``."""
    od = prior.obs_dim
    obs, act = unnormalize_trajectories(x, prior.normalizer)
    obs, act = obs.numpy(), act.numpy().clip(-1, 1)
    err = dyn.transition_errors(obs[:, :-1].reshape(-1, od), act[:, :-1].reshape(-1, act.shape[2]),
                                obs[:, 1:].reshape(-1, od))
    return float(err.rmse[err.exact].mean())


def loss_at_levels(prior: TrajectoryPrior, x0: torch.Tensor, k: torch.Tensor, abar_k: torch.Tensor,
                   gen: torch.Generator) -> torch.Tensor:
    """The prior's training loss (``diffusion.prior_loss``: inpainting but for ``uncond_prob`` of the
    rows, the first-action weight) at levels k (B,), integer or fractional, whose abar the caller gives."""
    b = x0.shape[0]
    noise = torch.randn(x0.shape, generator=gen)
    cond = torch.rand(b, generator=gen) >= prior.config.uncond_prob
    known, ch = first_state_mask(b, prior.horizon, prior.obs_dim, prior.transition_dim, cond, x0.device)
    a = abar_k.to(x0.dtype)[:, None, None]
    xk = torch.where(known, x0, a.sqrt() * x0 + (1 - a).sqrt() * noise)
    pred = prior.denoise(xk, k.float(), ch).float()
    weight = (~known).float() * diffusion._entry_weights(prior, x0.device)
    return ((pred - x0).pow(2) * weight).sum() / weight.sum()


@torch.no_grad()
def level_probe(prior: TrajectoryPrior, x0: torch.Tensor, dyn: TrueDynamics, levels: list[int], refine: int) -> None:
    """One-shot denoising of data segments at each level: see the module docstring."""
    sched = prior.schedule()
    b, od = x0.shape[0], prior.obs_dim
    known, ch = first_state_mask(b, prior.horizon, od, prior.transition_dim, None, x0.device)
    print(f"data segments themselves: {segments_error(prior, x0, dyn):.3f}", flush=True)
    for level in levels:
        if not 1 <= level <= sched.n_timesteps:
            raise SystemExit(f"--levels {level}: a level must lie in 1..{sched.n_timesteps} (the prior's T)")
        gen = torch.Generator().manual_seed(level)
        k = torch.full((b,), level, dtype=torch.long)
        xk = torch.where(known, x0, sched.q_sample(x0, k, torch.randn(x0.shape, generator=gen)))
        naive = torch.where(known, x0, xk / sched.sqrt_abar[level])
        est = torch.where(known, x0, prior.denoise(xk, k.float(), ch).float())
        rounds = [segments_error(prior, est, dyn)]
        for _ in range(refine):
            xk = torch.where(known, x0, sched.q_sample(est, k, torch.randn(x0.shape, generator=gen)))
            est = torch.where(known, x0, prior.denoise(xk, k.float(), ch).float())
            rounds.append(segments_error(prior, est, dyn))
        print(f"level {level} (noise std {float(sched.sqrt_one_minus_abar[level]):.4f}): noised "
              f"{segments_error(prior, naive, dyn):.3f}, denoised {rounds[0]:.3f}, refined "
              f"{[round(r, 3) for r in rounds[1:]]}", flush=True)


if __name__ == "__main__":
    main()
