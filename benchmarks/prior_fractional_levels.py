"""Would a schedule that ends at a lower noise level make the prior's samples physical?

    python benchmarks/prior_fractional_levels.py --prior runs/priors/HalfCheetah-source-KEY/prior \
        --task HalfCheetah-gravity-0.5 --steps 1000 --tail 0.5 0.25 0.1 0.05

The cosine schedule with T = 20 ends at a noise std of 0.089 (level 1), and data segments noised
to that level and denoised once keep most of the physics error noise gives them
(`prior_error_breakdown.py --levels`): the sampler's last step decides the physics. This probe
fine-tunes a copy of a trained prior on fractional levels k in (0, 1] (the same cosine formula,
abar(k) = f(k) / f(0), continuous in k; half of each batch on the integer levels it was trained
on), then samples from fixed data first states with ancestral DDPM steps between consecutive levels
of ``T, T-1, ..., 1`` followed by the ``--tail`` levels, and prints the model error (transitions
replayed through the true source simulator) of: the trained prior on its own schedule, the
fine-tuned copy on the same schedule (the control), and the fine-tuned copy with the tail.
"""

from __future__ import annotations

import argparse
import copy
import math
import time

import numpy as np
import torch
from prior_error_breakdown import loss_at_levels, segments_error

from cedge_agent.diagnostics.prior_quality import source_task
from cedge_agent.models.data import SegmentDataset
from cedge_agent.models.diffusion import TrajectoryPrior, first_state_mask
from odrl_envs import datasets
from odrl_envs.dynamics import TrueDynamics


def abar_of(levels: torch.Tensor, n_timesteps: int, s: float) -> torch.Tensor:
    """The cosine schedule's abar at (fractional) levels, as CosineSchedule computes it at integers
    (its clip of beta only touches level T, which is the same here)."""
    f = lambda k: torch.cos(((k / n_timesteps) + s) / (1 + s) * math.pi / 2) ** 2  # noqa: E731
    return f(levels.double()) / f(torch.zeros((), dtype=torch.float64))


@torch.no_grad()
def sample(prior: TrajectoryPrior, first: torch.Tensor, levels: list[float], seed: int) -> torch.Tensor:
    """Unguided ancestral DDPM from noise at levels[0] down the given levels, first state inpainted;
    returns the denoiser's estimate at the last level (normalized segments)."""
    b, h, c, od = first.shape[0], prior.horizon, prior.transition_dim, prior.obs_dim
    pc = prior.config
    known, ch = first_state_mask(b, h, od, c, None, first.device)
    clean = torch.zeros(b, h, c)
    clean[:, 0, :od] = first
    gen = torch.Generator().manual_seed(seed)
    x = torch.where(known, clean, torch.randn(b, h, c, generator=gen))
    ab = abar_of(torch.tensor(levels), pc.n_timesteps, pc.cosine_s)
    ab[0] = float(prior.schedule().abar[pc.n_timesteps])  # level T: the schedule's own (clipped) value
    for i, level in enumerate(levels):
        x0 = prior.denoise(x, torch.full((b,), float(level)), ch).float().clamp(-10, 10)
        x0 = torch.where(known, clean, x0)
        if i == len(levels) - 1:
            return x0
        a_k, a_n = float(ab[i]), float(ab[i + 1])
        alpha = a_k / a_n
        beta = 1 - alpha
        mean = (math.sqrt(a_n) * beta / (1 - a_k)) * x0 + (math.sqrt(alpha) * (1 - a_n) / (1 - a_k)) * x
        std = math.sqrt(beta * (1 - a_n) / (1 - a_k))
        x = torch.where(known, clean, mean + std * torch.randn(b, h, c, generator=gen))
    raise AssertionError("unreachable")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--prior", required=True)
    ap.add_argument("--task", required=True, help="a task of the prior's robot (its source data train and probe)")
    ap.add_argument("--source-transitions", type=int, default=200_000)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--every", type=int, default=250)
    ap.add_argument("--lr", type=float, default=3e-4)
    ap.add_argument("--min-level", type=float, default=0.02, help="fractional levels are log-uniform in [this, 1]")
    ap.add_argument("--tail", type=float, nargs="+", default=[0.5, 0.25, 0.1, 0.05])
    ap.add_argument("--segments", type=int, default=256)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    base = TrajectoryPrior.load(args.prior)
    pc = base.config
    src = datasets.load(args.task, kind="source", n_transitions=args.source_transitions)
    seg = SegmentDataset(src, base.horizon, base.normalizer)
    robot = args.task.split("-")[0]
    dyn = TrueDynamics(source_task(robot))
    first = seg.segments(seg.sample_segment_idx(args.segments, torch.Generator().manual_seed(0)))[:, 0, :base.obs_dim]
    integer = [float(k) for k in range(pc.n_timesteps, 0, -1)]
    tail = integer + sorted(args.tail, reverse=True)
    ab = abar_of(torch.tensor(sorted(args.tail, reverse=True)), pc.n_timesteps, pc.cosine_s)
    print(f"tail levels {sorted(args.tail, reverse=True)}: noise std {np.sqrt(1 - ab.numpy()).round(4).tolist()} "
          f"(level 1: {float(base.schedule().sqrt_one_minus_abar[1]):.4f})", flush=True)
    err = lambda p, lv: segments_error(p, sample(p, first, lv, seed=1), dyn)  # noqa: E731
    print(f"trained prior, its schedule: model error {err(base, integer):.4f}; with the tail (untrained levels) "
          f"{err(base, tail):.4f}", flush=True)
    prior = copy.deepcopy(base).train()
    opt = torch.optim.AdamW(prior.parameters(), lr=args.lr, weight_decay=pc.weight_decay, betas=pc.betas)
    gen = torch.Generator().manual_seed(3)
    lo = math.log(args.min_level)
    t0 = time.perf_counter()
    for step in range(1, args.steps + 1):
        x0, _, _ = seg.sample_segments(pc.batch_size, gen)
        b = x0.shape[0]
        frac = torch.exp(lo + (0 - lo) * torch.rand(b, generator=gen))
        k = torch.where(torch.rand(b, generator=gen) < 0.5, frac,
                        torch.randint(1, pc.n_timesteps + 1, (b,), generator=gen).float())
        ab_k = abar_of(k, pc.n_timesteps, pc.cosine_s).float()
        ab_k = torch.where(k >= pc.n_timesteps, base.schedule().abar[pc.n_timesteps], ab_k)
        loss = loss_at_levels(prior, x0, k, ab_k, gen)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if step % args.every == 0 or step == args.steps:
            prior.eval()
            print(f"  fine-tuned {step} steps ({time.perf_counter() - t0:.0f} s): its schedule "
                  f"{err(prior, integer):.4f}, with the tail {err(prior, tail):.4f}", flush=True)
            prior.train()


if __name__ == "__main__":
    main()
