"""MOBODY (Guo et al., 2026): model-based off-dynamics offline RL, in its simplest reading.

Read top to bottom: the config; the dynamics model (a shared state encoder phi_E and transition
model phi_T, separate source and target action encoders psi_src / psi_trg); the learner (model
training, model rollouts in the target dynamics, TD3 on DARA-regularized source data + target data
+ rollouts, and the target-Q-weighted behaviour cloning term); the run loop (the shared one); the
export (an SB3 TD3 zip: the policy is deterministic).

    model:    s'_d = phi_T(phi_E(s) + psi_d(phi_E(s), a)),   d in {src, trg}; with it a reward head
              r_d on the same latent; trained by MSE on source rows (d = src) and target rows (d = trg).
    rollouts: every ``rollout_every`` updates, ``rollout_starts`` target states roll ``rollout_horizon``
              steps through the target model with the current policy plus N(0, rollout_noise^2),
              terminals by the task's health rule; they fill a FIFO buffer of ``rollout_buffer`` rows.
    critic:   TD3's (target smoothing, twin critics) on source rows (rewards already DARA-augmented
              by the pipeline: r - eta clip(Delta)), target rows and rollout rows.
    actor:    -lambda mean Q_1(s, pi(s)) + bc_weight * mean_trg w_i ||pi(s_i) - a_i||^2,
              lambda = alpha / mean|Q_1|, w = B softmax(z_i / q_temperature) over the target rows,
              z the batch-standardized Q_1(s_i, a_i): behaviour cloning toward the target actions
              with high target Q. (With raw Q, a few hundred in locomotion, the softmax puts all
              weight on one row and the BC term vanishes.)

Where the papers leave details open (written down here): the model is deterministic (no
ensemble, no uncertainty penalty); the rewards of rollouts come from the model's target reward
head; rollouts start from target states only; the first ``model_steps`` updates train the model
alone; batches hold ``batch_size`` source + ``batch_size`` target + ``batch_size`` rollout rows.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from cedge_agent.learners.offline_rl import LearnerConfig, mlp, train_offline
from cedge_agent.learners.td3bc import TD3Family, export_td3, td3_checks
from cedge_agent.sampling.synthetic import terminal_rule

LOSS_NAMES = ("model_loss", "critic_loss", "actor_loss", "bc_loss", "rollout_rows")


@dataclass(frozen=True)
class MOBODYConfig(LearnerConfig):
    hidden_dim: int = 256
    latent_dim: int = 256
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    model_lr: float = 1e-3
    gamma: float = 0.99
    tau: float = 0.005
    policy_noise: float = 0.2
    noise_clip: float = 0.5
    policy_freq: int = 2
    alpha: float = 2.5
    bc_weight: float = 1.0
    q_temperature: float = 1.0
    model_steps: int = 50_000  # updates that train the dynamics model alone
    rollout_every: int = 1_000
    rollout_starts: int = 1_000
    rollout_horizon: int = 3
    rollout_noise: float = 0.1
    rollout_buffer: int = 100_000
    # Safeguards against a critic that exploits the model (without them a deterministic model's
    # critic diverges as rollouts accumulate):
    # a rollout ends where the model leaves the data's box (per normalized dimension, the data's
    # range widened by support_margin of it on each side; < 0: no check); model rewards are clipped
    # to the data's range and TD targets to [r_min, r_max] / (1 - gamma) (clip_targets).
    support_margin: float = 0.1
    clip_targets: bool = True
    task: str = ""  # the target task, for its health rule (terminals of rollouts)
    batch_size: int = 256  # per part: source, target, rollouts
    max_steps: int = 500_000
    reward_scale: float = 1.0
    reward_bias: float = 0.0
    action_clip_eps: float = 1e-5
    obs_std_min: float = 1e-3
    matmul_dtype: str = "float32"  # "bfloat16": autocast matmuls (CPU AMX / GPU)
    eval_every: int = 10_000
    eval_episodes: int = 10
    log_every: int = 1_000
    checkpoint_every: int = 50_000
    seed: int = 0

    def checks(self) -> dict[str, bool]:
        return {
            **td3_checks(self), "support_margin": self.support_margin <= 10, "matmul_dtype": self.matmul_dtype in ("float32", "bfloat16"), "latent_dim": 0 < self.latent_dim <= 8192, "model_lr": self.model_lr > 0,
            "alpha": self.alpha >= 0,
            "bc_weight": self.bc_weight >= 0, "q_temperature": self.q_temperature > 0,
            "model_steps": 0 <= self.model_steps < self.max_steps, "rollout_every": self.rollout_every >= 1,
            "rollout_starts": 1 <= self.rollout_starts <= 1_000_000, "rollout_horizon": 1 <= self.rollout_horizon <= 100,
            "rollout_noise": self.rollout_noise >= 0, "rollout_buffer": 1 <= self.rollout_buffer <= 10_000_000,
        }


class DomainDynamics(nn.Module):
    """s'_d = phi_T(phi_E(s) + psi_d(phi_E(s), a)) and r_d from the same latent, d = 0 (source) or 1 (target)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int, latent: int) -> None:
        super().__init__()
        self.state_encoder = mlp(obs_dim, hidden, latent)  # phi_E, shared
        self.action_encoders = nn.ModuleList([mlp(latent + act_dim, hidden, latent) for _ in range(2)])  # psi_src, psi_trg
        self.transition = mlp(latent, hidden, obs_dim + 1)  # phi_T, shared: next state and reward

    def forward(self, obs: torch.Tensor, act: torch.Tensor, domain: int) -> tuple[torch.Tensor, torch.Tensor]:
        z = self.state_encoder(obs)
        out = self.transition(z + self.action_encoders[domain](torch.cat([z, act], -1)))
        return out[:, :-1], out[:, -1]


