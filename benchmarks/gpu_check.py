"""One prepared check of a device: every method's smoke pipeline on it, then its speed.

    python benchmarks/gpu_check.py                      # --device cuda, at most about 8 minutes on an H100
    python benchmarks/gpu_check.py --device cpu --quick # the same on the CPU, smaller, within 5 minutes

It runs, in order, and prints one table at the end:
1. every method's pipeline at the ``smoke`` preset with ``--device DEVICE`` (train.py, evaluation
   included), on HalfCheetah-gravity-0.5: pass or the error's last line, and wall seconds;
2. the ``paper`` preset's prior training for each robot (its batch, width and step; random
   segments of the robot's horizon), in steps per second;
3. the guided planner (64 candidates x 20 reverse steps, all three energies) deciding for 10 envs
   at once, in env-decisions per second;
4. IQL updates per second (the paper's networks, batches of 256).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import subprocess
import sys
import tempfile
import time

import numpy as np
import torch

from cedge_agent.experiments.configs import METHODS
from cedge_agent.experiments.presets import make_config
from cedge_agent.learners.iql import IQL, IQLConfig
from cedge_agent.learners.offline_rl import MixedSampler
from cedge_agent.models.data import GaussianNormalizer
from cedge_agent.models.diffusion import TrajectoryPrior, ema_update, prior_loss
from cedge_agent.models.energies import EnergySet
from cedge_agent.runtime.devices import canonical_device
from cedge_agent.sampling.planner import CEDGEPlanner
from odrl_envs.envs import ROBOTS

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TASK = "HalfCheetah-gravity-0.5"
DIMS = {"HalfCheetah": (17, 6), "Hopper": (11, 3), "Walker2d": (17, 6), "Ant": (27, 8)}


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def smoke_pipelines(device: str, root: str, timeout: float) -> list[tuple[str, str, float]]:
    """(method, "ok" or the error's last line, wall seconds) of each method's smoke run."""
    out = []
    for method in METHODS:
        t0 = time.perf_counter()
        cmd = [sys.executable, os.path.join(REPO, "train.py"), "--task", TASK, "--method", method, "--preset", "smoke",
               "--device", device, "--runs-root", os.path.join(root, "runs"), "--prior-cache", os.path.join(root, "priors")]
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=REPO)
            lines = (proc.stderr.strip() or proc.stdout.strip()).splitlines()
            status = "ok" if proc.returncode == 0 else (lines[-1] if lines else f"exit code {proc.returncode}")[:100]
        except subprocess.TimeoutExpired:
            status = f"timed out after {timeout:.0f} s"
        out.append((method, status, time.perf_counter() - t0))
    return out


def prior_steps_per_s(robot: str, device: torch.device, steps: int) -> float:
    """Training steps per second of the paper preset's prior (loss, AdamW, EMA) on random segments."""
    od, ad = DIMS[robot]
    pc = make_config("paper", robot).prior
    torch.manual_seed(0)
    prior = TrajectoryPrior(pc, od, ad, GaussianNormalizer(torch.zeros(od), torch.ones(od))).to(device)
    ema = TrajectoryPrior(pc, od, ad, prior.normalizer).to(device)
    ema.load_state_dict(prior.state_dict())
    opt = torch.optim.AdamW(prior.parameters(), lr=pc.lr, weight_decay=pc.weight_decay, betas=pc.betas)
    x = torch.randn(pc.batch_size, pc.horizon, od + ad, device=device)
    gen = torch.Generator(device=device).manual_seed(0)

    def step(n: int) -> None:
        loss = prior_loss(prior, x, gen)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        ema_update(ema, prior, pc.ema_decay, n)

    for n in range(3):  # warm-up: allocator, kernels
        step(n)
    sync(device)
    t0 = time.perf_counter()
    for n in range(steps):
        step(n)
    sync(device)
    return steps / (time.perf_counter() - t0)


def planner_env_decisions_per_s(device: torch.device, decisions: int, n_envs: int = 10) -> float:
    """A guided HalfCheetah planner of random weights (paper preset: 64 candidates, 20 steps)."""
    cfg = make_config("paper", "HalfCheetah")
    od, ad = DIMS["HalfCheetah"]
    torch.manual_seed(0)
    prior = TrajectoryPrior(cfg.prior, od, ad, GaussianNormalizer(torch.zeros(od), torch.ones(od))).to(device)
    guidance = dataclasses.replace(cfg.guidance, compile=False)  # eager: a compilation would dominate a short check
    planner = CEDGEPlanner(prior, EnergySet(cfg.energy, prior).to(device), guidance, seed=0)
    obs = np.random.default_rng(0).normal(size=(n_envs, od)).astype(np.float32)
    planner.predict(obs)  # warm-up
    sync(device)
    t0 = time.perf_counter()
    for _ in range(decisions):
        planner.predict(obs)
    sync(device)
    return decisions * n_envs / (time.perf_counter() - t0)


def iql_updates_per_s(device: torch.device, updates: int) -> float:
    obs, act = DIMS["HalfCheetah"]
    torch.manual_seed(0)
    learner = IQL(obs, act, IQLConfig(seed=0), device=str(device))
    data = torch.randn(100_000, 2 * obs + 2 * act + 2, device=device)  # packed (s, a, r, s2, done, ...) rows
    sampler = MixedSampler([data], [256], 0)
    for _ in range(5):
        learner.update(sampler.sample())
    sync(device)
    t0 = time.perf_counter()
    for _ in range(updates):
        learner.update(sampler.sample())
    sync(device)
    return updates / (time.perf_counter() - t0)


def card(device: torch.device) -> str:
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    from cedge_agent.experiments.records import machine_kind

    return f"CPU ({machine_kind('cpu')}, {torch.get_num_threads()} threads)"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--device", default="cuda", help="cuda, cuda:N or cpu")
    ap.add_argument("--quick", action="store_true", help="fewer steps and decisions (the CPU check)")
    ap.add_argument("--skip-pipelines", action="store_true", help="speed only")
    args = ap.parse_args(argv)
    device = canonical_device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        print(f"gpu_check: --device {args.device}: CUDA is not available here; use --device cpu --quick", file=sys.stderr)
        return 2
    prior_steps, decisions, updates = (5, 2, 100) if args.quick else (200, 20, 2_000)
    rows: list[tuple[str, str, str]] = []
    failed = False
    with tempfile.TemporaryDirectory(prefix="gpu-check-") as root:
        if not args.skip_pipelines:
            for method, status, wall in smoke_pipelines(str(device), root, timeout=240 if args.quick else 120):
                rows.append((f"smoke pipeline: {method}", status, f"{wall:.0f} s"))
                failed |= status != "ok"
    for robot in ROBOTS:
        rows.append((f"paper prior training: {robot}", "ok", f"{prior_steps_per_s(robot, device, prior_steps):.1f} steps/s"))
    rows.append(("guided planner, 10 envs", "ok", f"{planner_env_decisions_per_s(device, decisions):.1f} env-decisions/s"))
    rows.append(("IQL", "ok", f"{iql_updates_per_s(device, updates):.0f} updates/s"))
    print(f"\n{card(device)}, torch {torch.__version__}{' (quick)' if args.quick else ''}\n")
    print("| check | result | figure |")
    print("|---|---|---|")
    for name, status, figure in rows:
        print(f"| {name} | {status} | {figure} |")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
