"""Training speed of one target's energies (domain classifiers, return energy, policy, dynamics
model) at a preset, and where a training step's time goes.

    python benchmarks/bench_energies.py                       # HalfCheetah, cpu preset, 1 thread
    python benchmarks/bench_energies.py --robot Walker2d --steps 100 --threads 2
    python benchmarks/bench_energies.py --validate --task HalfCheetah-gravity-0.5   # recipes, real data

With ``--validate`` it trains the energies of a real task (the store's datasets, the last 2% of
source and 20% of target episodes held out) with the plain recipe, the preset's and each candidate
recipe (``--recipe`` overrides of the preset's energy config; default: the large-batch one),
and prints each recipe's wall time, its speed-up against the plain recipe (6,000 steps of 64 in
float32, constant lr: the one before; target 4x) and its validation losses next to the plain
recipe's (target: none worse by more than 2%).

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

from cedge_agent.experiments.configs import apply_overrides
from cedge_agent.experiments.presets import make_config, preset_config
from cedge_agent.models.data import GaussianNormalizer, SegmentDataset
from cedge_agent.models.diffusion import TrajectoryPrior
from cedge_agent.models.energies import EnergySet, train_energies, validation_losses
from cedge_agent.runtime.memory import keep_freed_memory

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


def breakdown(es: EnergySet, prior: TrajectoryPrior, batch: int, dyn_batch: int, dtype: str,
              energy_dtype: str = "float32") -> dict[str, float]:
    od, ad, H = prior.obs_dim, prior.act_dim, prior.horizon
    x, k = torch.randn(2 * batch, H, od + ad), torch.randint(0, 21, (2 * batch,)).float()
    xr, kr = torch.randn(batch, H, od + ad), torch.randint(0, 21, (batch,)).float()
    s, a = torch.randn(batch, od), torch.rand(batch, ad) * 1.8 - 0.9
    S, A = torch.randn(dyn_batch, od), torch.rand(dyn_batch, ad) * 1.8 - 0.9

    def autocast():  # as train_energies runs them
        return torch.autocast("cpu", torch.bfloat16, enabled=energy_dtype == "bfloat16")

    def domain():
        with autocast():
            z1, z2 = es.domain.logits(x[:, :-1, :od], x[:, :-1, od:], x[:, 1:, :od], k.reshape(-1, 1, 1))
        (z1.float().mean() + z2.float().mean()).backward()

    def ret():
        with autocast():
            out = es.ret.net(xr, kr)
        out.float().mean().backward()

    def policy():
        with autocast():
            out = es.policy.policy.log_prob(s, a)
        (-out.float().mean()).backward()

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


# the recipe every energy trained with before the large-batch one (and H = 32's today): the baseline
PLAIN_RECIPE = ("batch_size=64", "steps=6000", "lr=1e-3", "dtype=float32", "warmup_steps=none", "lr_final_ratio=1.0",
                "dynamics_batch_size=256", "dynamics_steps=none", "dynamics_lr=none", "dynamics_dtype=float32")
# 8x the rows per step for an eighth of the steps, bf16 autocast, warm-up + cosine; the dynamics model
# its own 1,500 steps of 512 rows at lr 1e-2 (measured on HalfCheetah-gravity-0.5: 4.1x, every
# validation loss lower; the policy trained on its synthetic data flipped in 4 of 10 episodes)
LARGE_BATCH_RECIPE = ("batch_size=512", "steps=750", "lr=3e-3", "warmup_steps=50", "lr_final_ratio=0.05", "dtype=bfloat16",
                      "dynamics_batch_size=512", "dynamics_steps=1500", "dynamics_lr=1e-2", "dynamics_dtype=bfloat16")
SPEEDUP_TARGET, LOSS_TOLERANCE = 4.0, 0.02


def validate(args) -> None:
    from odrl_envs import datasets
    from odrl_envs.datasets.episodes import split_episodes

    cfg = make_config(args.preset, args.task)
    dc = preset_config(args.preset, args.task).data  # the preset's datasets, as train.py loads them
    source = datasets.load(args.task, kind="source", n_transitions=dc.source_transitions, seed=dc.seed)
    target = datasets.load(args.task, kind="target", n_transitions=dc.target_transitions, seed=dc.seed,
                           finetune_steps=dc.target_finetune_steps, quality=dc.target_quality)
    (src_tr, src_va), (trg_tr, trg_va) = split_episodes(source, 0.02), split_episodes(target, 0.2)
    od, ad = src_tr["observations"].shape[1], src_tr["actions"].shape[1]
    torch.manual_seed(0)
    prior = TrajectoryPrior(cfg.prior, od, ad, GaussianNormalizer.fit(src_tr["observations"]))
    H, norm, g = prior.horizon, prior.normalizer, cfg.energy.gamma
    sets = [SegmentDataset(d, H, norm, g, "cpu", name) for d, name in
            ((src_tr, "source"), (trg_tr, "target"), (src_va, "source held out"), (trg_va, "target held out"))]
    print(f"{args.task} preset={args.preset} threads={args.threads} load average {os.getloadavg()[0]:.2f}; "
          f"train {len(src_tr['rewards'])} + {len(trg_tr['rewards'])}, held out {len(src_va['rewards'])} + "
          f"{len(trg_va['rewards'])} transitions")
    recipes = [("plain 6,000 x 64", PLAIN_RECIPE), (f"{args.preset} preset", ())]
    recipes += [(" ".join(r), tuple(r)) for r in args.recipe or [LARGE_BATCH_RECIPE]]
    base, seen = None, []
    for name, recipe in recipes:
        c = apply_overrides(cfg, [f"energy.{item}" for item in recipe])
        if c.energy in seen:  # e.g. a preset whose recipe is the plain one
            print(f"[{name}] the same recipe as an earlier line")
            continue
        seen.append(c.energy)
        with tempfile.TemporaryDirectory() as tmp:
            t = time.perf_counter()
            es = train_energies(sets[0], sets[1], prior, c, tmp, progress=False)
            wall = time.perf_counter() - t
        val = validation_losses(es, prior, sets[2], sets[3])
        if base is None:
            base = (wall, val)
            verdict = ""
        else:
            worse = [k for k, v in val.items() if v > base[1][k] + LOSS_TOLERANCE * abs(base[1][k])]
            verdict = (f"  speed-up {base[0] / wall:.2f}x (target {SPEEDUP_TARGET:g}x: "
                       f"{'met' if base[0] / wall >= SPEEDUP_TARGET else 'missed'}); validation "
                       f"{'no worse' if not worse else 'worse on ' + ', '.join(worse)}")
        print(f"[{name}] {c.energy.steps} steps x batch {c.energy.batch_size}: {wall:.0f} s; validation "
              + ", ".join(f"{k} {v:.4f}" for k, v in val.items()) + verdict, flush=True)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--robot", default="HalfCheetah", choices=sorted(DIMS))
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--steps", type=int, default=300, help="train_energies steps timed end to end")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--validate", action="store_true", help="compare training recipes on a real task's held-out data")
    ap.add_argument("--task", default="HalfCheetah-gravity-0.5", help="with --validate: the task whose data to use")
    ap.add_argument("--recipe", nargs="+", action="append", metavar="FIELD=VALUE",
                    help="with --validate: a candidate recipe (energy config overrides); repeat for several")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    keep_freed_memory()  # as train.py and evaluate.py run (cedge_agent.runtime.memory)
    if args.validate:
        validate(args)
        return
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
    # --steps scales the dynamics model's own step count with it, so the preset's budget is wall x ratio
    print(f"train_energies: {args.steps} steps in {wall:.1f} s ({1e3 * wall / args.steps:.1f} ms per step, setup "
          f"included); the preset's {ec.steps} steps{f' (dynamics {ec.dynamics_steps})' if ec.dynamics_steps else ''}: "
          f"{wall * ec.steps / args.steps:.0f} s")
    es.train()
    parts = breakdown(es, prior, ec.batch_size, ec.dynamics_batch_size, ec.dynamics_dtype, ec.dtype)
    print("per step, ms: " + ", ".join(f"{k} {v:.1f}" for k, v in parts.items()))


if __name__ == "__main__":
    main()
