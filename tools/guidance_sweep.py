"""How guidance settings change generated data: target-dynamics error, domain energy, predicted return.

    python tools/guidance_sweep.py --prior runs/priors/HalfCheetah-source-KEY/prior \
        --energies runs/priors/energies/HalfCheetah-gravity-0.5-KEY/energies --task HalfCheetah-gravity-0.5

For each setting it draws --segments unconditioned segments (as CEDGE-Policy's generator does) and
prints: the mean per-transition RMSE of s' against the true target simulator (raw units, lower is
more target-like), the mean domain energy E1 at k = 0 (lower = classified more target-like), the
mean predicted segment return J = -E2, and the mean |a| (saturated actions signal a runaway drift).
It also prints the dynamics error of the segments the synthetic-data filter keeps (lowest domain
energy, then lowest return energy; --keep-domain / --keep-return), with energies trained with a
dynamics model also of those kept by the dynamics energy E4 in stage 1 ("filt_E4"), and the RMSE
against the SOURCE simulator ("src_rmse": samples nearer the target world than the source world
have dyn_rmse < src_rmse). The last row is source data replayed in the target world when --source
N is given (the target's dynamics gap). ``--starts target`` inpaints each segment's first state
from the task's target data, as the planner (and CEDGE-Policy's data starts) sample, instead of
generating it; "E3_policy" is the behaviour-policy energy (lower = actions more like the target
data's policy). With ``--candidates C`` (target starts) the segments come in groups of C from one
first state and the planner's choice is scored as well: of each group the candidate with the
lowest return energy (as the planner picks), its first action's behaviour-policy negative
log-likelihood ("a0_nll"), its RMSE to the target data's own action in that state ("a0_err") and
its predicted return ("J_chosen").
Settings: "TERMS@SCALE/CLIP[:KEY=VALUE,...]" with TERMS none/all/domain/return/policy, CLIP a number
or none, and the keys form (score/mean/x0), norm (0/1: per-term gradient normalization), stop
(unguided last steps), skip (unguided noisiest steps), temp (temperature), pull (the dynamics
pull alpha), roll (the final in-order rollout beta), ld / lr / lp (the weights l1 / l2 / l3); e.g. "all@1/1" (the paper's form), "all@0.1/0.05:form=x0,norm=1,stop=2", "none@0/1:pull=0.15".
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np
import torch

from cedge_agent.config import GuidanceConfig
from cedge_agent.diagnostics.prior_quality import replayed_gap, source_task
from cedge_agent.experiments.presets import ablation
from cedge_agent.models.diffusion import TrajectoryPrior
from cedge_agent.models.energies import EnergySet
from cedge_agent.sampling.sampler import GuidedSampler
from cedge_agent.sampling.synthetic import dynamics_error, segments_to_transitions, two_stage_filter
from odrl_envs.tasks import robot_of

DEFAULT_SETTINGS = ["none@0/1", "all@1/1", "all@0.1/1", "all@0.1/0.1",
                    "all@0.3/1:form=mean", "all@0.1/0.05:form=x0,norm=1", "all@0.03/0.05:form=x0,norm=1",
                    "domain@0.03/0.05:form=x0,norm=1", "all@0.03/0.05:form=x0,norm=1,stop=2,skip=5"]
_KEYS = {"form": ("form", str), "norm": ("normalize_terms", lambda v: v in ("1", "true")),
         "stop": ("stop_grad_steps", int), "skip": ("skip_noisiest", int), "temp": ("temperature", float),
         "pull": ("dynamics_pull", float), "roll": ("dynamics_rollout", float),
         "ld": ("lambda_domain", float), "lr": ("lambda_return", float), "lp": ("lambda_policy", float)}


def parse_setting(text: str, base: GuidanceConfig) -> GuidanceConfig:
    """'TERMS@SCALE/CLIP[:KEY=VALUE,...]' -> GuidanceConfig (see the module docstring)."""
    try:
        head, _, extra = text.partition(":")
        terms, rest = head.split("@")
        scale, clip = rest.split("/")
        flags = ablation(terms)
        fields = {}
        for item in filter(None, extra.split(",")):
            key, value = item.split("=")
            if key not in _KEYS:
                raise ValueError(f"unknown key {key!r}; keys: {', '.join(_KEYS)}")
            name, parse = _KEYS[key]
            fields[name] = parse(value)
        return dataclasses.replace(base, use_domain=flags.use_domain, use_return=flags.use_return,
                                   use_policy=flags.use_policy, guidance_scale=float(scale),
                                   guidance_clip=None if clip == "none" else float(clip), **fields)
    except ValueError as exc:
        raise SystemExit(f"setting {text!r}: expected TERMS@SCALE/CLIP[:KEY=VALUE,...] such as "
                         f"all@0.1/0.05:form=x0,norm=1 ({exc})") from exc


def planner_choice(x: torch.Tensor, e_ret: torch.Tensor, energies: EnergySet, data_a0: torch.Tensor, c: int) -> str:
    """Columns of the planner's pick in each group of c candidates (lowest return energy)."""
    groups = x.view(-1, c, *x.shape[1:])
    best = e_ret.view(-1, c).argmin(dim=1)
    chosen = groups[torch.arange(len(best)), best]
    od = energies.obs_dim
    s0, a0 = chosen[:, 0, :od], chosen[:, 0, od:].clamp(-1, 1)
    with torch.no_grad():
        nll = -energies.policy.policy.log_prob(s0, a0).float().mean().item()
    err = (a0 - data_a0).pow(2).mean().sqrt().item()
    return f" {nll:7.2f} {err:7.3f} {-e_ret.view(-1, c).min(dim=1).values.mean().item():9.3f}"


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
    ap.add_argument("--temperature", type=float, default=GuidanceConfig().temperature,
                    help="reverse-sampling temperature of every setting without its own temp=")
    ap.add_argument("--keep-domain", type=float, default=0.1)
    ap.add_argument("--keep-return", type=float, default=0.5)
    ap.add_argument("--starts", default="noise", choices=["noise", "target"],
                    help="noise: unconditioned segments; target: first states inpainted from the target data")
    ap.add_argument("--candidates", type=int, default=1, metavar="C",
                    help="with --starts target: groups of C candidates per first state, scored as the planner picks")
    ap.add_argument("--source", type=int, default=0, metavar="N",
                    help="also score N transitions of the task's source data replayed in the target world")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)  # saved weights hold denormal floats: measured as train.py and evaluate.py run

    prior = TrajectoryPrior.load(args.prior)
    energies = EnergySet.load(args.energies, prior)
    norm, od = prior.normalizer, prior.obs_dim
    base = GuidanceConfig(dtype=args.dtype, policy_state_grad=args.policy_state_grad, temperature=args.temperature)
    first = None
    if args.starts == "target":
        from odrl_envs import datasets

        target = datasets.load(args.task, kind="target")
        states = target["observations"]
        rows = np.random.default_rng(args.seed).integers(0, len(states), args.segments // args.candidates)
        data_a0 = torch.as_tensor(target["actions"][rows], dtype=torch.float32)
        first = norm.normalize(torch.as_tensor(states[rows], dtype=torch.float32))
        first = first.repeat_interleave(args.candidates, dim=0)
    elif args.candidates > 1:
        raise SystemExit("--candidates C needs --starts target (the planner's candidates share a first state)")
    print(f"task={args.task} prior H={prior.horizon} segments={args.segments} dtype={args.dtype} "
          f"temperature={args.temperature} policy_state_grad={args.policy_state_grad} starts={args.starts}")
    has_e4 = energies.dynamics is not None
    print(f"{'setting':44s} {'dyn_rmse':>9s} {'filtered':>9s} {'filt_E4':>8s} {'src_rmse':>9s} {'E1_domain':>10s} "
          f"{'J_return':>9s} {'E3_policy':>10s} {'E4_dyn':>9s} {'mean|a|':>8s} {'seconds':>8s}"
          + (f" {'a0_nll':>7s} {'a0_err':>7s} {'J_chosen':>9s}" if args.candidates > 1 else ""))
    source_world = source_task(robot_of(args.task))
    for text in args.settings:
        g = parse_setting(text, base)
        sampler = GuidedSampler.from_models(prior, energies, g)
        t = time.perf_counter()
        n = None if first is not None else args.segments
        x = sampler.sample(n, first_obs=first, generator=torch.Generator().manual_seed(args.seed)).trajectories
        dt = time.perf_counter() - t
        e = sampler.evaluate_energies(x, 0)
        obs = norm.unnormalize(x[..., :od]).numpy()
        act = x[..., od:].clamp(-1, 1).numpy()
        err = dynamics_error(args.task, segments_to_transitions(obs, act), seed=args.seed)
        kept = two_stage_filter(e["domain"].numpy(), e["return"].numpy(), args.keep_domain, args.keep_return)
        err_f = dynamics_error(args.task, segments_to_transitions(obs[kept], act[kept]), seed=args.seed)
        err_s = dynamics_error(source_world, segments_to_transitions(obs, act), seed=args.seed)
        e4, f4 = float("nan"), float("nan")
        if has_e4:
            e4 = e["dynamics"].mean().item()
            kept4 = two_stage_filter(e["dynamics"].numpy(), e["return"].numpy(), args.keep_domain, args.keep_return)
            f4 = dynamics_error(args.task, segments_to_transitions(obs[kept4], act[kept4]), seed=args.seed)["mean_rmse"]
        print(f"{text:44s} {err['mean_rmse']:9.3f} {err_f['mean_rmse']:9.3f} {f4:8.3f} {err_s['mean_rmse']:9.3f} "
              f"{e['domain'].mean().item():10.3f} {-e['return'].mean().item():9.3f} {e['policy'].mean().item():10.2f} {e4:9.1f} {np.abs(act).mean():8.3f} "
              f"{dt:8.1f}" + (planner_choice(x, e["return"], energies, data_a0, args.candidates) if args.candidates > 1 else ""),
              flush=True)
    if args.source:
        from odrl_envs import datasets

        src = datasets.load(args.task, kind="source", n_transitions=args.source)
        print(f"{'source data replayed in the target':44s} {replayed_gap(args.task, src, seed=args.seed):9.3f}")


if __name__ == "__main__":
    main()
