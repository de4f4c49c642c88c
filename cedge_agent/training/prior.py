"""The prior's training loop: tau_0-regression on source segments, EMA weights, resumable
checkpoints, and the EMA prior's physical error against the true simulator as it trains."""

from __future__ import annotations

import copy
import json
import math
import os
from collections.abc import Mapping

import numpy as np
import torch
from torch import nn
from tqdm.auto import tqdm

from cedge_agent.checkpoints import CsvLog, load_training_state, save_json, save_training_state
from cedge_agent.config import CEDGEConfig
from cedge_agent.diagnostics.prior_quality import PriorProbe, source_task
from cedge_agent.models.data import SegmentDataset
from cedge_agent.models.diffusion import TrajectoryPrior, ema_update, lr_factor, normalize_ident, prior_loss
from cedge_agent.runtime.devices import canonical_device, restore_generator
from cedge_agent.runtime.precision import warn_if_emulated


def prior_ident(config: CEDGEConfig, data_hash: str, total: int) -> dict:
    """The resume identity of a prior's training."""
    return {"prior": json.loads(json.dumps(config.to_dict()["prior"])), "robot": config.robot, "seed": config.seed, "data_hash": data_hash,
            "total": total}


def train_prior(
    source: SegmentDataset | Mapping[str, np.ndarray],
    config: CEDGEConfig,
    run_dir: str,
    device: str | torch.device = "cpu",
    steps: int | None = None,
    resume: bool = True,
    progress: bool = True,
) -> TrajectoryPrior:
    """Train the trajectory prior on source data; returns the EMA prior (also saved to ``run_dir/prior``).

    ``source``: a D4RL-layout dict (the normalizer is fitted on it) or a SegmentDataset of horizon
    ``config.prior.horizon``. ``steps`` overrides ``config.prior.steps`` (the step budget).
    Writes ``run_dir/prior_train.csv`` (step, loss, lr, and every ``model_error_every`` steps the EMA
    prior's model_error and a0_error_k1 of :mod:`cedge_agent.diagnostics.prior_quality`), a resumable weights-only checkpoint
    ``run_dir/prior_ckpt.pt`` every ``ckpt_every`` steps, and ``run_dir/config.json``.
    With ``resume`` an existing checkpoint for the same config and data continues where it stopped.
    """
    torch.set_flush_denormal(True)  # weight decay leaves many weights denormal; on CPU they cost ~10x per matmul
    pc = config.prior
    device = canonical_device(device)
    if not isinstance(source, SegmentDataset):
        source = SegmentDataset(source, pc.horizon, device=device, name="source dataset")
    if source.horizon != pc.horizon:
        raise ValueError(f"source segments have H={source.horizon}, config.prior.horizon={pc.horizon}")
    source_dev = source if source.device == device else None
    if source_dev is None:
        raise ValueError(f"source dataset lives on {source.device}, training device is {device}; build it with device={device}")
    total = int(pc.steps if steps is None else steps)
    os.makedirs(run_dir, exist_ok=True)
    save_json(os.path.join(run_dir, "config.json"), config.to_dict())
    torch.manual_seed(config.seed)
    prior = TrajectoryPrior(pc, source.obs_dim, source.act_dim, source.normalizer, source.content_hash).to(device)
    ema = copy.deepcopy(prior).eval()
    opt = torch.optim.AdamW(prior.parameters(), lr=pc.lr, weight_decay=pc.weight_decay, betas=pc.betas)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda n: lr_factor(n, total, pc.warmup_steps, pc.lr_final_ratio))
    gen = torch.Generator(device=device)
    gen.manual_seed(config.seed)
    ckpt_path = os.path.join(run_dir, "prior_ckpt.pt")
    start = 0
    # what the weights are a function of: the prior's own config, robot, seed and data; not the
    # energies' or guidance's settings, so every run that needs this prior can resume it
    ident = prior_ident(config, source.content_hash, total)
    if resume and os.path.isfile(ckpt_path):
        st = load_training_state(ckpt_path, device)
        if normalize_ident(st.get("ident"), "prior") != ident:
            raise ValueError(f"{ckpt_path}: this checkpoint is of another prior config, dataset or step budget; "
                             "delete the file to train this prior from the start")
        prior.load_state_dict(st["model"])
        ema.load_state_dict(st["ema"])
        opt.load_state_dict(st["opt"])
        sched.load_state_dict(st["sched"])
        restore_generator(gen, st["gen"], config.seed + int(st["step"]), ckpt_path)
        start = int(st["step"])
    log = CsvLog(os.path.join(run_dir, "prior_train.csv"), ["step", "loss", "lr", "model_error", "a0_error_k1"],
                 resume_step=start, tag="prior")
    probe = None
    if pc.model_error_every > 0:
        probe = PriorProbe.from_dataset(source, source_task(config.robot), pc.model_error_states, config.seed)
    prior.train()
    bar = tqdm(range(start, total), initial=start, total=total, desc="prior", disable=not progress)
    run_loss, n_loss = torch.zeros((), device=device), 0
    warn_if_emulated(pc.dtype, device, "prior training")
    autocast = torch.autocast(device.type, dtype=torch.bfloat16, enabled=pc.dtype == "bfloat16")
    for step in bar:
        x0, _, _ = source.sample_segments(pc.batch_size, gen)
        with autocast:
            loss = prior_loss(prior, x0, gen)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if pc.grad_clip:
            nn.utils.clip_grad_norm_(prior.parameters(), pc.grad_clip)
        opt.step()
        sched.step()
        ema_update(ema, prior, pc.ema_decay, step)
        run_loss += loss.detach()
        n_loss += 1
        done = step + 1
        measure = probe is not None and (done % pc.model_error_every == 0 or done == total)
        if done % pc.log_every == 0 or done == total or measure:
            val = float(run_loss) / n_loss  # host sync only at logging time
            if not math.isfinite(val):  # stop before a NaN prior reaches a checkpoint or the shared cache
                raise FloatingPointError(f"prior training: loss is {val} by step {done}; lower cedge.prior.lr "
                                         f"(now {pc.lr:g}) or train in cedge.prior.dtype=float32")
            quality = {}
            if measure:
                quality = {"model_error": f"{probe.model_error(ema):.5f}", "a0_error_k1": f"{probe.a0_error_k1(ema):.5f}"}
            log.write(step=done, loss=f"{val:.6f}", lr=f"{sched.get_last_lr()[0]:.3e}", **quality)
            bar.set_postfix(loss=f"{val:.4f}", **quality)
            run_loss.zero_()
            n_loss = 0
        if done % pc.ckpt_every == 0 or done == total:
            save_training_state(ckpt_path, {"ident": ident, "step": done, "model": prior.state_dict(),
                                            "ema": ema.state_dict(), "opt": opt.state_dict(),
                                            "sched": sched.state_dict(), "gen": gen.get_state()})
    log.close()
    ema.steps_trained = total
    ema.save(os.path.join(run_dir, "prior"))
    return ema.eval()
