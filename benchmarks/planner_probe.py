"""Which part of a planner carries its score: the prior's samples, the ranking, or the guidance?

    python benchmarks/planner_probe.py --task HalfCheetah-gravity-0.5 \
        --planner runs/HalfCheetah-gravity-0.5/cedge-planner_dyn-cpu-seed0/planner \
        --settings prior none@0/1 "all@0.03/0.05:form=x0,norm=1"

Each saved planner is evaluated under each setting: "prior" is the prior alone (one candidate,
no ranking), any other setting is a guidance setting in benchmarks/guidance_sweep.py's syntax
(TERMS@SCALE/CLIP[:KEY=VALUE,...]) whose candidates are ranked by the return energy E2, as the
planner does ("none@0/1": unguided, ranked). Full deterministic episodes, seeds
0..episodes-1; prints the normalized score of every episode and the mean. Sampling settings are
the same for every planner (--candidates, --replan-every, --dtype), so differences come from the
saved networks and the settings.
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
from guidance_sweep import parse_setting
from odrl_envs.evaluation import rollout_returns
from odrl_envs.scores import normalized_score


def episode_score(planner: CEDGEPlanner, task: str, seed: int) -> float:
    planner.set_seed(seed)
    return float(normalized_score(task, rollout_returns(planner, task, episodes=1, seed=seed)[0]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", required=True)
    parser.add_argument("--planner", nargs="+", required=True, help="saved planner directories")
    parser.add_argument("--episodes", type=int, default=2)
    parser.add_argument("--candidates", type=int, default=16)
    parser.add_argument("--replan-every", type=int, default=2)
    parser.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"])
    parser.add_argument("--settings", nargs="+", default=["prior", "none@0/1"],
                        help='"prior" or guidance settings TERMS@SCALE/CLIP[:KEY=VALUE,...]')
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)  # saved weights hold denormal floats: measured as train.py and evaluate.py run
    env = gymnasium.make(args.task)
    for path in args.planner:
        base = CEDGEPlanner.load(path, observation_space=env.observation_space)
        for text in args.settings:
            ranked = text != "prior"
            # the saved pull applies only where a setting asks for it (pull=...): "prior" and "none@..." are unguided
            fields = dict(dtype=args.dtype, n_candidates=args.candidates, compile=False, dynamics_pull=0.0, dynamics_rollout=0.0)
            guidance = (parse_setting(text, dataclasses.replace(base.guidance, **fields)) if ranked
                        else dataclasses.replace(base.guidance, **fields))
            planner = CEDGEPlanner(base.prior, base.energies if ranked else None, guidance, base.action_space,
                                   seed=0, replan_every=args.replan_every)
            started = time.perf_counter()
            scores = [episode_score(planner, args.task, seed) for seed in range(args.episodes)]
            print(
                f"{path}: {text}: scores {[round(s, 1) for s in scores]}, mean {np.mean(scores):.1f} "
                f"({time.perf_counter() - started:.0f} s)",
                flush=True,
            )


if __name__ == "__main__":
    main()
