"""What denormal floats in trained weights cost on this CPU, and what flushing them to zero gives back.

    python benchmarks/bench_denormals.py --prior runs/priors/HalfCheetah-source-KEY/prior \
        --energies runs/priors/energies/HalfCheetah-gravity-0.5-KEY/energies

Weight decay drives unused weights toward zero, where float32 turns denormal (|w| < 1.2e-38) and
x86 matmuls on them take a slow microcode path. For saved (trained) networks it prints the share of
denormal weights, then, with `torch.set_flush_denormal` off and on: milliseconds per training
step of the energies (all their losses, backward and Adam, at the given batch) and per guided
sampler call (64 candidates x 20 steps, every energy guiding, one env). Random-weight benchmarks
(bench_sampler.py) cannot show this: fresh weights hold no denormals. Timings depend on the load.
"""

from __future__ import annotations

import argparse
import time

import torch

from cedge_agent.config import GuidanceConfig
from cedge_agent.models.diffusion import TrajectoryPrior
from cedge_agent.models.energies import EnergySet, return_loss
from cedge_agent.sampling.sampler import GuidedSampler

TINY = torch.finfo(torch.float32).tiny


def denormal_share(module: torch.nn.Module) -> tuple[int, int]:
    n_bad = n_all = 0
    for p in module.parameters():
        n_bad += int(((p.abs() < TINY) & (p != 0)).sum())
        n_all += p.numel()
    return n_bad, n_all


def time_ms(fn, reps: int) -> float:
    fn()  # warm-up
    t = time.perf_counter()
    for _ in range(reps):
        fn()
    return (time.perf_counter() - t) / reps * 1000


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--prior", required=True)
    ap.add_argument("--energies", required=True)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--batch", type=int, default=64, help="per domain, as energy.batch_size")
    ap.add_argument("--reps", type=int, default=10)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(False)
    prior = TrajectoryPrior.load(args.prior)
    es = EnergySet.load(args.energies, prior)
    for name, m in (("prior", prior), ("energies", es)):
        bad, n = denormal_share(m)
        print(f"{name:9s} denormal weights: {bad:,} of {n:,} ({100 * bad / n:.1f}%)")
    es.train()
    es._sched = prior.schedule()
    opt = torch.optim.Adam(es.parameters(), lr=0.0)  # lr 0: the step's cost without changing the weights
    gen = torch.Generator().manual_seed(0)
    od, H, C = prior.obs_dim, prior.horizon, prior.transition_dim
    x0 = torch.randn(2 * args.batch, H, C, generator=gen)
    y = torch.randn(2 * args.batch, generator=gen)

    def train_step() -> None:
        s, a, s2 = x0[:, 0, :od], x0[:, 0, od:], x0[:, 1, :od]
        half = args.batch
        loss = es.domain.loss((s[:half], a[:half], s2[:half]), (s[half:], a[half:], s2[half:]))
        loss = loss + return_loss(es, prior, x0, y, gen) - es.policy.policy.log_prob(s, a).mean()
        if es.dynamics is not None:
            loss = loss + es.dynamics.loss((s[:half], a[:half], s2[:half]), (s[half:], a[half:], s2[half:]))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    g = GuidanceConfig(guidance_scale=0.1, guidance_clip=0.1, dynamics_pull=0.6 if es.dynamics is not None else 0.0)
    first = torch.randn(g.n_candidates, od, generator=gen)

    def sample_call() -> None:
        sampler.sample(first_obs=first, generator=torch.Generator().manual_seed(1))

    print(f"{'flush':6s} {'energy step ms':>15s} {'sampler call ms':>16s}")
    for flush in (False, True):
        torch.set_flush_denormal(flush)
        sampler = GuidedSampler.from_models(prior, es, g)
        step_ms = time_ms(train_step, args.reps)
        with torch.no_grad():
            call_ms = time_ms(sample_call, max(2, args.reps // 3))
        print(f"{str(flush):6s} {step_ms:15.1f} {call_ms:16.1f}", flush=True)


if __name__ == "__main__":
    main()
