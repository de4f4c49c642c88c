"""Does the prior's physics error sit at its lowest noise levels? Fine-tune and see.

    python benchmarks/prior_low_noise_finetune.py --prior runs/priors/HalfCheetah-source-KEY/prior \
        --task HalfCheetah-gravity-0.5 --steps 400 --max-levels 20 3

For each value of ``--max-levels`` (20 = every level, the control: more of the same training), a
copy of the trained prior continues training for ``--steps`` steps with levels k ~ U{1..K} and the
prior's own loss (first-action weight, inpainting), then its model error (samples from fixed first
states replayed through the true source simulator, as the training log's) is printed every
``--every`` steps, with the one-shot physics error of data segments denoised at k = 1. If training
only the low levels lowers the model error well below what the same number of ordinary steps
does, the recipe spends too little of its budget where the sampler's last steps decide the physics.
"""

from __future__ import annotations

import argparse
import copy
import time

import torch
from prior_error_breakdown import loss_at_levels, segments_error

from cedge_agent.diagnostics.prior_quality import PriorProbe, source_task
from cedge_agent.models.data import SegmentDataset
from cedge_agent.models.diffusion import TrajectoryPrior, first_state_mask
from odrl_envs import datasets
from odrl_envs.dynamics import TrueDynamics


@torch.no_grad()
def denoised_k1_error(prior: TrajectoryPrior, x0: torch.Tensor, dyn: TrueDynamics) -> float:
    """Physics error of data segments noised to k = 1 and denoised once (the sampler's last step)."""
    b = x0.shape[0]
    sched = prior.schedule()
    known, ch = first_state_mask(b, prior.horizon, prior.obs_dim, prior.transition_dim, None, x0.device)
    k = torch.ones(b, dtype=torch.long)
    xk = torch.where(known, x0, sched.q_sample(x0, k, torch.randn(x0.shape, generator=torch.Generator().manual_seed(7))))
    return segments_error(prior, torch.where(known, x0, prior.denoise(xk, k.float(), ch).float()), dyn)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--prior", required=True)
    ap.add_argument("--task", required=True, help="a task of the prior's robot (its source data train and probe)")
    ap.add_argument("--source-transitions", type=int, default=200_000)
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--every", type=int, default=100)
    ap.add_argument("--batch", type=int, default=None, help="default: the prior's own batch size")
    ap.add_argument("--lr", type=float, default=1e-4)
    ap.add_argument("--max-levels", type=int, nargs="+", default=[20, 3])
    ap.add_argument("--segments", type=int, default=256, help="first states of the model-error probe")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    base = TrajectoryPrior.load(args.prior)
    pc = base.config
    src = datasets.load(args.task, kind="source", n_transitions=args.source_transitions)
    seg = SegmentDataset(src, base.horizon, base.normalizer)
    robot = args.task.split("-")[0]
    probe = PriorProbe.from_dataset(seg, source_task(robot), args.segments, seed=0)
    dyn = TrueDynamics(source_task(robot))
    x0_probe = probe.segments
    print(f"prior {args.prior}: T={pc.n_timesteps}, batch {args.batch or pc.batch_size}, lr {args.lr:g}, "
          f"{args.steps} steps per arm; model error {probe.model_error(base):.4f}, "
          f"data denoised at k=1 {denoised_k1_error(base, x0_probe, dyn):.4f}", flush=True)
    for kmax in args.max_levels:
        if not 1 <= kmax <= pc.n_timesteps:
            raise SystemExit(f"--max-levels {kmax}: must lie in 1..{pc.n_timesteps}")
        prior = copy.deepcopy(base).train()
        opt = torch.optim.AdamW(prior.parameters(), lr=args.lr, weight_decay=pc.weight_decay, betas=pc.betas)
        gen = torch.Generator().manual_seed(kmax)
        sched = prior.schedule()
        autocast = torch.autocast("cpu", dtype=torch.bfloat16, enabled=pc.dtype == "bfloat16")
        t0 = time.perf_counter()
        for step in range(1, args.steps + 1):
            x0, _, _ = seg.sample_segments(args.batch or pc.batch_size, gen)
            k = torch.randint(1, kmax + 1, (x0.shape[0],), generator=gen)
            with autocast:
                loss = loss_at_levels(prior, x0, k, sched.abar[k], gen)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if step % args.every == 0 or step == args.steps:
                prior.eval()
                print(f"  levels 1..{kmax}, step {step}: loss {loss.item():.4f}, model error "
                      f"{probe.model_error(prior):.4f}, data denoised at k=1 {denoised_k1_error(prior, x0_probe, dyn):.4f} "
                      f"({time.perf_counter() - t0:.0f} s)", flush=True)
                prior.train()


if __name__ == "__main__":
    main()
