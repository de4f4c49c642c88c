"""The three per-target energies and their training.

Every energy maps a batch of NORMALIZED segments x (B, H, obs+act) (observations normalized by the
prior's normalizer, actions in env scale) and a float noise level k ((B,) or (1,)) to per-sample
energies (B,); lower is better. Guidance uses h = -grad_x E.

- Domain E1(tau) = sum_{t<H-1} [log p(src|s,a,s') - log p(trg|s,a,s') - log p(src|s,a) + log p(trg|s,a)]
  with s' = s_{t+1} of the segment (the last step has no successor inside the segment). Each
  classifier emits one logit z = log p(trg|.) - log p(src|.), so E1 = sum_t (z_sa - z_sas).
  The two classifiers are trained separately by binary cross-entropy, 64 source + 64 target
  transitions; with ``domain_noise`` on every transition of 64 + 64 segments noised to k ~ U{0..T},
  with k / T as an input, so E1(tau_k, k) is a classifier of noised segments (classifier guidance).
- Return E2(tau, k) = -J(tau): a half U-Net regressing the discounted segment return
  sum_{t<H} gamma^t r_t (or, with ``return_target="rtg"``, the discounted return-to-go from the
  segment's first step to its episode's end) from the noised segment tau_k and k. Trained on
  32 source + 32 target segments per step, k ~ U{0..T} (k = 0 clean), first state inpainted as in
  sampling; the target is standardized and E2 is reported back in reward units.
- Dynamics E4(tau) = sum_{t<H-1} ||(s_{t+1} - f(s_t, a_t)) / sigma||^2 / 2 (only with
  ``EnergyConfig.dynamics``): f is a target dynamics model trained on source and target
  transitions with the domain as an input (read at "target"; with ``dynamics_target_batch_size=0``
  a source model, read at "source"), sigma its per-dimension residual RMS on the rows of that head. Unlike E1 (a density ratio, blind to the prior's own physics error) it
  scores how well a segment obeys the target physics as the data show it; guidance uses it through
  GuidanceConfig.dynamics_pull.
- Policy E3(tau) = sign * sum_t log pi(a_t|s_t): a Gaussian behaviour policy fitted to source (s, a)
  by maximum likelihood. The paper's E3 has sign +1 (guidance compensates the source policy's
  action preferences); -1 pulls guidance toward behaviour-like actions
  (GuidanceConfig.policy_energy).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Mapping

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from tqdm.auto import tqdm

from cedge_agent.checkpoints import (
    CsvLog,
    check_state_dict,
    config_from_dict,
    hash_tensors,
    load_json,
    load_tensors,
    load_training_state,
    meta_int,
    save_json,
    save_tensors,
    save_training_state,
)
from cedge_agent.config import CEDGEConfig, EnergyConfig, energy_dict
from cedge_agent.models.data import SegmentDataset
from cedge_agent.models.diffusion import TrajectoryPrior, first_state_mask, lr_factor, normalize_ident
from cedge_agent.models.nets import GaussianPolicy, HalfUnet, mlp
from cedge_agent.runtime.devices import canonical_device, restore_generator
from cedge_agent.runtime.precision import warn_if_emulated

ENERGY_JSON, ENERGY_TENSORS = "energies.json", "energies.safetensors"
# the dynamics model's own schedule (with energy.dynamics_lr): warm-up steps, then cosine to this share of the lr
DYNAMICS_WARMUP, DYNAMICS_LR_FINAL = 200, 0.02


class DomainEnergy(nn.Module):
    """Two source-vs-target classifiers on (s, a, s') and (s, a); logits are log p(trg)/p(src).

    With ``n_timesteps`` > 0 they are noise-conditional: both take the noise level k / T as one more
    input (trained on noised segments, `noised_domain_loss`); with 0 the level is ignored."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 256, n_timesteps: int = 0) -> None:
        super().__init__()
        self.obs_dim, self.n_timesteps = obs_dim, int(n_timesteps)
        extra = 1 if self.n_timesteps else 0
        self.clf_sas = mlp(2 * obs_dim + act_dim + extra, hidden, 1)
        self.clf_sa = mlp(obs_dim + act_dim + extra, hidden, 1)

    def logits(self, s: torch.Tensor, a: torch.Tensor, s2: torch.Tensor,
               level: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(..., obs), (..., act), (..., obs) [, the level k broadcastable to (..., 1)] -> z_sas (...), z_sa (...)."""
        sa = torch.cat([s, a], -1)
        sas = torch.cat([sa, s2], -1)
        if self.n_timesteps:
            lv = torch.zeros(()) if level is None else level
            lv = (lv.to(sa.device, sa.dtype) / self.n_timesteps).expand(*sa.shape[:-1], 1)
            sa, sas = torch.cat([sa, lv], -1), torch.cat([sas, lv], -1)
        return self.clf_sas(sas).squeeze(-1), self.clf_sa(sa).squeeze(-1)

    def forward(self, x: torch.Tensor, k: torch.Tensor | None = None) -> torch.Tensor:
        od = self.obs_dim
        level = None if k is None else k.float().reshape(-1, 1, 1)  # (B or 1, 1, 1) over (B, H-1, .)
        z_sas, z_sa = self.logits(x[:, :-1, :od], x[:, :-1, od:], x[:, 1:, :od], level)
        return (z_sa - z_sas).float().sum(-1)

    def loss(self, src: tuple[torch.Tensor, ...], trg: tuple[torch.Tensor, ...]) -> torch.Tensor:
        s = torch.cat([src[0], trg[0]]), torch.cat([src[1], trg[1]]), torch.cat([src[2], trg[2]])
        dev = s[0].device  # labels made on the device: no host-to-device copy per step
        y = torch.cat([torch.zeros(len(src[0]), device=dev), torch.ones(len(trg[0]), device=dev)])
        z_sas, z_sa = self.logits(*s)
        return F.binary_cross_entropy_with_logits(z_sas, y) + F.binary_cross_entropy_with_logits(z_sa, y)


class ReturnEnergy(nn.Module):
    """E2(x, k) = -J_hat(x, k) in reward units; J_hat is a half U-Net on standardized targets."""

    def __init__(self, horizon: int, transition_dim: int, channels: tuple[int, ...], time_dim: int,
                 kernel: int, n_groups: int, n_timesteps: int) -> None:
        super().__init__()
        self.net = HalfUnet(horizon, transition_dim, channels, time_dim, kernel, n_groups, n_timesteps)
        self.register_buffer("ret_mean", torch.zeros(()))
        self.register_buffer("ret_std", torch.ones(()))

    def predict_return(self, x: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        return self.net(x, k).float() * self.ret_std + self.ret_mean

    def forward(self, x: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        return -self.predict_return(x, k)


class PolicyEnergy(nn.Module):
    """E3(x) = sign * sum_t log pi(a_t | s_t) with a Gaussian behaviour policy.

    ``state_grad=False`` stops the gradient at the states, so guidance by E3 moves actions only
    (toward behaviour-like actions in the current states); see GuidanceConfig.policy_state_grad.
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 256, min_log_std: float = -5.0,
                 max_log_std: float = 2.0) -> None:
        super().__init__()
        self.obs_dim = obs_dim
        self.policy = GaussianPolicy(obs_dim, act_dim, hidden, min_log_std, max_log_std)

    def forward(self, x: torch.Tensor, k: torch.Tensor | None = None, state_grad: bool = True,
                sign: float = -1.0) -> torch.Tensor:
        """``sign`` * sum_t log pi(a_t | s_t): -1 (the default) pulls guidance toward the behaviour
        policy's actions, +1 (the paper's E3) pushes it away from them."""
        s = x[..., : self.obs_dim]
        return sign * self.policy.log_prob(s if state_grad else s.detach(), x[..., self.obs_dim :]).float().sum(-1)


class TargetDynamics(nn.Module):
    """s'_d = s + delta_mean + delta_std * g(s, a, d) on normalized states, d = 0 (source) or 1 (target).

    With ``standardize``, ``delta_mean``/``delta_std`` (obs,) standardize the one-step change s' - s
    (fitted on the source transitions when training starts), so every dimension is learned at its
    own scale; without, they stay 0 / 1 and g's output is in state units. ``head`` is the world E4 and the
    pull read: 1 (target) when target transitions train the model, else 0 (a source model standing
    in for the target's). ``sigma`` (obs,) is the RMS of that head's residuals, an exponential
    average over training batches, so E4 is a Gaussian negative log-likelihood up to a constant."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 512, head: float = 1.0,
                 standardize: bool = False) -> None:
        super().__init__()
        self.obs_dim = obs_dim
        self.head = float(head)
        self.net = mlp(obs_dim + act_dim + 1, hidden, obs_dim, n_hidden=3)
        self.register_buffer("sigma", torch.ones(obs_dim))
        # saved only when standardizing, so the weights (and hashes) of models made before are unchanged
        self.register_buffer("delta_mean", torch.zeros(obs_dim), persistent=standardize)
        self.register_buffer("delta_std", torch.ones(obs_dim), persistent=standardize)

    def fit_delta(self, s: torch.Tensor, s_next: torch.Tensor) -> None:
        """Standardize the one-step change by these transitions' mean and std."""
        d = (s_next - s).float()
        self.delta_mean.copy_(d.mean(0))
        self.delta_std.copy_(d.std(0).clamp_min(1e-6))

    def predict(self, s: torch.Tensor, a: torch.Tensor, domain: float | None = None) -> torch.Tensor:
        """(..., obs), (..., act) -> next states (..., obs) in the world ``domain`` (1 target, 0
        source; default: the model's head)."""
        dom = self.head if domain is None else float(domain)
        d = torch.full((*s.shape[:-1], 1), dom, device=s.device, dtype=s.dtype)
        g = self.net(torch.cat([s, a, d], -1)).float()
        return (s.float() + self.delta_mean + self.delta_std * g).to(s.dtype)

    def residual(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, H, obs+act) -> s_{t+1} - f(s_t, a_t) (B, H-1, obs), the model held fixed (no gradient
        through its inputs)."""
        od = self.obs_dim
        with torch.no_grad():
            pred = self.predict(x[:, :-1, :od], x[:, :-1, od:])
        return x[:, 1:, :od] - pred

    def forward(self, x: torch.Tensor, k: torch.Tensor | None = None) -> torch.Tensor:
        return 0.5 * (self.residual(x).float() / self.sigma).pow(2).sum((1, 2))

    def loss(self, src: tuple[torch.Tensor, ...], trg: tuple[torch.Tensor, ...] | None) -> torch.Tensor:
        """Standardized next-state MSE on source (d = 0) and target (d = 1) transitions (``trg``
        None: source only); updates sigma from the head's rows."""
        def residuals(rows, domain):
            return self.predict(rows[0], rows[1], domain).float() - rows[2].float()

        r_src = residuals(src, 0.0)
        loss = (r_src / self.delta_std).pow(2).mean()
        r_head = r_src
        if trg is not None:
            r_head = residuals(trg, 1.0)
            loss = loss + (r_head / self.delta_std).pow(2).mean()
        with torch.no_grad():
            self.sigma.mul_(0.99).add_(0.01 * r_head.pow(2).mean(0).sqrt().clamp_min(1e-4))
        return loss


class EnergySet(nn.Module):
    """The three energies of one target world, tied to the prior they were trained against."""

    def __init__(self, config: EnergyConfig, prior: TrajectoryPrior, source_hash: str = "", target_hash: str = "",
                 task: str = "", steps_trained: int = 0) -> None:
        super().__init__()
        if prior.horizon < 2:
            raise ValueError("the domain energy needs segments of at least 2 steps (horizon >= 2)")
        pc = prior.config
        self.config = config
        self.obs_dim, self.act_dim, self.horizon = prior.obs_dim, prior.act_dim, prior.horizon
        self.prior_hash, self.source_hash, self.target_hash = prior.content_hash(), source_hash, target_hash
        self.task, self.steps_trained = task, int(steps_trained)
        self.domain = DomainEnergy(self.obs_dim, self.act_dim, config.hidden,
                                   n_timesteps=pc.n_timesteps if config.domain_noise else 0)
        rb = pc.base_channels if config.return_base_channels is None else config.return_base_channels
        if rb < 1 or any(ch % pc.n_groups for ch in pc.channels_from(rb)):
            raise ValueError(f"energy.return_base_channels={rb}: widths {pc.channels_from(rb)} must be positive "
                             f"multiples of the GroupNorm groups {pc.n_groups}; pick a multiple of {pc.n_groups}")
        self.ret = ReturnEnergy(pc.horizon, prior.transition_dim, pc.channels_from(rb), pc.time_emb_dim,
                                config.return_kernel_size, pc.n_groups, pc.n_timesteps)
        self.policy = PolicyEnergy(self.obs_dim, self.act_dim, config.hidden, config.policy_min_log_std,
                                   config.policy_max_log_std)
        self.dynamics = (TargetDynamics(self.obs_dim, self.act_dim, config.dynamics_hidden,
                                        head=0.0 if config.dynamics_target_batch_size == 0 else 1.0,
                                        standardize=config.dynamics_standardize)
                         if config.dynamics else None)
        self._prior_cfg = dataclasses.asdict(pc)

    def metadata(self) -> dict:
        cfg = energy_dict(self.config)  # later fields at their defaults omitted: older artifacts' hashes still match
        return {"kind": "cedge-energies", "config": cfg, "prior_hash": self.prior_hash,
                "prior_config": self._prior_cfg, "obs_dim": self.obs_dim, "act_dim": self.act_dim,
                "source_hash": self.source_hash, "target_hash": self.target_hash, "task": self.task,
                "steps_trained": self.steps_trained}

    def content_hash(self) -> str:
        meta = self.metadata()
        meta.pop("steps_trained")
        return hash_tensors(dict(self.state_dict()), extra=meta)

    def check_prior(self, prior: TrajectoryPrior) -> None:
        """Refuse a prior other than the one these energies were trained against."""
        if prior.obs_dim != self.obs_dim or prior.act_dim != self.act_dim:
            raise ValueError(f"energies are for obs_dim={self.obs_dim}, act_dim={self.act_dim} but the prior has "
                             f"obs_dim={prior.obs_dim}, act_dim={prior.act_dim}: they belong to another robot/task")
        h = prior.content_hash()
        if h != self.prior_hash:
            raise ValueError(f"energies were trained against prior {self.prior_hash}, not against this prior {h}; "
                             "retrain the energies with this prior (train_energies) or load the matching prior")

    def save(self, directory: str) -> str:
        os.makedirs(directory, exist_ok=True)
        h = self.content_hash()
        save_tensors(os.path.join(directory, ENERGY_TENSORS), dict(self.state_dict()))
        save_json(os.path.join(directory, ENERGY_JSON), {**self.metadata(), "content_hash": h})
        return h

    @classmethod
    def load(cls, directory: str, prior: TrajectoryPrior, device: str | torch.device = "cpu") -> EnergySet:
        """Load energies and check they were trained against ``prior`` (content hash and sizes)."""
        meta = load_json(os.path.join(directory, ENERGY_JSON))
        if meta.get("kind") != "cedge-energies":
            raise ValueError(f"{directory}: not a CEDGE energy set (kind={meta.get('kind')!r})")
        where = os.path.join(directory, ENERGY_JSON)
        config = config_from_dict(EnergyConfig, meta.get("config"), where)
        if meta_int(meta, "obs_dim", where) != prior.obs_dim or meta_int(meta, "act_dim", where) != prior.act_dim:
            raise ValueError(f"{directory}: energies are for obs_dim={meta['obs_dim']}, act_dim={meta['act_dim']} "
                             f"but the prior has obs_dim={prior.obs_dim}, act_dim={prior.act_dim}")
        if meta.get("prior_hash") != prior.content_hash():
            raise ValueError(f"{directory}: energies were trained against prior {meta['prior_hash']}, "
                             f"not against the given prior {prior.content_hash()}; load the matching prior or retrain")
        es = cls(config, prior, meta.get("source_hash", ""), meta.get("target_hash", ""),
                 meta.get("task", ""), meta.get("steps_trained", 0))
        tensors = load_tensors(os.path.join(directory, ENERGY_TENSORS))
        check_state_dict(es, tensors, f"{directory}/{ENERGY_TENSORS}")
        es.load_state_dict(tensors)
        if es.content_hash() != meta["content_hash"]:
            raise ValueError(f"{directory}: energy content hash mismatch; the files were modified or mixed")
        return es.to(device).eval()


def noised_domain_loss(energies: EnergySet, prior: TrajectoryPrior, src_x0: torch.Tensor, trg_x0: torch.Tensor,
                       generator: torch.Generator | None = None) -> torch.Tensor:
    """Both classifiers' cross-entropy on every transition of source and target segments noised to
    k ~ U{0..T} (k = 0 clean), the first state inpainted as sampling does (with prob 1 - uncond_prob)."""
    sched = getattr(energies, "_sched", None) or prior.schedule()  # train_energies caches it
    x0 = torch.cat([src_x0, trg_x0])
    b, dev = x0.shape[0], x0.device
    k = torch.randint(0, sched.n_timesteps + 1, (b,), generator=generator, device=dev)
    noise = torch.randn(x0.shape, generator=generator, device=dev)
    cond = torch.rand(b, generator=generator, device=dev) >= prior.config.uncond_prob
    known, _ = first_state_mask(b, prior.horizon, prior.obs_dim, prior.transition_dim, cond, dev)
    xk = torch.where(known, x0, sched.q_sample(x0, k, noise))
    od = prior.obs_dim
    z_sas, z_sa = energies.domain.logits(xk[:, :-1, :od], xk[:, :-1, od:], xk[:, 1:, :od], k.float().reshape(-1, 1, 1))
    y = torch.cat([torch.zeros(len(src_x0), device=dev), torch.ones(len(trg_x0), device=dev)])[:, None].expand_as(z_sas)
    return F.binary_cross_entropy_with_logits(z_sas, y) + F.binary_cross_entropy_with_logits(z_sa, y)


def return_loss(energies: EnergySet, prior: TrajectoryPrior, x0: torch.Tensor, target: torch.Tensor,
                generator: torch.Generator | None = None) -> torch.Tensor:
    """MSE of the standardized return regression on segments noised to k ~ U{0..T}."""
    sched = prior.schedule() if not hasattr(energies, "_sched") else energies._sched
    b = x0.shape[0]
    k = torch.randint(0, sched.n_timesteps + 1, (b,), generator=generator, device=x0.device)
    noise = torch.randn(x0.shape, generator=generator, device=x0.device)
    cond = torch.rand(b, generator=generator, device=x0.device) >= prior.config.uncond_prob
    known, _ = first_state_mask(b, prior.horizon, prior.obs_dim, prior.transition_dim, cond, x0.device)
    xk = torch.where(known, x0, sched.q_sample(x0, k, noise))
    r = energies.ret
    return F.mse_loss(r.net(xk, k.float()), (target - r.ret_mean) / r.ret_std)


def return_target_of(config: EnergyConfig):
    """The return energy's regression target of a SegmentDataset: segment return or return-to-go."""
    return (lambda d: d.seg_return) if config.return_target == "segment" else (lambda d: d.rtg)


def energy_losses(es: EnergySet, prior: TrajectoryPrior, src: SegmentDataset, trg: SegmentDataset, key,
                  batch: int, generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One batch's domain, return and policy losses (fp32 scalars): ``batch`` source + ``batch``
    target transitions (or segments, with ``domain_noise``) for the classifiers, batch / 2 + batch / 2
    segments for the return energy (``batch`` drawn from D_src u D_trg with ``return_batches="union"``) (target: ``key(dataset)``), ``batch`` source (s, a) for the policy."""
    if es.config.domain_noise:
        l_dom = noised_domain_loss(es, prior, src.segments(src.sample_segment_idx(batch, generator)),
                                   trg.segments(trg.sample_segment_idx(batch, generator)), generator)
    else:
        l_dom = es.domain.loss(src.sample_transitions(batch, generator), trg.sample_transitions(batch, generator))
    if es.config.return_batches == "union":  # uniform over D_src u D_trg; both gathers, then a pick: no host sync
        idx = torch.randint(len(src) + len(trg), (batch,), generator=generator, device=src.device)
        from_src = idx < len(src)
        i_s, i_t = idx.clamp(max=len(src) - 1), (idx - len(src)).clamp(min=0)
        x0 = torch.where(from_src[:, None, None], src.segments(i_s), trg.segments(i_t))
        y = torch.where(from_src, key(src)[i_s], key(trg)[i_t])
    else:
        i_s, i_t = src.sample_segment_idx(batch // 2, generator), trg.sample_segment_idx(batch - batch // 2, generator)
        x0 = torch.cat([src.segments(i_s), trg.segments(i_t)])
        y = torch.cat([key(src)[i_s], key(trg)[i_t]])
    l_ret = return_loss(es, prior, x0, y, generator)
    s, a, _ = src.sample_transitions(batch, generator)
    l_pol = -es.policy.policy.log_prob(s, a).float().mean()
    return l_dom.float(), l_ret.float(), l_pol


@torch.no_grad()
def validation_losses(es: EnergySet, prior: TrajectoryPrior, source: SegmentDataset, target: SegmentDataset,
                      n: int = 4096, seed: int = 0) -> dict[str, float]:
    """The training losses on held-out data, in float32 with a fixed generator, so two training
    recipes can be compared on the same draws: domain (the two classifiers' summed BCE on ``n``
    source + ``n`` target rows), return (standardized MSE on n / 2 + n / 2 noised segments), policy
    (NLL of ``n`` source actions) and, with a dynamics model, dynamics (the next-state MSE of its
    head in normalized-state units, on ``n`` target transitions; on source ones for a source model)."""
    was_training = es.training
    es.eval()
    gen = torch.Generator(device=source.device)
    gen.manual_seed(seed)
    key = return_target_of(es.config)
    l_dom, l_ret, l_pol = energy_losses(es, prior, source, target, key, n, gen)
    out = {"domain": float(l_dom), "return": float(l_ret), "policy": float(l_pol)}
    if es.dynamics is not None:
        source_head = es.config.dynamics_target_batch_size == 0
        s, a, s2 = (source if source_head else target).sample_transitions(n, gen)
        # in normalized-state units, not the training loss's (which divides by delta_std when
        # standardized), so models of either parametrization compare
        out["dynamics"] = float((es.dynamics.predict(s, a, 0.0 if source_head else 1.0).float() - s2).pow(2).mean())
    es.train(was_training)
    return out


def train_energies(
    source: SegmentDataset | Mapping[str, np.ndarray],
    target: SegmentDataset | Mapping[str, np.ndarray],
    prior: TrajectoryPrior | str,
    config: CEDGEConfig,
    run_dir: str,
    device: str | torch.device = "cpu",
    steps: int | None = None,
    resume: bool = True,
    progress: bool = True,
    task: str = "",
) -> EnergySet:
    """Train the domain, return and policy energies of one target against ``prior``.

    ``source``/``target``: D4RL-layout dicts or SegmentDatasets normalized with the prior's
    normalizer. ``prior``: a TrajectoryPrior or the directory it was saved to. ``steps`` overrides
    ``config.energy.steps``. All three energies take one optimizer step per training step.
    With ``energy.dynamics`` the target dynamics model trains alongside (its own batches).
    Writes ``run_dir/energies_train.csv`` (step, domain_loss, return_loss, policy_nll[, dynamics_mse]),
    a resumable checkpoint ``run_dir/energies_ckpt.pt`` and the artifact ``run_dir/energies``.
    """
    torch.set_flush_denormal(True)  # weight decay leaves many weights denormal; on CPU they cost ~10x per matmul
    ec = config.energy
    device = canonical_device(device)
    if isinstance(prior, str):
        prior = TrajectoryPrior.load(prior, device)
    prior = prior.to(device).eval()
    H = prior.horizon
    datasets = []
    for d, name in ((source, "source dataset"), (target, "target dataset")):
        if not isinstance(d, SegmentDataset):
            d = SegmentDataset(d, H, prior.normalizer, ec.gamma, device, name)
        if d.horizon != H or d.obs_dim != prior.obs_dim or d.act_dim != prior.act_dim:
            raise ValueError(f"{name}: segments (H={d.horizon}, obs={d.obs_dim}, act={d.act_dim}) do not match the "
                             f"prior (H={H}, obs={prior.obs_dim}, act={prior.act_dim})")
        if not (torch.equal(d.normalizer.mean.cpu(), prior.norm_mean.cpu()) and torch.equal(d.normalizer.std.cpu(), prior.norm_std.cpu())):
            raise ValueError(f"{name}: was normalized with another normalizer; build it with normalizer=prior.normalizer")
        datasets.append(d)
    src, trg = datasets
    total = int(ec.steps if steps is None else steps)
    # the dynamics model's own step count, scaled with ``steps`` when that overrides the config's
    dyn_total = total if ec.dynamics_steps is None else max(1, round(ec.dynamics_steps * total / ec.steps))
    n_loop = max(total, dyn_total) if ec.dynamics else total
    os.makedirs(run_dir, exist_ok=True)
    save_json(os.path.join(run_dir, "config.json"), config.to_dict())
    torch.manual_seed(config.seed + 1)
    es = EnergySet(ec, prior, src.content_hash, trg.content_hash, task).to(device)
    es._sched = prior.schedule()
    key = return_target_of(ec)
    all_ret = torch.cat([key(src), key(trg)])
    es.ret.ret_mean.fill_(float(all_ret.mean()))
    es.ret.ret_std.fill_(float(all_ret.std().clamp_min(1e-6)))
    if es.dynamics is not None and ec.dynamics_standardize:
        es.dynamics.fit_delta(src.obs, src.next_obs)
    dyn_group = es.dynamics is not None and ec.dynamics_lr is not None
    tb = ec.dynamics_batch_size if ec.dynamics_target_batch_size is None else ec.dynamics_target_batch_size
    # fused Adam: one kernel over the ~120 parameter tensors, several times faster than the
    # per-tensor loop; the same update up to rounding
    fused = {"fused": True} if device.type in ("cpu", "cuda") else {}
    if dyn_group:  # its own learning rate, no weight decay, warm-up + cosine: a regression trained to precision
        dyn_ids = {id(p) for p in es.dynamics.parameters()}
        opt = torch.optim.Adam([
            {"params": [p for p in es.parameters() if id(p) not in dyn_ids]},
            {"params": list(es.dynamics.parameters()), "lr": ec.dynamics_lr, "weight_decay": 0.0},
        ], lr=ec.lr, weight_decay=ec.weight_decay, **fused)
    else:
        opt = torch.optim.Adam(es.parameters(), lr=ec.lr, weight_decay=ec.weight_decay, **fused)
    gen = torch.Generator(device=device)
    gen.manual_seed(config.seed + 1)
    ckpt_path = os.path.join(run_dir, "energies_ckpt.pt")
    # the energies' own config, the prior and the data; not the guidance settings, so every method
    # and ablation on this target can resume the same training
    ident = {"energy": json.loads(json.dumps(config.to_dict()["energy"])), "seed": config.seed,
             "prior_hash": es.prior_hash, "source_hash": src.content_hash, "target_hash": trg.content_hash, "total": total}
    start = 0
    if resume and os.path.isfile(ckpt_path):
        st = load_training_state(ckpt_path, device)
        if normalize_ident(st.get("ident"), "energy") != ident:
            raise ValueError(f"{ckpt_path}: this checkpoint is of another energy config, prior, dataset or step "
                             "budget; delete the file to train these energies from the start")
        es.load_state_dict(st["model"])
        opt.load_state_dict(st["opt"])
        restore_generator(gen, st["gen"], config.seed + int(st["step"]), ckpt_path)
        start = int(st["step"])
    fields = ["step", "domain_loss", "return_loss", "policy_nll"] + (["dynamics_mse"] if ec.dynamics else [])
    log = CsvLog(os.path.join(run_dir, "energies_train.csv"), fields, resume_step=start, tag="energies")
    es.train()
    acc = torch.zeros(4, device=device)
    n_energy = n_dyn = 0  # steps each part trained since the last log row
    bs = ec.batch_size
    bar = tqdm(range(start, n_loop), initial=start, total=n_loop, desc="energies", disable=not progress)
    warn_if_emulated(ec.dtype, device, "energy training")
    if ec.dynamics:
        warn_if_emulated(ec.dynamics_dtype, device, "dynamics model training")
    autocast = torch.autocast(device.type, torch.bfloat16, enabled=ec.dtype == "bfloat16")
    zero = torch.zeros((), device=device)
    for step in bar:
        loss = zero
        l_dom = l_ret = l_pol = l_dyn = zero
        if step < total:
            if ec.warmup_steps is not None:
                opt.param_groups[0]["lr"] = ec.lr * lr_factor(step, total, ec.warmup_steps, ec.lr_final_ratio)
            with autocast:
                l_dom, l_ret, l_pol = energy_losses(es, prior, src, trg, key, bs, gen)
            loss = l_dom + l_ret + l_pol
        if es.dynamics is not None and step < dyn_total:
            if dyn_group:
                opt.param_groups[1]["lr"] = ec.dynamics_lr * lr_factor(step, dyn_total, DYNAMICS_WARMUP, DYNAMICS_LR_FINAL)
            with torch.autocast(device.type, torch.bfloat16, enabled=ec.dynamics_dtype == "bfloat16"):
                l_dyn = es.dynamics.loss(src.sample_transitions(ec.dynamics_batch_size, gen),
                                         trg.sample_transitions(tb, gen) if tb > 0 else None)
            loss = loss + l_dyn
        opt.zero_grad(set_to_none=True)  # a part past its step count has no gradient: Adam leaves it alone
        loss.backward()
        opt.step()
        acc += torch.stack([l_dom.detach(), l_ret.detach(), l_pol.detach(), l_dyn.detach()])
        n_energy += step < total
        n_dyn += es.dynamics is not None and step < dyn_total
        done = step + 1
        if done % ec.log_every == 0 or done == n_loop:
            counts = [n_energy] * 3 + [n_dyn]
            v = (acc / torch.tensor(counts, dtype=acc.dtype, device=device).clamp_min(1)).tolist()  # host sync only here
            if not all(math.isfinite(x) for x in v):  # stop before NaN weights reach a checkpoint or the cache
                raise FloatingPointError(f"energy training: losses (domain, return, policy, dynamics) are {v} by step "
                                         f"{done}; lower cedge.energy.lr (now {ec.lr:g})")
            text = [f"{x:.6f}" if n else "" for x, n in zip(v, counts)]  # a part done training: empty cell
            row = {"dynamics_mse": text[3]} if ec.dynamics else {}
            log.write(step=done, domain_loss=text[0], return_loss=text[1], policy_nll=text[2], **row)
            shown = zip(("dom", "ret", "pol", "dyn"), (".3f", ".3f", ".3f", ".4f"), v, counts)
            bar.set_postfix({k: format(x, fmt) for k, fmt, x, n in shown if n and (k != "dyn" or ec.dynamics)})
            acc.zero_()
            n_energy = n_dyn = 0
        if done % ec.ckpt_every == 0 or done == n_loop:
            save_training_state(ckpt_path, {"ident": ident, "step": done, "model": es.state_dict(),
                                            "opt": opt.state_dict(), "gen": gen.get_state()})
    log.close()
    es.steps_trained = total
    es.save(os.path.join(run_dir, "energies"))
    return es.eval()
