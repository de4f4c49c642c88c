"""Does the prior's physics floor come from predicting tau_0 directly? Train both ways and see.

    python benchmarks/prior_parameterization_probe.py --task HalfCheetah-gravity-0.5 --steps 1500

The project's denoiser outputs its estimate of tau_0 directly ("x0"). Data segments noised to the
lowest level (noise std 0.089) and denoised once come out nearly as unphysical as samples from pure
noise (`prior_error_breakdown.py --levels`), and a schedule ending at lower noise does not help
(`prior_fractional_levels.py`): the network's own regression error sets a floor at every level,
because it must rebuild every entry, the ones the noise barely touched included. With the skip
connection of EDM's preconditioning (sigma_data = 1; in the variance-preserving schedule that is
v-prediction), the estimate is sqrt(abar_k) x_k - sqrt(1 - abar_k) F(x_k): at low noise it is
the input plus a small correction. Measured on HalfCheetah (docs/RESULTS.md, stop 34): the one-shot
estimate and the first action get more precise, the sampling chain's segments far less physical.

Trains the cpu preset's recipe (its batch, learning-rate schedule, EMA, first-action weight, the
x0-space loss) from the same seed in both parameterizations for ``--steps`` steps each, and prints
the EMA prior's model error (samples from fixed data first states replayed through the true source
simulator, as the training log's) and the one-shot physics error of data denoised at k = 1.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import time

import torch
from prior_low_noise_finetune import denoised_k1_error

from cedge_agent.diagnostics.prior_quality import PriorProbe, source_task
from cedge_agent.experiments.presets import make_config
from cedge_agent.models.data import SegmentDataset
from cedge_agent.models.diffusion import TrajectoryPrior, ema_update, lr_factor, prior_loss
from cedge_agent.runtime.precision import preset_dtype
from odrl_envs import datasets
from odrl_envs.dynamics import TrueDynamics


class VPrior(TrajectoryPrior):
    """The same network with EDM's skip connection: tau_0 estimate = sqrt(abar) x - sqrt(1 - abar) F(x)."""

    def denoise(self, x: torch.Tensor, k: torch.Tensor, known: torch.Tensor | None = None) -> torch.Tensor:
        sched = self.schedule()
        idx = k.round().long()
        a = sched.sqrt_abar[idx].to(x.dtype)[:, None, None]
        s = sched.sqrt_one_minus_abar[idx].to(x.dtype)[:, None, None]
        return a * x - s * self.model(x, k, known)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", required=True, help="a task of the robot (its source data train and probe)")
    ap.add_argument("--source-transitions", type=int, default=200_000)
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--every", type=int, default=500)
    ap.add_argument("--arms", nargs="+", default=["x0", "v"], choices=["x0", "v"])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    robot = args.task.split("-")[0]
    cfg = make_config("cpu", robot=robot, seed=args.seed, device="cpu")
    pc = dataclasses.replace(cfg.prior, steps=args.steps)
    src = datasets.load(args.task, kind="source", n_transitions=args.source_transitions)
    seg = SegmentDataset(src, pc.horizon)
    probe = PriorProbe.from_dataset(seg, source_task(robot), pc.model_error_states, args.seed)
    dyn = TrueDynamics(source_task(robot))
    print(f"{robot}: the cpu recipe ({pc.dtype} on this CPU: {preset_dtype('cpu')}), batch {pc.batch_size}, lr {pc.lr:g}, "
          f"{args.steps} steps per arm", flush=True)
    for arm in args.arms:
        torch.manual_seed(args.seed)
        cls = VPrior if arm == "v" else TrajectoryPrior
        prior = cls(pc, seg.obs_dim, seg.act_dim, seg.normalizer, seg.content_hash)
        ema = copy.deepcopy(prior).eval()
        opt = torch.optim.AdamW(prior.parameters(), lr=pc.lr, weight_decay=pc.weight_decay, betas=pc.betas)
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda n: lr_factor(n, args.steps, pc.warmup_steps, pc.lr_final_ratio))
        gen = torch.Generator().manual_seed(args.seed)
        autocast = torch.autocast("cpu", dtype=torch.bfloat16, enabled=pc.dtype == "bfloat16")
        t0 = time.perf_counter()
        for step in range(args.steps):
            x0, _, _ = seg.sample_segments(pc.batch_size, gen)
            with autocast:
                loss = prior_loss(prior, x0, gen)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            ema_update(ema, prior, pc.ema_decay, step)
            done = step + 1
            if done % args.every == 0 or done == args.steps:
                print(f"  {arm:2s} step {done}: loss {loss.item():.4f}, model error {probe.model_error(ema):.4f}, "
                      f"data denoised at k=1 {denoised_k1_error(ema, probe.segments, dyn):.4f}, a0 error k=1 "
                      f"{probe.a0_error_k1(ema):.4f} ({time.perf_counter() - t0:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
