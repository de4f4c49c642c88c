"""How guidance settings change generated data: target-dynamics error, domain energy, predicted return.

    python benchmarks/guidance_sweep.py --prior runs/priors/HalfCheetah-source-KEY/prior \
        --energies runs/priors/energies/HalfCheetah-gravity-0.5-KEY/energies --task HalfCheetah-gravity-0.5

For each setting it draws --segments unconditioned segments (as CEDGE-Policy's generator does) and
prints: the mean per-transition RMSE of s' against the true target simulator (raw units, lower is
more target-like), the mean domain energy E1 at k = 0 (lower = classified more target-like), the
mean predicted segment return J = -E2, and the mean |a| (saturated actions signal a runaway drift).
The first row is the prior alone; the last is source data replayed in the target world when
--source is given. Settings: "TERMS@SCALE/CLIP", e.g. "all@1/1" (the default guidance),
"domain@0.1/none".
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np
import torch

from cedge_agent.config import GuidanceConfig
from cedge_agent.diffusion import TrajectoryPrior
from cedge_agent.energies import EnergySet
from cedge_agent.sampler import GuidedSampler
from cedge_agent.synthetic import dynamics_error, segments_to_transitions

DEFAULT_SETTINGS = ["none@0/1", "all@1/1", "all@0.3/1", "all@0.1/1", "all@0.03/1", "all@0.1/0.1",
                    "domain@1/1", "domain@0.1/1", "return@1/1", "policy@1/1"]


def parse_setting(text: str, base: GuidanceConfig) -> GuidanceConfig:
    """'TERMS@SCALE/CLIP' -> GuidanceConfig (TERMS: none/all/domain/return/policy; CLIP: a number or none)."""
    try:
        terms, rest = text.split("@")
        scale, clip = rest.split("/")
        ablation = GuidanceConfig.ablation(terms)
        return dataclasses.replace(base, use_domain=ablation.use_domain, use_return=ablation.use_return,
                                   use_policy=ablation.use_policy, guidance_scale=float(scale),
                                   guidance_clip=None if clip == "none" else float(clip))
    except ValueError as exc:
        raise SystemExit(f"setting {text!r}: expected TERMS@SCALE/CLIP such as all@0.1/1 ({exc})") from exc


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--prior", required=True, help="a saved prior directory (TrajectoryPrior.save)")
    ap.add_argument("--energies", required=True, help="a saved energy directory trained against that prior")
    ap.add_argument("--task", required=True, help="the target task whose true dynamics score the samples")
    ap.add_argument("--settings", nargs="+", default=DEFAULT_SETTINGS)
    ap.add_argument("--segments", type=int, default=2048)
    ap.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--policy-state-grad", action="store_true",
                    help="let the policy energy's gradient move the states too (GuidanceConfig.policy_state_grad)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    prior = TrajectoryPrior.load(args.prior)
    energies = EnergySet.load(args.energies, prior)
    norm, od = prior.normalizer, prior.obs_dim
    base = GuidanceConfig(dtype=args.dtype, policy_state_grad=args.policy_state_grad)
    print(f"task={args.task} prior H={prior.horizon} segments={args.segments} dtype={args.dtype} "
          f"policy_state_grad={args.policy_state_grad}")
    print(f"{'setting':16s} {'dyn_rmse':>9s} {'E1_domain':>10s} {'J_return':>9s} {'mean|a|':>8s} {'seconds':>8s}")
    for text in args.settings:
        g = parse_setting(text, base)
        sampler = GuidedSampler.from_models(prior, energies, g)
        t = time.perf_counter()
        x = sampler.sample(args.segments, generator=torch.Generator().manual_seed(args.seed)).trajectories
        dt = time.perf_counter() - t
        e = sampler.evaluate_energies(x, 0)
        obs = norm.unnormalize(x[..., :od]).numpy()
        act = x[..., od:].clamp(-1, 1).numpy()
        err = dynamics_error(args.task, segments_to_transitions(obs, act), seed=args.seed)
        print(f"{text:16s} {err['mean_rmse']:9.3f} {e['domain'].mean().item():10.3f} "
              f"{-e['return'].mean().item():9.3f} {np.abs(act).mean():8.3f} {dt:8.1f}", flush=True)


if __name__ == "__main__":
    main()