class MOBODY(TD3Family):
    NAME = "MOBODY"
    FORMAT = "cedge-mobody-v3"  # v2: the TD3 family's shared state layout; v3: standardized target-Q weights
    CONFIG = MOBODYConfig
    NETWORKS = (*TD3Family.NETWORKS, "dynamics")
    OPTIMIZERS = (*TD3Family.OPTIMIZERS, "model_optimizer")
    LOSS_NAMES = LOSS_NAMES
    RNG_OFFSET = 13

    def _build(self) -> None:
        c, o, a = self.config, self.obs_dim, self.act_dim
        self._build_td3()
        self.dynamics = DomainDynamics(o, a, c.hidden_dim, c.latent_dim).to(self.device)
        self.model_optimizer = self.adam(self.dynamics.parameters(), c.model_lr)
        self.rollouts = torch.zeros(0, 2 * o + 2 * a + 2, device=self.device)  # packed rows, as pack_transitions makes
        self._health: Callable[[np.ndarray], np.ndarray] | None = None
        self._bounds: dict[str, torch.Tensor] | None = None  # the data's box and value range, from `prepare`

    def _parts(self, batch: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        b = self.config.batch_size
        if batch.shape[0] != 2 * b:
            raise ValueError(f"MOBODY: a batch is {b} source rows then {b} target rows, got {batch.shape[0]}")
        return batch[:b], batch[b:]

    def prepare(self, sampler) -> None:
        """Once per run (and per resume): the box of the data's normalized states and the range of
        its rewards, for the rollout safeguards (computed from the data, so nothing to checkpoint)."""
        if self._bounds is not None:
            return
        obs, _, _, rew, nxt, _ = self.split(sampler.data)
        states = torch.cat([obs, nxt])
        lo, hi = states.min(0).values, states.max(0).values
        margin = self.config.support_margin * (hi - lo)
        self._bounds = {"lo": lo - margin, "hi": hi + margin, "r_lo": rew.min(), "r_hi": rew.max()}

    def _value_bounds(self) -> tuple[float, float] | None:
        if self._bounds is None or not self.config.clip_targets:
            return None
        scale = 1.0 / (1.0 - self.config.gamma)
        return float(self._bounds["r_lo"]) * scale, float(self._bounds["r_hi"]) * scale

    # ---- the dynamics model -------------------------------------------------------------------------
    def model_loss(self, batch: torch.Tensor) -> torch.Tensor:
        """MSE of next state and reward, source rows through psi_src, target rows through psi_trg."""
        loss = torch.zeros((), device=self.device)
        for domain, rows in enumerate(self._parts(batch)):
            obs, act, _, rew, nxt, _ = self.split(rows)
            pred_s, pred_r = self.dynamics(obs, act, domain)
            loss = loss + (pred_s.float() - nxt).square().mean() + (pred_r.float() - rew).square().mean()
        return loss

    def _terminals(self, next_obs: torch.Tensor) -> torch.Tensor:
        if not self.config.task:
            return torch.zeros(len(next_obs), device=self.device)
        if self._health is None:
            self._health = terminal_rule(self.config.task)
        raw = next_obs.cpu().numpy() * self.obs_std + self.obs_mean  # the rule reads env-scale observations
        return torch.as_tensor(self._health(raw), dtype=torch.float32, device=self.device)

    @torch.no_grad()
    def rollout(self, target_rows: torch.Tensor) -> torch.Tensor:
        """``rollout_horizon`` steps of the current policy (plus noise) through the target model, from
        the target states of ``target_rows``; returns packed rows and adds them to the FIFO buffer.
        In float32 whatever matmul_dtype says: the model's errors compound over the steps."""
        with torch.autocast(self.device.type, enabled=False):
            return self._rollout(target_rows)

    def _rollout(self, target_rows: torch.Tensor) -> torch.Tensor:
        c = self.config
        obs = target_rows[:, : self.obs_dim]
        alive = torch.ones(len(obs), dtype=torch.bool, device=self.device)
        rows = []
        for _ in range(c.rollout_horizon):
            noise = torch.randn((len(obs), self.act_dim), generator=self.rng, device=self.device) * c.rollout_noise
            act = (self.actor(obs) + noise).clamp(-1 + c.action_clip_eps, 1 - c.action_clip_eps)
            nxt, rew = self.dynamics(obs, act, 1)
            done = self._terminals(nxt)
            if self._bounds is not None:  # the safeguards: stay in the data's box and reward range
                rew = rew.clamp(self._bounds["r_lo"], self._bounds["r_hi"])
                if c.support_margin >= 0:
                    alive = alive & ((nxt >= self._bounds["lo"]) & (nxt <= self._bounds["hi"])).all(1)
            packed = torch.cat([obs, act, torch.atanh(act), rew[:, None], nxt, done[:, None]], 1)
            rows.append(packed[alive])
            alive = alive & (done == 0)
            obs = nxt
        new = torch.cat(rows)
        self.rollouts = torch.cat([self.rollouts, new])[-c.rollout_buffer :]
        return new

    # ---- the policy ---------------------------------------------------------------------------------
    def critic_loss(self, rows: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
        c = self.config
        obs, act, _, rew, nxt, done = self.split(rows)
        with torch.no_grad():
            next_act = (self.actor_target(nxt) + eps).clamp(-1.0, 1.0)
            y = rew + c.gamma * (1.0 - done) * self.q_target(torch.cat((nxt, next_act), 1)).float().min(0).values
            bounds = self._value_bounds()
            if bounds is not None:
                y = y.clamp(*bounds)
        return (self.q(torch.cat((obs, act), 1)).float() - y).square().mean(1).sum()

    def actor_loss(self, rows: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """-lambda mean Q_1(s, pi(s)) over all rows + bc_weight x the target-Q-weighted BC term over the
        target rows, rows[batch_size : 2 batch_size] (the batch's layout: source, target, rollouts)."""
        c, b = self.config, self.config.batch_size
        obs = rows[:, : self.obs_dim]
        pi = self.actor(obs).float()  # one actor pass: the BC term reads its target rows
        q1 = self.q(torch.cat((obs, pi), 1))[0].float()
        t_obs, t_act = rows[b : 2 * b, : self.obs_dim], rows[b : 2 * b, self.obs_dim : self.obs_dim + self.act_dim]
        with torch.no_grad():  # Q standardized over the batch first: the temperature is then scale-free
            q_t = self.q(torch.cat((t_obs, t_act), 1))[0].float()
            spread = q_t.std(correction=0) * c.q_temperature  # population std: defined for one row too
            w = torch.softmax((q_t - q_t.mean()) / spread.clamp_min(1e-6), 0) * len(t_obs)
        bc = (w * (pi[b : 2 * b] - t_act).square().sum(-1)).mean()
        return -c.alpha * q1.mean() / q1.abs().mean().detach().clamp_min(1e-8) + c.bc_weight * bc, bc.detach()

    def update(self, batch: torch.Tensor) -> dict[str, torch.Tensor]:
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.config.matmul_dtype == "bfloat16"):
            return self._update(batch)

    def _update(self, batch: torch.Tensor) -> dict[str, torch.Tensor]:
        c = self.config
        source, target = self._parts(batch)
        if self.step < c.model_steps:
            loss = self.model_loss(batch)
            self.model_optimizer.zero_grad(set_to_none=True)
            loss.backward()
            self.model_optimizer.step()
            self._last[0] = loss.detach()
        else:
            if (self.step - c.model_steps) % c.rollout_every == 0:
                starts = torch.randint(len(target), (c.rollout_starts,), generator=self.rng, device=self.device)
                self.rollout(target[starts])
            if len(self.rollouts):
                picks = torch.randint(len(self.rollouts), (c.batch_size,), generator=self.rng, device=self.device)
                rows = torch.cat([source, target, self.rollouts[picks]])
            else:  # every rollout so far left the data's box at once
                rows = batch
            critic = self.critic_loss(rows, self.smoothing_noise(len(rows)))
            self.critic_optimizer.zero_grad(set_to_none=True)
            critic.backward()
            self.critic_optimizer.step()
            self._last[1], self._last[4] = critic.detach(), float(len(self.rollouts))
            if (self.step + 1) % c.policy_freq == 0:
                actor, bc = self.actor_loss(rows)
                self.actor_optimizer.zero_grad(set_to_none=True)
                actor.backward()
                self.actor_optimizer.step()
                self.soft_update_targets()
                self._last[2], self._last[3] = actor.detach(), bc
        self.step += 1
        return self.losses_dict()

    # ---- state: the rollout buffer is part of it (exact resume) ------------------------------------
    def network_state(self) -> dict[str, Any]:
        return {**super().network_state(), "rollouts": self.rollouts.cpu().clone()}

    def load_network_state(self, state: Mapping[str, Any]) -> None:
        super().load_network_state(state)
        self.rollouts = state["rollouts"].to(self.device)


def train_mobody(datasets: Sequence[Mapping[str, np.ndarray]], run_dir: str | os.PathLike,
                 config: MOBODYConfig = MOBODYConfig(), **kwargs: Any) -> MOBODY:
    """Train MOBODY on ``[source (DARA-regularized), target]``; the keyword arguments are
    `cedge_agent.learners.offline_rl.train_offline`'s. The policy goes to an SB3 TD3 zip."""
    if len(datasets) != 2:
        raise ValueError(f"train_mobody: pass [source, target] datasets, got {len(datasets)}")
    if kwargs.get("batch_sizes") not in (None, [config.batch_size] * 2):
        raise ValueError("train_mobody: both domains take config.batch_size rows; do not pass other batch_sizes")
    if not config.task and kwargs.get("task"):
        config = dataclasses.replace(config, task=kwargs["task"])  # the health rule of the rollouts' world
    return train_offline(MOBODY, datasets, run_dir, config, loss_names=LOSS_NAMES, export_fn=export_td3, **kwargs)
