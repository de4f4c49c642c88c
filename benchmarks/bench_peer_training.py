"""Training step of the prior and of the return energy beside CleanDiffuser's, in one process.

    python benchmarks/bench_peer_training.py --peer /path/to/CleanDiffuser            # 1 thread
    python benchmarks/bench_peer_training.py --peer /path/to/CleanDiffuser --threads 2 --robots HalfCheetah

CleanDiffuser is not on PyPI: ``--peer`` is a checkout of its repository (the folder holding
``cleandiffuser/``; it needs ``pip install einops``). Its Diffuser pipeline for D4RL MuJoCo is
rebuilt as it publishes it: ``JannerUNet1d(model_dim=32, emb_dim=32, kernel_size=5)`` with the
robot's ``dim_mult``, ``DiscreteDiffusionSDE`` (20 steps, x0 prediction, first-action weight 10,
first state fixed), and the ``CumRewClassifier`` on a ``HalfJannerUNet1d`` of the same widths;
timed are ``agent.update(x)`` and ``agent.update_classifier(x, R)`` in float32 at its batch of 64.
Ours at the same widths: one prior training step (loss, AdamW, EMA, as ``train_prior``) and one
return-energy step (noised segments, MSE, Adam) at batch 64 in float32, at 64 in bfloat16, and at
the cpu preset's batch in bfloat16; on a CPU without native bfloat16 (AVX2 only) at 64 and at the
preset's batch in float32, the dtype the preset picks there. Printed: ms per step and microseconds per segment, and ours
against the peer's per segment (target <= 0.5x).

The peer's package ``__init__`` of ``nn_condition`` imports its image encoders, which need
torchvision; this benchmark loads that subpackage with only its base module, which is all the
Diffuser pipeline uses, so torchvision is not needed.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import time
import types

import torch

from cedge_agent.experiments.presets import make_config
from cedge_agent.models.data import GaussianNormalizer
from cedge_agent.models.diffusion import TrajectoryPrior, ema_update, prior_loss
from cedge_agent.models.energies import EnergySet, return_loss
from cedge_agent.runtime.memory import keep_freed_memory
from cedge_agent.runtime.precision import native_bfloat16, preset_dtype

DIMS = {"HalfCheetah": (17, 6), "Walker2d": (17, 6), "Hopper": (11, 3)}
TARGET_RATIO = 0.5


def import_peer(path: str):
    """CleanDiffuser's JannerUNet1d, HalfJannerUNet1d, DiscreteDiffusionSDE and CumRewClassifier."""
    if not os.path.isdir(os.path.join(path, "cleandiffuser")):
        raise SystemExit(f"--peer {path!r}: no cleandiffuser/ folder there; pass a checkout of "
                         "github.com/CleanDiffuserTeam/CleanDiffuser")
    sys.path.insert(0, os.path.abspath(path))
    importlib.import_module("cleandiffuser")
    name = "cleandiffuser.nn_condition"
    pkg = types.ModuleType(name)
    pkg.__path__ = [os.path.join(os.path.abspath(path), "cleandiffuser", "nn_condition")]
    sys.modules[name] = pkg
    base = importlib.import_module(name + ".base_nn_condition")
    pkg.__dict__.update({k: v for k, v in vars(base).items() if not k.startswith("__")})
    from cleandiffuser.classifier import CumRewClassifier
    from cleandiffuser.diffusion import DiscreteDiffusionSDE
    from cleandiffuser.nn_classifier import HalfJannerUNet1d
    from cleandiffuser.nn_diffusion import JannerUNet1d
    return JannerUNet1d, HalfJannerUNet1d, DiscreteDiffusionSDE, CumRewClassifier


