"""How accurate an energy set's dynamics model is where guidance uses it: on the prior's own samples.

    python tools/dynamics_probe.py --prior runs/priors/HalfCheetah-source-KEY/prior \
        --energies runs/priors/energies/HalfCheetah-gravity-0.5-KEY/energies --task HalfCheetah-gravity-0.5

It draws --segments unconditioned segments from the prior (as CEDGE-Policy's generator does, no
guidance), cuts them into transitions (s, a, s') and scores next states against the TRUE TARGET
simulator (RMSE over observation dims, raw units, as the synthetic-data report does):
- "prior's s'": the prior's own next states (the unguided samples' error);
- "model, float32" / "model, bfloat16": f(s, a) of the energies' dynamics model (the head E4 and the
  pull read), computed as the sampler computes it;
- "model + target correction, ...": the model's output plus a correction fitted on the target
  dataset's transitions by least squares (a constant; a ridge-linear map of (s, a), its strength
  chosen on a held-out fifth) -- does the 5,000-transition target data teach f anything that carries
  over to the states the prior generates?
- "source data replayed": the task's source transitions, their s' against the target simulator (the
  dynamics gap; a model below it predicts the target world better than the source world does).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from cedge_agent.config import GuidanceConfig
from cedge_agent.diagnostics.prior_quality import replayed_gap
from cedge_agent.models.diffusion import TrajectoryPrior
from cedge_agent.models.energies import EnergySet
from cedge_agent.sampling.sampler import GuidedSampler
from cedge_agent.sampling.synthetic import dynamics_error, segments_to_transitions


def ridge_correction(features: torch.Tensor, residuals: torch.Tensor, seed: int = 0) -> torch.Tensor:
    """W of residuals ~ [features, 1] @ W, the ridge strength chosen on a held-out fifth."""
    n = len(features)
    perm = torch.randperm(n, generator=torch.Generator().manual_seed(seed))
    x = torch.cat([features, torch.ones(n, 1)], -1).double()
    y = residuals.double()
    tr, va = perm[: n * 4 // 5], perm[n * 4 // 5:]
    best = None
    for lam in (1e-3, 1e-2, 1e-1, 1.0, 10.0, 100.0, 1000.0):
        w = torch.linalg.solve(x[tr].T @ x[tr] + lam * torch.eye(x.shape[1], dtype=x.dtype), x[tr].T @ y[tr])
        err = (x[va] @ w - y[va]).pow(2).mean().item()
        if best is None or err < best[0]:
            best = (err, lam)
    lam = best[1]
    return torch.linalg.solve(x.T @ x + lam * torch.eye(x.shape[1], dtype=x.dtype), x.T @ y).float()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--prior", required=True, help="a saved prior directory (TrajectoryPrior.save)")
    ap.add_argument("--energies", required=True, help="a saved energy directory trained with energy.dynamics")
    ap.add_argument("--task", required=True, help="the target task whose true dynamics score the predictions")
    ap.add_argument("--segments", type=int, default=512)
    ap.add_argument("--source", type=int, default=20_000, help="source transitions for the dynamics gap")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)

    from odrl_envs import datasets

    prior = TrajectoryPrior.load(args.prior)
    energies = EnergySet.load(args.energies, prior)
    f = energies.dynamics
    if f is None:
        raise SystemExit(f"{args.energies}: these energies have no dynamics model; train them with "
                         "--set cedge.energy.dynamics=true")
    norm, od = prior.normalizer, prior.obs_dim
    t = time.perf_counter()
    sampler = GuidedSampler.from_models(prior, None, GuidanceConfig())
    x = sampler.sample(args.segments, generator=torch.Generator().manual_seed(args.seed)).trajectories
    obs = norm.unnormalize(x[..., :od]).numpy()
    act = x[..., od:].clamp(-1, 1).numpy()
    tr = segments_to_transitions(obs, act)
    s_n = norm.normalize(torch.as_tensor(tr["observations"], dtype=torch.float32))
    a = torch.as_tensor(tr["actions"], dtype=torch.float32)
    print(f"task={args.task} segments={args.segments} transitions={len(a)} model head={f.head:g} "
          f"(sampled in {time.perf_counter() - t:.0f} s)")

    def score(name: str, next_obs: np.ndarray) -> None:
        err = dynamics_error(args.task, {**tr, "next_observations": next_obs}, max_transitions=len(a), seed=args.seed)
        print(f"{name:52s} {err['mean_rmse']:8.4f}  (n={err['n']})", flush=True)

    score("prior's s' (unguided samples)", tr["next_observations"])
    with torch.no_grad():
        pred32 = f.predict(s_n, a)
        with torch.autocast("cpu", torch.bfloat16):
            pred16 = f.predict(s_n, a).float()
    score("model, float32", norm.unnormalize(pred32).numpy())
    score("model, bfloat16 (as the bf16 sampler runs it)", norm.unnormalize(pred16).numpy())

    trg = datasets.load(args.task, kind="target", progress=False)
    ts = norm.normalize(torch.as_tensor(np.asarray(trg["observations"], np.float32)))
    ta = torch.as_tensor(np.asarray(trg["actions"], np.float32))
    tn = norm.normalize(torch.as_tensor(np.asarray(trg["next_observations"], np.float32)))
    with torch.no_grad():
        resid = tn - f.predict(ts, ta)
    score("model + target correction, constant", norm.unnormalize(pred32 + resid.mean(0)).numpy())
    w = ridge_correction(torch.cat([ts, ta], -1), resid, args.seed)
    lin = torch.cat([s_n, a, torch.ones(len(a), 1)], -1) @ w
    score("model + target correction, ridge-linear in (s, a)", norm.unnormalize(pred32 + lin).numpy())
    src = datasets.load(args.task, kind="source", n_transitions=args.source, progress=False)
    print(f"{'source data replayed in the target (the gap)':52s} {replayed_gap(args.task, src, seed=args.seed):8.4f}")


if __name__ == "__main__":
    main()
