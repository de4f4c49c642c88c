"""Which part of a planner carries its score: the prior's samples, the ranking, or the guidance?

    python benchmarks/planner_probe.py --task HalfCheetah-gravity-0.5 \
        --planner runs/HalfCheetah-gravity-0.5/cedge-planner_dyn-cpu-seed0/planner \
        --settings prior none@0/1 "all@0.03/0.05:form=x0,norm=1"

Each saved planner is evaluated under each setting: "prior" is the prior alone (one candidate,
no ranking), any other setting is a guidance setting in benchmarks/guidance_sweep.py's syntax
(TERMS@SCALE/CLIP[:KEY=VALUE,...]) whose candidates are ranked by the return energy E2, as the
planner does ("none@0/1": unguided, ranked). Deterministic episodes, seeds 0..episodes-1, full
or cut at --max-episode-steps; prints the normalized score and length of every episode and the
mean. Sampling settings are the same for every planner (--candidates, --replan-every, --dtype), so
differences come from the saved networks and the settings.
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


def episode_score(planner: CEDGEPlanner, task: str, seed: int, max_steps: int | None = None) -> tuple[float, int]:
    """One episode's normalized score and length (episodes cut at max_steps where given)."""
    planner.set_seed(seed)
    lengths: list[int] = []
    make = (lambda: gymnasium.make(task, max_episode_steps=max_steps)) if max_steps else task
    ret = rollout_returns(planner, make, episodes=1, seed=seed, lengths=lengths)[0]
    return float(normalized_score(task, ret)), lengths[0]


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
    parser.add_argument("--max-episode-steps", type=int, default=None,
                        help="cut every episode at N steps (a quick look; such scores count only N steps' reward)")
    args = parser.parse_args()
    if args.max_episode_steps is not None and args.max_episode_steps < 1:
        parser.error(f"--max-episode-steps must be >= 1, got {args.max_episode_steps}")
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
            episodes = [episode_score(planner, args.task, seed, args.max_episode_steps) for seed in range(args.episodes)]
            scores = [score for score, _ in episodes]
            cut = f", cut at {args.max_episode_steps} steps" if args.max_episode_steps else ""
            print(
                f"{path}: {text}: scores (steps) {', '.join(f'{s:.1f} ({n})' for s, n in episodes)}, "
                f"mean {np.mean(scores):.1f}{cut} ({time.perf_counter() - started:.0f} s)",
                flush=True,
            )


if __name__ == "__main__":
    main()
