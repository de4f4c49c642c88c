"""Which part of a planner carries its score: the prior's samples, the ranking, or the guidance?

    python tools/planner_probe.py --task HalfCheetah-gravity-0.5 \
        --planner runs/HalfCheetah-gravity-0.5/cedge-planner_dyn-cpu-seed0/planner \
        --settings prior none@0/1 "all@0.03/0.05:form=x0,norm=1"

Each saved planner is evaluated under each setting: "prior" is the prior alone (one candidate,
no ranking), any other setting is a guidance setting in tools/guidance_sweep.py's syntax
(TERMS@SCALE/CLIP[:KEY=VALUE,...]) whose candidates are ranked by the return energy E2, as the
planner does ("none@0/1": unguided, ranked). Deterministic episodes, seeds --first-seed onwards, full
or cut at --max-episode-steps; prints the normalized score and length of every episode and the
mean. Sampling settings are the same for every planner (--candidates, --replan-every, --dtype), so
differences come from the saved networks and the settings.

--rank changes how ranked settings choose among the candidates: "return" (the planner's rule, the
lowest return energy), "healthy" (first the candidates whose planned states stay longest inside
the robot's healthy ranges, the env's own termination rule, then the lowest return energy),
"critic" (the highest min(Q1, Q2)(s, a_0) of an IQL checkpoint, --critic PATH, e.g. one trained
on the target data: the planner's own ranking with `planner_rank=critic`). Each setting prints how
many of its choices differ from the return energy's.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import gymnasium
import numpy as np
import torch
from guidance_sweep import parse_setting

import odrl_envs  # noqa: F401  (registers the worlds)
from cedge_agent import CEDGEPlanner
from cedge_agent.learners.iql import IQL
from cedge_agent.models.data import unnormalize_trajectories
from odrl_envs.evaluation import rollout_returns
from odrl_envs.scores import normalized_score


class RankedPlanner(CEDGEPlanner):
    """A planner whose ranked settings choose by another rule than the return energy (--rank)."""

    def __init__(self, *args, rank: str = "return", healthy: dict | None = None, **kwargs):
        super().__init__(*args, **kwargs)  # rank "critic": the planner's own critic ranks (critic=...)
        self.rank, self.healthy = rank, healthy
        self.changed = self.decisions = 0

    def alive_steps(self, traj: torch.Tensor) -> torch.Tensor:
        """(B, C, H, D) normalized candidates -> (B, C) planned steps before the first unhealthy state."""
        obs, _ = unnormalize_trajectories(traj, self.prior.normalizer)
        obs, h = obs[:, :, 1:], self.healthy
        ok = torch.isfinite(obs).all(-1)
        if "z" in h:  # obs[0] is the torso height of Hopper, Walker2d and Ant
            ok &= (obs[..., 0] > h["z"][0]) & (obs[..., 0] < h["z"][1])
        if "angle" in h:  # obs[1] is the torso pitch of Hopper and Walker2d
            ok &= (obs[..., 1] > h["angle"][0]) & (obs[..., 1] < h["angle"][1])
        if "state" in h:  # Hopper: every entry but the height
            ok &= ((obs[..., 1:] > h["state"][0]) & (obs[..., 1:] < h["state"][1])).all(-1)
        return torch.cumprod(ok.int(), dim=-1).sum(-1)

    def candidate_scores(self, obs: torch.Tensor, traj: torch.Tensor) -> torch.Tensor:
        e_ret = self.return_energies(traj)
        if self.rank == "healthy":
            alive = self.alive_steps(traj)
            scores = e_ret.masked_fill(alive < alive.max(dim=1, keepdim=True).values, float("inf"))
        elif self.rank == "critic":  # the planner's own ranking by its critic
            scores = super().candidate_scores(obs, traj)
        else:
            scores = e_ret
        self.changed += int((scores.argmin(1) != e_ret.argmin(1)).sum())
        self.decisions += scores.shape[0]
        return scores


def healthy_ranges(env) -> dict:
    """The env's own termination ranges (gymnasium's Hopper, Walker2d, Ant); {} for HalfCheetah."""
    u = env.unwrapped
    names = {"z": "_healthy_z_range", "angle": "_healthy_angle_range", "state": "_healthy_state_range"}
    return {key: tuple(getattr(u, attr)) for key, attr in names.items() if hasattr(u, attr)}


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
    parser.add_argument("--first-seed", type=int, default=0, help="episodes use seeds first-seed .. first-seed + episodes - 1")
    parser.add_argument("--candidates", type=int, default=16)
    parser.add_argument("--replan-every", type=int, default=2)
    parser.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"])
    parser.add_argument("--settings", nargs="+", default=["prior", "none@0/1"],
                        help='"prior" or guidance settings TERMS@SCALE/CLIP[:KEY=VALUE,...]')
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--max-episode-steps", type=int, default=None,
                        help="cut every episode at N steps (a quick look; such scores count only N steps' reward)")
    parser.add_argument("--rank", default="return", choices=["return", "healthy", "critic"],
                        help="how ranked settings choose among the candidates (see above)")
    parser.add_argument("--critic", default=None, help="an IQL checkpoint (iql_final.pt) for --rank critic")
    args = parser.parse_args()
    if (args.rank == "critic") != (args.critic is not None):
        parser.error("--rank critic needs --critic PATH (an IQL checkpoint), and --critic needs --rank critic")
    if args.max_episode_steps is not None and args.max_episode_steps < 1:
        parser.error(f"--max-episode-steps must be >= 1, got {args.max_episode_steps}")
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)  # saved weights hold denormal floats: measured as train.py and evaluate.py run
    env = gymnasium.make(args.task)
    healthy = healthy_ranges(env)
    if args.rank == "healthy" and not healthy:
        parser.error(f"--rank healthy: {args.task} has no termination ranges to rank by")
    critic = IQL.load(args.critic) if args.critic else None
    for path in args.planner:
        base = CEDGEPlanner.load(path, observation_space=env.observation_space)
        for text in args.settings:
            ranked = text != "prior"
            # the saved pull applies only where a setting asks for it (pull=...): "prior" and "none@..." are unguided
            fields = dict(dtype=args.dtype, n_candidates=args.candidates, compile=False, dynamics_pull=0.0, dynamics_rollout=0.0)
            guidance = (parse_setting(text, dataclasses.replace(base.guidance, **fields)) if ranked
                        else dataclasses.replace(base.guidance, **fields))
            planner = RankedPlanner(base.prior, base.energies if ranked else None, guidance, base.action_space,
                                    seed=0, replan_every=args.replan_every, rank=args.rank, healthy=healthy,
                                    critic=critic if ranked else None)
            started = time.perf_counter()
            episodes = [episode_score(planner, args.task, seed, args.max_episode_steps)
                        for seed in range(args.first_seed, args.first_seed + args.episodes)]
            scores = [score for score, _ in episodes]
            cut = f", cut at {args.max_episode_steps} steps" if args.max_episode_steps else ""
            print(
                f"{path}: {text}: scores (steps) {', '.join(f'{s:.1f} ({n})' for s, n in episodes)}, "
                f"mean {np.mean(scores):.1f}{cut} ({time.perf_counter() - started:.0f} s)"
                + (f"; rank {args.rank}: {planner.changed} of {planner.decisions} choices differ from the return energy's"
                   if ranked and args.rank != "return" else ""),
                flush=True,
            )


if __name__ == "__main__":
    main()
