"""BOSA (Liu et al., 2024): supported policy and value optimization for off-dynamics offline RL.

Read top to bottom: the config, the two conditional VAEs (a behaviour policy of the mixed data and
an ensemble of target-dynamics models), the learner's losses and update, the run loop (the shared
one) and the export (an SB3 TD3 zip: the policy is deterministic, as TD3-BC's).

Every batch is ``batch_size`` source rows followed by ``batch_size`` target rows. The first
``vae_steps`` updates pre-train the VAEs; every later update is TD3's, with two supports:

    value:   L_Q = mean_mix[ I(min_e log p_e(s'|s,a) > log eps_dyna) (Q_i(s,a) - y)^2 / 2 ] summed over i
                   + conservation_coef (mean_src Q_1(s,a) + mean_src Q_2(s,a)),
             y = r + gamma (1 - d) min_i Q'_i(s', clip(pi'(s') + eps, -1, 1))  (target smoothing)
    policy:  L_pi = -mean Q_1(s, pi(s)) / mean|Q_1| + lambda_policy * mean(-log pi_beta(pi(s) | s))

The dynamics VAEs are frozen after pre-training, so the support mask of a row never changes: it is
computed once for every source and target row when pre-training ends (one IWAE draw per row, from
a generator of its own, so a resumed run computes the same masks) and read from the packed data's
extra last column, instead of evaluating the five VAEs on every batch (about 3 GFLOP per update).

``log pi_beta`` and ``log p_e`` are importance-weighted (IWAE) estimates with ``num_samples``
latent samples and a Gaussian decoder of std sqrt(beta / 4); the policy constraint of the paper
(E[pi_beta(pi(s)|s)] > eps) is its Lagrangian with the fixed multiplier ``lambda_policy``.

Values from ODRL's BOSA config (`config/mujoco/bosa/*.yaml`). Where this differs from ODRL's
implementation: the dynamics VAEs learn from target transitions only (the seed paper's
"estimated target-domain dynamics model"; ODRL trains them on the source + target mixture), and
the dynamics log-likelihood uses the standard normal prior (ODRL's is written with a zero scale).
One Adam optimizer serves both VAEs.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from cedge_agent.learners.offline_rl import LearnerConfig, train_offline
from cedge_agent.learners.td3bc import TD3Family, export_td3, td3_checks

LOSS_NAMES = ("vae_loss", "critic_loss", "actor_loss", "mask_ratio", "neg_log_beta")


@dataclass(frozen=True)
class BOSAConfig(LearnerConfig):
    hidden_dim: int = 256  # actor and critics
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    gamma: float = 0.99
    tau: float = 0.005
    policy_noise: float = 0.2
    noise_clip: float = 0.5
    policy_freq: int = 2
    vae_hidden: int = 750
    vae_lr: float = 1e-3
    vae_beta: float = 0.5  # KL weight of both VAEs; their decoders' std is sqrt(beta / 4)
    ensemble: int = 5  # target-dynamics VAEs
    vae_steps: int = 100_000  # updates that pre-train the VAEs before any value or policy update
    lambda_policy: float = 0.1
    eps_dyna: float = 0.01  # a transition enters the TD loss when min_e p_e(s'|s,a) > eps_dyna
    conservation_coef: float = 0.1
    num_samples: int = 1  # latent samples of the IWAE estimates
    batch_size: int = 128  # per domain: source rows first, then target rows
    max_steps: int = 500_000  # VAE pre-training included, as in ODRL
    reward_scale: float = 1.0
    reward_bias: float = 0.0
    action_clip_eps: float = 1e-5
    obs_std_min: float = 1e-3
    matmul_dtype: str = "float32"  # "bfloat16": autocast matmuls (CPU AMX / GPU); the VAEs dominate the cost
    eval_every: int = 10_000
    eval_episodes: int = 10
    log_every: int = 1_000
    checkpoint_every: int = 50_000
    seed: int = 0

    def checks(self) -> dict[str, bool]:
        return {
            **td3_checks(self), "vae_hidden": 0 < self.vae_hidden <= 8192, "vae_lr": self.vae_lr > 0,
            "vae_beta": self.vae_beta > 0,
            "ensemble": 1 <= self.ensemble <= 64, "vae_steps": 0 <= self.vae_steps < self.max_steps,
            "lambda_policy": self.lambda_policy >= 0, "eps_dyna": self.eps_dyna > 0,
            "conservation_coef": self.conservation_coef >= 0, "num_samples": 1 <= self.num_samples <= 1000,
            "matmul_dtype": self.matmul_dtype in ("float32", "bfloat16"),
        }


# --------------------------------------------------------------------------------------------------
# Conditional VAEs
# --------------------------------------------------------------------------------------------------
class EnsembleMLP(nn.Module):
    """``members`` independent Linear-ReLU-Linear-ReLU-Linear MLPs on (members, B, in) -> (members, B, out)."""

    def __init__(self, in_dim: int, hidden: int, out_dim: int, members: int) -> None:
        super().__init__()
        self.weights, self.biases = nn.ParameterList(), nn.ParameterList()
        for d_in, d_out in ((in_dim, hidden), (hidden, hidden), (hidden, out_dim)):
            bound = 1.0 / math.sqrt(d_in)  # nn.Linear's default init, per member
            self.weights.append(nn.Parameter(torch.empty(members, d_in, d_out).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(torch.empty(members, 1, d_out).uniform_(-bound, bound)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            x = torch.baddbmm(b, x, w)
            if i < len(self.weights) - 1:
                x = torch.relu(x)
        return x


class ConditionalVAE(nn.Module):
    """q(z | c, x) and p(x | c, z) for ``members`` models at once; x the modelled variable (an action
    or a next state), c the condition. Decoder outputs pass through ``out_fn`` (tanh for actions)."""

    def __init__(self, cond_dim: int, x_dim: int, hidden: int, members: int = 1, squash: bool = False) -> None:
        super().__init__()
        self.latent = 2 * x_dim
        self.members, self.squash = members, squash
        self.encoder = EnsembleMLP(cond_dim + x_dim, hidden, 2 * self.latent, members)
        self.decoder = EnsembleMLP(cond_dim + self.latent, hidden, x_dim, members)

    def _tile(self, t: torch.Tensor) -> torch.Tensor:
        return t.unsqueeze(0).expand(self.members, *t.shape)

    def encode(self, c: torch.Tensor, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.encoder(self._tile(torch.cat([c, x], -1)))
        mean, log_std = h.chunk(2, -1)
        return mean, log_std.clamp(-4.0, 15.0).exp()

    def decode(self, c: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """c (B, cond), z (members, B, latent) -> (members, B, x)."""
        out = self.decoder(torch.cat([self._tile(c), z], -1))
        return torch.tanh(out) if self.squash else out

    def loss(self, c: torch.Tensor, x: torch.Tensor, beta: float, generator: torch.Generator) -> torch.Tensor:
        """Reconstruction MSE + beta KL(q(z|c,x) || N(0, I)), averaged over members, rows and dims."""
        mean, std = self.encode(c, x)
        z = mean + std * torch.randn(mean.shape, generator=generator, device=mean.device)
        recon = (self.decode(c, z) - self._tile(x)).square().mean()
        kl = -0.5 * (1 + 2 * std.log() - mean.square() - std.square()).mean()
        return recon + beta * kl

    def log_likelihood(self, c: torch.Tensor, x: torch.Tensor, beta: float, n_samples: int,
                       generator: torch.Generator | None = None) -> torch.Tensor:
        """IWAE estimate of log p(x | c) per member and row, (members, B): logsumexp over L latent
        samples of log p(x|c,z) + log p(z) - log q(z|c,x), minus log L; decoder std sqrt(beta/4)."""
        mean, std = self.encode(c, x)  # (M, B, D)
        noise = torch.randn((n_samples, *mean.shape), generator=generator, device=mean.device)
        z = mean + std * noise  # (L, M, B, D)
        dec = torch.stack([self.decode(c, z[i]) for i in range(n_samples)])  # (L, M, B, x)
        dec_std = math.sqrt(beta / 4.0)
        log_norm = 0.5 * math.log(2 * math.pi)
        log_pxz = (-0.5 * ((x - dec) / dec_std).square() - math.log(dec_std) - log_norm).sum(-1)
        log_pz = (-0.5 * z.square() - log_norm).sum(-1)
        log_qz = (-0.5 * noise.square() - std.log() - log_norm).sum(-1)
        return torch.logsumexp(log_pxz + log_pz - log_qz, 0) - math.log(n_samples)


# --------------------------------------------------------------------------------------------------
# The learner
# --------------------------------------------------------------------------------------------------
class BOSA(TD3Family):
    NAME = "BOSA"
    FORMAT = "cedge-bosa-v3"  # v2: the TD3 family's shared state layout; v3: support masks cached per row
    CONFIG = BOSAConfig
    NETWORKS = (*TD3Family.NETWORKS, "vae_policy", "vae_dyna")
    OPTIMIZERS = (*TD3Family.OPTIMIZERS, "vae_optimizer")
    LOSS_NAMES = LOSS_NAMES
    RNG_OFFSET = 11
    SUPPORT_SEED_OFFSET = 13  # the support masks' own generator: seed + this
    SUPPORT_CHUNK = 4096  # rows per no-grad pass when the masks are cached

    def _build(self) -> None:
        c, o, a = self.config, self.obs_dim, self.act_dim
        self._build_td3()
        self.vae_policy = ConditionalVAE(o, a, c.vae_hidden, squash=True).to(self.device)
        self.vae_dyna = ConditionalVAE(o + a, o, c.vae_hidden, members=c.ensemble).to(self.device)
        self.vae_optimizer = self.adam([*self.vae_policy.parameters(), *self.vae_dyna.parameters()], c.vae_lr)
        self._support_data: torch.Tensor | None = None  # the sampler data whose masks are cached

    # ---- data: the shared layout plus the cached support mask ----------------------------------------
    def pack_transitions(self, data: Mapping[str, np.ndarray]) -> torch.Tensor:
        """The shared packed layout plus one last column: the row's support mask, NaN until
        `prepare` caches it when the dynamics VAEs freeze."""
        packed = super().pack_transitions(data)
        return torch.cat([packed, torch.full((packed.shape[0], 1), float("nan"), device=packed.device)], 1)

    def split(self, batch: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return super().split(batch[:, :-1])

    def prepare(self, sampler) -> None:
        """Once pre-training is over, the support mask of every row of the sampler's data, cached in its
        last column (rows already cached are left alone, so this runs once per run or resume)."""
        data = sampler.data
        if self.step < self.config.vae_steps or self._support_data is data:  # a flag, not a scan of every row
            return
        generator = torch.Generator(device=self.device).manual_seed(self.config.seed + self.SUPPORT_SEED_OFFSET)
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.config.matmul_dtype == "bfloat16"):
            for start in range(0, data.shape[0], self.SUPPORT_CHUNK):
                obs, act, _, _, nxt, _ = self.split(data[start : start + self.SUPPORT_CHUNK])
                data[start : start + self.SUPPORT_CHUNK, -1] = self.support_mask(obs, act, nxt, generator)
        self._support_data = data

    def _rows(self, batch: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        b = self.config.batch_size
        if batch.shape[0] != 2 * b:
            raise ValueError(f"BOSA: a batch is {b} source rows then {b} target rows, got {batch.shape[0]} rows; "
                             "train on [source, target] with the config's batch_size")
        return batch[:b], batch[b:]

    # ---- the losses ---------------------------------------------------------------------------------
    def vae_loss(self, batch: torch.Tensor) -> torch.Tensor:
        """The behaviour VAE on the mixture (s -> a), the dynamics VAEs on target rows ((s, a) -> s')."""
        _, target = self._rows(batch)
        obs, act, _, _, nxt, _ = self.split(batch)
        t_obs, t_act, _, _, t_nxt, _ = self.split(target)
        beta = self.config.vae_beta
        return (self.vae_policy.loss(obs, act, beta, self.rng)
                + self.vae_dyna.loss(torch.cat([t_obs, t_act], -1), t_nxt, beta, self.rng)).float()

    def support_mask(self, obs: torch.Tensor, act: torch.Tensor, nxt: torch.Tensor,
                     generator: torch.Generator | None = None) -> torch.Tensor:
        """1 where every target-dynamics VAE gives s' a likelihood above eps_dyna, else 0 (B,)."""
        c = self.config
        with torch.no_grad():
            ll = self.vae_dyna.log_likelihood(torch.cat([obs, act], -1), nxt, c.vae_beta, c.num_samples,
                                              self.rng if generator is None else generator)
        return (ll.float().min(0).values > math.log(c.eps_dyna)).float()

    def batch_mask(self, batch: torch.Tensor) -> torch.Tensor:
        """The batch's support masks: cached by `prepare`; rows of a batch built by hand get theirs here."""
        mask = batch[:, -1]
        if self._support_data is None and torch.isnan(mask).any():  # no check (no GPU sync) once cached
            obs, act, _, _, nxt, _ = self.split(batch)
            mask = self.support_mask(obs, act, nxt)
        return mask

    def critic_loss(self, batch: torch.Tensor, eps: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        c = self.config
        source, _ = self._rows(batch)
        obs, act, _, rew, nxt, done = self.split(batch)
        with torch.no_grad():
            next_act = (self.actor_target(nxt) + eps).clamp(-1.0, 1.0)
            y = rew + c.gamma * (1.0 - done) * self.q_target(torch.cat((nxt, next_act), 1)).float().min(0).values
        mask = self.batch_mask(batch)
        qs = self.q(torch.cat((obs, act), 1)).float()  # (2, B): source rows first
        td = (0.5 * mask * (qs - y).square()).mean(1).sum()
        conservative = qs[:, : source.shape[0]].mean(1).sum()  # mean_src Q_1 + mean_src Q_2
        return td + c.conservation_coef * conservative, mask.mean()

    def actor_loss(self, batch: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        c = self.config
        obs = batch[:, : self.obs_dim]
        pi = self.actor(obs)
        q1 = self.q(torch.cat((obs, pi), 1))[0].float()
        neg_log_beta = -self.vae_policy.log_likelihood(obs, pi, c.vae_beta, c.num_samples, self.rng)[0].float()
        return -q1.mean() / q1.abs().mean().detach().clamp_min(1e-8) + c.lambda_policy * neg_log_beta.mean(), \
            neg_log_beta.mean().detach()

    # ---- one update ---------------------------------------------------------------------------------
    def update(self, batch: torch.Tensor) -> dict[str, torch.Tensor]:
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.config.matmul_dtype == "bfloat16"):
            return self._update(batch)

    def _update(self, batch: torch.Tensor) -> dict[str, torch.Tensor]:
        c = self.config
        if self.step < c.vae_steps:
            loss = self.vae_loss(batch)
            self.vae_optimizer.zero_grad(set_to_none=True)
            loss.backward()
            self.vae_optimizer.step()
            self._last[0] = loss.detach()
        else:
            if self.vae_policy.encoder.weights[0].requires_grad:  # pre-training is over: no VAE gradients
                self.vae_policy.requires_grad_(False)            # (the actor's still flow through its inputs)
                self.vae_dyna.requires_grad_(False)
            critic, mask_ratio = self.critic_loss(batch, self.smoothing_noise(batch.shape[0]))
            self.critic_optimizer.zero_grad(set_to_none=True)
            critic.backward()
            self.critic_optimizer.step()
            self._last[1], self._last[3] = critic.detach(), mask_ratio
            if (self.step + 1) % c.policy_freq == 0:
                actor, neg_log_beta = self.actor_loss(batch)
                self.actor_optimizer.zero_grad(set_to_none=True)
                actor.backward()  # reaches the critic's grads too; its next step zeroes them
                self.actor_optimizer.step()
                self.soft_update_targets()
                self._last[2], self._last[4] = actor.detach(), neg_log_beta
        self.step += 1
        return self.losses_dict()


def train_bosa(datasets: Sequence[Mapping[str, np.ndarray]], run_dir: str | os.PathLike,
               config: BOSAConfig = BOSAConfig(), **kwargs: Any) -> BOSA:
    """Train BOSA on ``[source, target]`` (each ``config.batch_size`` rows per batch); the keyword
    arguments are `cedge_agent.learners.offline_rl.train_offline`'s. The policy goes to an SB3 TD3 zip."""
    if len(datasets) != 2:
        raise ValueError(f"train_bosa: pass [source, target] datasets, got {len(datasets)}")
    if kwargs.get("batch_sizes") not in (None, [config.batch_size] * 2):
        raise ValueError("train_bosa: both domains take config.batch_size rows; do not pass other batch_sizes")
    return train_offline(BOSA, datasets, run_dir, config, loss_names=LOSS_NAMES, export_fn=export_td3, **kwargs)