def timed(fn, reps: int, warmup: int = 3) -> float:
    """Median ms of ``fn()`` over ``reps`` calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return sorted(times)[len(times) // 2] * 1e3


# CleanDiffuser's D4RL MuJoCo inference settings (configs/diffuser/mujoco): guidance weight per robot,
# temperature 0.5, 64 candidates, 20 DDPM steps with the EMA model
PEER_W_CG = {"HalfCheetah": 0.0001, "Hopper": 0.0001, "Walker2d": 0.007}


def peer_agent(peer, robot: str):
    """CleanDiffuser's Diffuser agent (random weights) for the robot's horizon and widths."""
    JannerUNet1d, HalfJannerUNet1d, DiscreteDiffusionSDE, CumRewClassifier = peer
    od, ad = DIMS[robot]
    cfg = make_config("cpu", robot)
    H, mults = cfg.prior.horizon, list(cfg.prior.dim_mults)
    torch.manual_seed(0)
    net = JannerUNet1d(od + ad, model_dim=32, emb_dim=32, dim_mult=mults, timestep_emb_type="positional",
                       attention=False, kernel_size=5)
    clf_net = HalfJannerUNet1d(H, od + ad, out_dim=1, model_dim=32, emb_dim=32, dim_mult=mults,
                               timestep_emb_type="positional", kernel_size=3)
    fix_mask = torch.zeros(H, od + ad)
    fix_mask[0, :od] = 1.0
    loss_weight = torch.ones(H, od + ad)
    loss_weight[0, od:] = 10.0
    agent = DiscreteDiffusionSDE(net, None, fix_mask=fix_mask, loss_weight=loss_weight,
                                 classifier=CumRewClassifier(clf_net, device="cpu"), ema_rate=0.9999,
                                 device="cpu", diffusion_steps=20, predict_noise=False)
    return agent, H, od, ad


def peer_steps(peer, robot: str, batch: int, reps: int) -> tuple[float, float]:
    agent, H, od, ad = peer_agent(peer, robot)
    x, r = torch.randn(batch, H, od + ad), torch.randn(batch, 1)
    return timed(lambda: agent.update(x), reps), timed(lambda: agent.update_classifier(x, r), reps)


def peer_decision_ms(peer, robot: str, n_envs: int, reps: int, candidates: int = 64) -> float:
    """Median ms of one planning decision of CleanDiffuser's Diffuser pipeline for ``n_envs`` envs:
    ``agent.sample`` of candidates x envs plans (20 DDPM steps, classifier guidance at the robot's
    w_cg, temperature 0.5, EMA model) and the pick of each env's best plan by the returned log_p,
    as its ``diffuser_d4rl_mujoco`` inference loop does."""
    agent, H, od, ad = peer_agent(peer, robot)
    agent.eval()
    prior = torch.zeros(n_envs, H, od + ad)
    prior[:, 0, :od] = torch.randn(n_envs, od)

    def decide():
        traj, log = agent.sample(prior.repeat(candidates, 1, 1), solver="ddpm", n_samples=candidates * n_envs,
                                 sample_steps=20, use_ema=True, w_cg=PEER_W_CG[robot], temperature=0.5)
        idx = log["log_p"].view(candidates, n_envs, -1).sum(-1).argmax(0)
        return traj.view(candidates, n_envs, H, -1)[idx, torch.arange(n_envs), 0, od:].clip(-1.0, 1.0).numpy()

    return timed(decide, reps, warmup=2)


def our_steps(robot: str, batch: int, dtype: str, reps: int, width: int | None = None) -> tuple[float, float]:
    """Median ms of one prior and one return-energy training step at the cpu preset's widths
    (``width``: another ``base_channels`` for both)."""
    import dataclasses

    od, ad = DIMS[robot]
    cfg = make_config("cpu", robot)
    pc = cfg.prior if width is None else dataclasses.replace(cfg.prior, base_channels=width)
    torch.manual_seed(0)
    prior = TrajectoryPrior(pc, od, ad, GaussianNormalizer(torch.zeros(od), torch.ones(od)))
    ema = TrajectoryPrior(pc, od, ad, prior.normalizer)
    ema.load_state_dict(prior.state_dict())
    opt = torch.optim.AdamW(prior.parameters(), lr=pc.lr, weight_decay=pc.weight_decay, betas=pc.betas)
    # the return energy at the prior's widths (the paper's half U-Net; the cpu preset halves it)
    es = EnergySet(dataclasses.replace(cfg.energy, return_base_channels=None), prior)
    es._sched = prior.schedule()
    ropt = torch.optim.Adam(es.ret.parameters(), lr=1e-3, fused=True)
    x, y = torch.randn(batch, pc.horizon, od + ad), torch.randn(batch)
    gen = torch.Generator().manual_seed(0)
    step_no = [0]
    autocast = lambda: torch.autocast("cpu", torch.bfloat16, enabled=dtype == "bfloat16")  # noqa: E731

    def prior_step():
        with autocast():
            loss = prior_loss(prior, x, gen)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        ema_update(ema, prior, pc.ema_decay, step_no[0])
        step_no[0] += 1

    def return_step():
        with autocast():
            loss = return_loss(es, prior, x, y, gen)
        ropt.zero_grad(set_to_none=True)
        loss.float().backward()
        ropt.step()

    return timed(prior_step, reps), timed(return_step, reps)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--peer", required=True, help="a CleanDiffuser checkout (the folder holding cleandiffuser/)")
    ap.add_argument("--robots", nargs="+", default=["HalfCheetah", "Walker2d"], choices=sorted(DIMS))
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--reps", type=int, default=30)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    keep_freed_memory()  # as train.py and evaluate.py run (cedge_agent.runtime.memory)
    peer = import_peer(args.peer)
    print(f"threads={args.threads}, load average {os.getloadavg()[0]:.2f}, native bfloat16: "
          f"{native_bfloat16('cpu')}; median of {args.reps} steps; "
          f"widths 32 x dim_mult, time embedding 32, kernel 5 on both sides")
    for robot in args.robots:
        preset_batch = make_config("cpu", robot).prior.batch_size
        p_prior, p_clf = peer_steps(peer, robot, 64, args.reps)
        print(f"{robot} (H = {make_config('cpu', robot).prior.horizon}) CleanDiffuser, batch 64, float32: prior "
              f"{p_prior:.1f} ms ({p_prior / 64 * 1e3:.0f} us/segment), return classifier {p_clf:.1f} ms "
              f"({p_clf / 64 * 1e3:.0f} us/segment)")
        # bfloat16 only where it is native (precision.preset_dtype): emulated, it is 10-20x slower
        fast = preset_dtype("cpu")
        cases = [(64, "float32"), (64, "bfloat16"), (preset_batch, "bfloat16")] if fast == "bfloat16" else \
            [(64, "float32"), (preset_batch, "float32")]
        for batch, dtype in cases:
            o_prior, o_ret = our_steps(robot, batch, dtype, max(5, args.reps * 64 // batch))
            rp, rr = (o_prior / batch) / (p_prior / 64), (o_ret / batch) / (p_clf / 64)
            print(f"  ours, batch {batch}, {dtype}: prior {o_prior:.1f} ms ({o_prior / batch * 1e3:.0f} us/segment, "
                  f"{rp:.2f}x the peer's), return energy {o_ret:.1f} ms ({o_ret / batch * 1e3:.0f} us/segment, "
                  f"{rr:.2f}x){'' if min(rp, rr) > TARGET_RATIO else '  <= 0.5x: met for ' + ', '.join(n for n, v in (('prior', rp), ('return', rr)) if v <= TARGET_RATIO)}",
                  flush=True)


if __name__ == "__main__":
    main()
