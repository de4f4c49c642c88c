"""Noise schedule, the training loss, and the trajectory prior (plus its training).

Conventions: steps k = 1..T; index 0 of every schedule tensor is the clean level
(abar_0 = 1, beta_0 = 0). tau_k = sqrt(abar_k) tau_0 + sqrt(1 - abar_k) eps. The denoiser predicts
tau_0. The first state is inpainted (held at its clean value) in all but ``uncond_prob`` of each
training batch; a known-mask channel tells the network which samples are conditioned, so one prior
serves both planning (inpainted s_0) and unconditioned synthetic generation.
"""

from __future__ import annotations

import json
import math
import os
from typing import Any

import numpy as np
import torch
from torch import nn

from cedge_agent.checkpoints import (
    check_state_dict,
    config_from_dict,
    hash_tensors,
    load_json,
    load_tensors,
    meta_int,
    save_json,
    save_tensors,
)
from cedge_agent.config import PriorConfig, prior_config_from_dict, prior_dict
from cedge_agent.models.data import GaussianNormalizer
from cedge_agent.models.nets import TemporalUnet

PRIOR_JSON, PRIOR_TENSORS = "prior.json", "prior.safetensors"


class CosineSchedule:
    """Discrete cosine schedule (Nichol & Dhariwal 2021) with T steps; all tensors (T + 1,).

    abar_k = f(k) / f(0), f(k) = cos(((k / T) + s) / (1 + s) * pi / 2)^2, beta_k = 1 - abar_k / abar_{k-1}
    clipped to [0, 0.999]; posterior variance sigma_k^2 = beta_k (1 - abar_{k-1}) / (1 - abar_k).
    """

    def __init__(self, n_timesteps: int, s: float = 0.008, device: str | torch.device = "cpu") -> None:
        if n_timesteps < 1:
            raise ValueError(f"n_timesteps must be >= 1, got {n_timesteps}")
        T = n_timesteps
        k = np.arange(T + 1, dtype=np.float64)
        f = np.cos(((k / T) + s) / (1 + s) * math.pi / 2) ** 2
        abar = f / f[0]
        betas = np.zeros(T + 1)
        betas[1:] = np.clip(1 - abar[1:] / abar[:-1], 0.0, 0.999)
        alphas = 1 - betas
        abar = np.cumprod(alphas)  # re-derive after clipping so everything is consistent
        post_var = np.zeros(T + 1)
        post_var[2:] = betas[2:] * (1 - abar[1:-1]) / (1 - abar[2:])  # sigma_1 = 0 (abar_0 = 1)
        self.n_timesteps = T
        as_t = lambda a: torch.as_tensor(a, dtype=torch.float32, device=device)  # noqa: E731
        self.betas, self.alphas, self.abar = as_t(betas), as_t(alphas), as_t(abar)
        self.sqrt_abar, self.sqrt_one_minus_abar = as_t(np.sqrt(abar)), as_t(np.sqrt(1 - abar))
        self.sqrt_alphas = as_t(np.sqrt(alphas))
        self.posterior_var = as_t(post_var)
        self.posterior_std = as_t(np.sqrt(post_var))

    def sampling_steps(self) -> list[int]:
        """The reverse steps T, T-1, ..., 1: each index exactly once (no repeated last step)."""
        return list(range(self.n_timesteps, 0, -1))

    def q_sample(self, x0: torch.Tensor, k: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """Noise x0 (B, H, C) to integer levels k (B,) with noise (B, H, C)."""
        return self.sqrt_abar[k][:, None, None] * x0 + self.sqrt_one_minus_abar[k][:, None, None] * noise


def first_state_mask(batch: int, horizon: int, obs_dim: int, transition_dim: int, cond: torch.Tensor | None,
                     device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """Masks for inpainting s_0: (B, H, C) bool 'known' over entries, (B, H, 1) float known-channel.

    ``cond`` (B,) bool selects the conditioned samples (None = all).
    """
    m = torch.zeros(batch, horizon, transition_dim, dtype=torch.bool, device=device)
    m[:, 0, :obs_dim] = True
    ch = torch.zeros(batch, horizon, 1, device=device)
    ch[:, 0] = 1.0
    if cond is not None:
        m = m & cond[:, None, None]
        ch = ch * cond[:, None, None].float()
    return m, ch


class TrajectoryPrior(nn.Module):
    """The trained denoiser with its schedule, normalizer and provenance.

    ``denoise(x_k, k, known)``: (B, H, C) normalized noisy segments, (B,) or (1,) float levels,
    (B, H, 1) known channel -> (B, H, C) estimate of tau_0.
    """

    def __init__(self, config: PriorConfig, obs_dim: int, act_dim: int, normalizer: GaussianNormalizer,
                 data_hash: str = "", steps_trained: int = 0) -> None:
        super().__init__()
        if normalizer.dim != obs_dim:
            raise ValueError(f"normalizer has {normalizer.dim} dims but obs_dim is {obs_dim}")
        self.config, self.obs_dim, self.act_dim = config, int(obs_dim), int(act_dim)
        self.data_hash, self.steps_trained = data_hash, int(steps_trained)
        self.model = TemporalUnet(config.horizon, obs_dim + act_dim, config.channels(), config.time_emb_dim,
                                  config.kernel_size, config.n_groups, config.n_timesteps,
                                  cond_channel=config.mask_channel)
        self.register_buffer("norm_mean", normalizer.mean.clone())
        self.register_buffer("norm_std", normalizer.std.clone())

    @property
    def horizon(self) -> int:
        return self.config.horizon

    @property
    def transition_dim(self) -> int:
        return self.obs_dim + self.act_dim

    @property
    def device(self) -> torch.device:
        return self.norm_mean.device

    @property
    def normalizer(self) -> GaussianNormalizer:
        return GaussianNormalizer(self.norm_mean, self.norm_std)

    def schedule(self) -> CosineSchedule:
        return CosineSchedule(self.config.n_timesteps, self.config.cosine_s, self.device)

    def denoise(self, x: torch.Tensor, k: torch.Tensor, known: torch.Tensor | None = None) -> torch.Tensor:
        return self.model(x, k, known)

    def metadata(self) -> dict:
        return {"kind": "cedge-prior", "config": prior_dict(self.config), "obs_dim": self.obs_dim,
                "act_dim": self.act_dim, "data_hash": self.data_hash, "steps_trained": self.steps_trained}

    def tensors(self) -> dict[str, torch.Tensor]:
        return {k: v for k, v in self.state_dict().items()}

    def content_hash(self) -> str:
        """Hash of weights, normalizer and architecture: energies record it to refuse other priors."""
        meta = self.metadata()
        meta.pop("steps_trained")
        return hash_tensors(self.tensors(), extra=meta)

    def save(self, directory: str) -> str:
        """Write ``prior.json`` + ``prior.safetensors`` into ``directory``; returns the content hash."""
        os.makedirs(directory, exist_ok=True)
        h = self.content_hash()
        save_tensors(os.path.join(directory, PRIOR_TENSORS), self.tensors())
        save_json(os.path.join(directory, PRIOR_JSON), {**self.metadata(), "content_hash": h})
        return h

    @classmethod
    def load(cls, directory: str, device: str | torch.device = "cpu") -> TrajectoryPrior:
        meta = load_json(os.path.join(directory, PRIOR_JSON))
        if meta.get("kind") != "cedge-prior":
            raise ValueError(f"{directory}: not a CEDGE prior (kind={meta.get('kind')!r})")
        where = os.path.join(directory, PRIOR_JSON)
        # config and sizes validated before any tensor is read or any network allocated
        config = config_from_dict(prior_config_from_dict, meta.get("config"), where)
        obs_dim, act_dim = meta_int(meta, "obs_dim", where), meta_int(meta, "act_dim", where)
        tensors = load_tensors(os.path.join(directory, PRIOR_TENSORS))
        if "norm_mean" not in tensors or "norm_std" not in tensors:
            raise ValueError(f"{directory}/{PRIOR_TENSORS}: no normalizer tensors; not a CEDGE prior")
        norm = GaussianNormalizer(tensors["norm_mean"], tensors["norm_std"])
        prior = cls(config, obs_dim, act_dim, norm, meta.get("data_hash", ""), meta.get("steps_trained", 0))
        check_state_dict(prior, tensors, f"{directory}/{PRIOR_TENSORS}")
        prior.load_state_dict(tensors)
        if prior.content_hash() != meta["content_hash"]:
            raise ValueError(f"{directory}: prior content hash {prior.content_hash()} != recorded "
                             f"{meta['content_hash']}; the files were modified or mixed, re-save the prior")
        return prior.to(device).eval()


def prior_loss(prior: TrajectoryPrior, x0: torch.Tensor, generator: torch.Generator | None = None,
               uncond_prob: float | None = None) -> torch.Tensor:
    """Weighted ||D(tau_k, k) - tau_0||^2 over the entries that are not inpainted; x0 (B, H, C) normalized.

    Each entry weighs 1 except the first action, which weighs ``config.action_weight``; the loss is
    divided by the total weight, so with weight 1 it is the plain mean squared error.
    """
    b = x0.shape[0]
    sched = _schedule_cache(prior)
    p = prior.config.uncond_prob if uncond_prob is None else uncond_prob
    k = torch.randint(1, sched.n_timesteps + 1, (b,), generator=generator, device=x0.device)
    noise = torch.randn(x0.shape, generator=generator, device=x0.device)
    cond = torch.rand(b, generator=generator, device=x0.device) >= p
    known, ch = first_state_mask(b, prior.horizon, prior.obs_dim, prior.transition_dim, cond, x0.device)
    xk = torch.where(known, x0, sched.q_sample(x0, k, noise))
    pred = prior.denoise(xk, k.float(), ch).float()
    weight = (~known).float()
    if prior.config.action_weight != 1.0:
        weight = weight * _entry_weights(prior, x0.device)
    return ((pred - x0).pow(2) * weight).sum() / weight.sum()


def _entry_weights(prior: TrajectoryPrior, device: torch.device) -> torch.Tensor:
    w = torch.ones(1, prior.horizon, prior.transition_dim, device=device)
    w[0, 0, prior.obs_dim :] = prior.config.action_weight
    return w


def lr_factor(step: int, total: int, warmup: int, final_ratio: float) -> float:
    """Learning-rate multiplier: linear warm-up over ``warmup`` steps, then cosine to ``final_ratio``."""
    if warmup > 0 and step < warmup:
        return (step + 1) / warmup
    t = (step - warmup) / max(total - warmup, 1)
    return final_ratio + (1 - final_ratio) * 0.5 * (1 + math.cos(math.pi * min(t, 1.0)))


def _schedule_cache(prior: TrajectoryPrior) -> CosineSchedule:
    s = getattr(prior, "_sched", None)
    if s is None or s.betas.device != prior.device:
        s = prior.schedule()
        object.__setattr__(prior, "_sched", s)
    return s


def ema_update(ema: nn.Module, model: nn.Module, decay: float, n: int) -> None:
    """ema <- lerp(ema, model, 1 - d), d = min(decay, (1 + n) / (10 + n)); one fused call per tensor list."""
    d = min(decay, (1 + n) / (10 + n))
    with torch.no_grad():
        torch._foreach_lerp_(list(ema.parameters()), list(model.parameters()), 1 - d)
        buffers = list(ema.buffers())
        if buffers:
            torch._foreach_copy_(buffers, list(model.buffers()))


def normalize_ident(stored: Any, part: str) -> Any:
    """A stored resume identity in today's form; identities of earlier versions held the whole CEDGE
    config as JSON, of which only the ``part`` section (and robot and seed) identify the training."""
    if isinstance(stored, dict) and "config" in stored:
        cfg = json.loads(stored["config"])
        rest = {k: v for k, v in stored.items() if k != "config"}
        return {part: cfg[part], "robot": cfg["robot"], "seed": cfg["seed"], **rest} if part == "prior" else \
            {part: cfg[part], "seed": cfg["seed"], **rest}
    return stored
