"""Which part of a planner carries its score: the prior's samples, or the return energy's ranking?

    python benchmarks/planner_probe.py --task HalfCheetah-gravity-0.5 \
        --planner runs/HalfCheetah-gravity-0.5/cedge-planner-cpu-seed0/planner \
                  runs/HalfCheetah-gravity-0.5/cedge-planner-quickstart-seed0/planner

Each saved planner is evaluated under each setting of --guidance (the energy terms whose gradients
steer the sampling: none, domain, return, policy, all; default none). "none" lets only the prior
generate and is scored two ways: candidates ranked by the return energy E2 (as the planner does)
and no ranking (the first candidate, a plain prior sample); guided settings rank by E2. Full deterministic episodes, seeds 0..episodes-1; prints the
normalized score of every episode and the mean. Sampling settings are the same for every planner
(--candidates, --replan-every, --dtype), so differences come from the saved networks.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import gymnasium
import numpy as np
import torch

import odrl_envs  # noqa: F401  (registers the worlds)
from cedge_agent import CEDGEPlanner
from cedge_agent.config import GuidanceConfig
from odrl_envs.evaluation import deterministic_returns
from odrl_envs.scores import normalized_score


def episode_score(planner: CEDGEPlanner, task: str, seed: int) -> float:
    planner.set_seed(seed)
    return float(normalized_score(task, deterministic_returns(planner, task, episodes=1, seed=seed)[0]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", required=True)
    parser.add_argument("--planner", nargs="+", required=True, help="saved planner directories")
    parser.add_argument("--episodes", type=int, default=2)
    parser.add_argument("--candidates", type=int, default=16)
    parser.add_argument("--replan-every", type=int, default=2)
    parser.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"])
    parser.add_argument("--guidance", nargs="+", default=["none"], choices=["none", "domain", "return", "policy", "all"])
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    env = gymnasium.make(args.task)
    for path in args.planner:
        base = CEDGEPlanner.load(path, observation_space=env.observation_space)
        settings = [(t, ranked) for t in args.guidance for ranked in ((True, False) if t == "none" else (True,))]
        for terms, ranked in settings:
            ablation = GuidanceConfig.ablation(terms)
            guidance = dataclasses.replace(
                base.guidance, dtype=args.dtype, n_candidates=args.candidates, compile=False,
                use_domain=ablation.use_domain, use_return=ablation.use_return, use_policy=ablation.use_policy,
            )
            planner = CEDGEPlanner(base.prior, base.energies if ranked else None, guidance, base.action_space,
                                   seed=0, replan_every=args.replan_every)
            started = time.perf_counter()
            scores = [episode_score(planner, args.task, seed) for seed in range(args.episodes)]
            print(
                f"{path}: guidance {terms}, ranking {'E2' if ranked else 'none'}: "
                f"scores {[round(s, 1) for s in scores]}, mean {np.mean(scores):.1f} "
                f"({time.perf_counter() - started:.0f} s)",
                flush=True,
            )


if __name__ == "__main__":
    main()
