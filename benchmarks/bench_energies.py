"""Training speed of one target's energies (domain classifiers, return energy, policy, dynamics
model) at a preset, and where a training step's time goes.

    python benchmarks/bench_energies.py                       # HalfCheetah, cpu preset, 1 thread
    python benchmarks/bench_energies.py --robot Walker2d --steps 100 --threads 2

Data are random D4RL-layout transitions (speed does not depend on their values) and the prior has
fresh weights. Prints end-to-end steps/s of ``train_energies`` (which includes batch sampling,
logging and checkpoints) and a per-part breakdown: each energy's forward + backward at the
preset's batch sizes, and the optimizer step with Adam's per-tensor loop, foreach and fused
implementations. Background jobs on the same cores lower every figure.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np
import torch

from cedge_agent.config import make_config
from cedge_agent.data import GaussianNormalizer
from cedge_agent.diffusion import TrajectoryPrior
from cedge_agent.energies import EnergySet, train_energies

DIMS = {"HalfCheetah": (17, 6), "Walker2d": (17, 6), "Hopper": (11, 3)}


def random_dataset(n: int, obs_dim: int, act_dim: int, seed: int, episode: int = 1000) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n + 1, obs_dim)).astype(np.float32)
    timeouts = np.zeros(n, bool)
    timeouts[episode - 1 :: episode] = True
    return {"observations": obs[:-1], "next_observations": obs[1:],
            "actions": rng.uniform(-0.9, 0.9, (n, act_dim)).astype(np.float32),
            "rewards": rng.normal(size=n).astype(np.float32), "terminals": np.zeros(n, bool), "timeouts": timeouts}


def ms(fn, reps: int = 20) -> float:
    for _ in range(3):
        fn()
    t = time.perf_counter()
    for _ in range(reps):
        fn()
    return (time.perf_counter() - t) / reps * 1e3


def breakdown(es: EnergySet, prior: TrajectoryPrior, batch: int, dyn_batch: int, dtype: str) -> dict[str, float]:
    od, ad, H = prior.obs_dim, prior.act_dim, prior.horizon
    x, k = torch.randn(2 * batch, H, od + ad), torch.randint(0, 21, (2 * batch,)).float()
    xr, kr = torch.randn(batch, H, od + ad), torch.randint(0, 21, (batch,)).float()
    s, a = torch.randn(batch, od), torch.rand(batch, ad) * 1.8 - 0.9
    S, A = torch.randn(dyn_batch, od), torch.rand(dyn_batch, ad) * 1.8 - 0.9

    def domain():
        z1, z2 = es.domain.logits(x[:, :-1, :od], x[:, :-1, od:], x[:, 1:, :od], k.reshape(-1, 1, 1))
        (z1.mean() + z2.mean()).backward()

    def ret():
        es.ret.net(xr, kr).mean().backward()

    def policy():
        (-es.policy.policy.log_prob(s, a).mean()).backward()

    out = {"domain": ms(domain), "return": ms(ret), "policy": ms(policy)}
    if es.dynamics is not None:
        def dyn():
            with torch.autocast("cpu", torch.bfloat16, enabled=dtype == "bfloat16"):
                loss = es.dynamics.loss((S, A, S), None)
            loss.backward()
        out["dynamics"] = ms(dyn)
    for name, kw in (("adam loop", {"foreach": False}), ("adam foreach", {"foreach": True}), ("adam fused", {"fused": True})):
        opt = torch.optim.Adam(es.parameters(), lr=1e-4, weight_decay=1e-5, **kw)
        for p in es.parameters():
            p.grad = torch.randn_like(p) * 1e-3
        out[name] = ms(opt.step)
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--robot", default="HalfCheetah", choices=sorted(DIMS))
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--steps", type=int, default=300, help="train_energies steps timed end to end")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    od, ad = DIMS[args.robot]
    cfg = make_config(args.preset, args.robot)
    ec = cfg.energy
    torch.manual_seed(0)
    prior = TrajectoryPrior(cfg.prior, od, ad, GaussianNormalizer(torch.zeros(od), torch.ones(od)))
    print(f"{args.robot} preset={args.preset} threads={args.threads} load average {os.getloadavg()[0]:.2f}; "
          f"batch {ec.batch_size}, dynamics batch {ec.dynamics_batch_size if ec.dynamics else '-'}, "
          f"preset steps {ec.steps}")
    src, trg = random_dataset(20_000, od, ad, 0), random_dataset(5_000, od, ad, 1)
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        es = train_energies(src, trg, prior, cfg, tmp, steps=args.steps, progress=False)
        wall = time.perf_counter() - t
    rate = args.steps / wall
    print(f"train_energies: {rate:.1f} steps/s ({1e3 / rate:.1f} ms per step, setup included); "
          f"the preset's {ec.steps} steps: {ec.steps / rate:.0f} s")
    es.train()
    parts = breakdown(es, prior, ec.batch_size, ec.dynamics_batch_size, ec.dynamics_dtype)
    print("per step, ms: " + ", ".join(f"{k} {v:.1f}" for k, v in parts.items()))


if __name__ == "__main__":
    main()
