"""TD3-BC (Fujimoto & Gu, 2021): TD3 with a behaviour-cloning term in the actor loss.

Read top to bottom: the config, the deterministic actor, the learner (its critic and actor losses
and the update), the run loop (the shared one of `cedge_agent.learners.offline_rl`) and the export to an
SB3 TD3 zip. In the paper's main comparison it trains on source + target data.

    critic:  y = r + gamma (1 - d) min_i Q'_i(s', clip(pi'(s') + eps, -1, 1)),
             eps = clip(N(0, policy_noise^2), -noise_clip, noise_clip)      (target policy smoothing)
    actor:   every policy_freq critic steps (delayed), with lambda = alpha / mean|Q_1(s, pi(s))|
             L = -lambda mean Q_1(s, pi(s)) + mean (pi(s) - a)^2
    targets: Q' and pi' move by tau after each actor step.

Actions live in [-1, 1] inside the learner (the action bounds' affine map), observations are
normalized with the batch mixture's mean and std, as for IQL. Where ODRL's implementation
differs: it has no target policy smoothing, no delayed actor and no target actor, and its lambda
uses min(Q_1, Q_2); this one follows the TD3-BC paper and the seed paper's formula (Q_1).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from cedge_agent.learners.offline_rl import (
    LearnerConfig,
    OfflineLearner,
    TwinQ,
    compiled,
    fold_normalizer,
    mlp,
    save_sb3_atomic,
    spaces_only_env,
    train_offline,
)
from cedge_agent.runtime.devices import restore_generator

LOSS_NAMES = ("critic_loss", "actor_loss", "bc_loss", "q_mean")


@dataclass(frozen=True)
class TD3BCConfig(LearnerConfig):
    """TD3-BC's hyperparameters: the paper's (and ODRL's) values by default."""

    hidden_dim: int = 256
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    gamma: float = 0.99
    tau: float = 0.005
    alpha: float = 2.5  # strength of Q maximization against behaviour cloning
    policy_noise: float = 0.2  # target policy smoothing, in the [-1, 1] action scale
    noise_clip: float = 0.5
    policy_freq: int = 2  # critic steps per actor step
    batch_size: int = 256  # per dataset
    max_steps: int = 1_000_000
    reward_scale: float = 1.0
    reward_bias: float = 0.0
    action_clip_eps: float = 1e-5  # dataset actions clipped to +-(1 - eps), as for IQL
    obs_std_min: float = 1e-3
    matmul_dtype: str = "float32"  # "bfloat16": autocast matmuls (CPU AMX / GPU)
    compile: bool = False  # torch.compile the losses (eager with a warning if that fails)
    eval_every: int = 10_000
    eval_episodes: int = 10
    log_every: int = 1_000
    checkpoint_every: int = 50_000
    seed: int = 0

    def checks(self) -> dict[str, bool]:
        return {**td3_checks(self), "alpha": self.alpha >= 0, "matmul_dtype": self.matmul_dtype in ("float32", "bfloat16")}


def td3_checks(c) -> dict[str, bool]:
    """The checks of the TD3 fields every TD3-family config has (TD3-BC, BOSA, MOBODY)."""
    return {
        "hidden_dim": 0 < c.hidden_dim <= 8192, "actor_lr": c.actor_lr > 0, "critic_lr": c.critic_lr > 0,
        "gamma": 0 <= c.gamma <= 1, "tau": 0 < c.tau <= 1, "policy_noise": c.policy_noise >= 0,
        "noise_clip": c.noise_clip >= 0, "policy_freq": c.policy_freq >= 1,
    }


class DeterministicActor(nn.Module):
    """pi(s) = tanh(MLP(s)) in [-1, 1]; the MLP has SB3 TD3's actor layout (keys 0, 2, 4)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int) -> None:
        super().__init__()
        self.net = mlp(obs_dim, hidden, act_dim)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.net(obs))


class TD3Family(OfflineLearner):
    """What TD3-BC, BOSA and MOBODY share: a deterministic actor and twin critics with their targets
    (built by ``_build_td3``), their Adam optimizers, one generator ``rng`` for every random draw of
    an update (resumable), the last losses ``_last`` (one entry per LOSS_NAMES), the targets'
    soft update, the deterministic ``act`` and the state of all of these. A subclass adds its own
    networks to NETWORKS and its optimizers to OPTIMIZERS."""

    NETWORKS = ("actor", "actor_target", "q", "q_target")
    OPTIMIZERS: tuple[str, ...] = ("critic_optimizer", "actor_optimizer")
    LOSS_NAMES: tuple[str, ...] = ()
    RNG_OFFSET = 0

    def _build_td3(self) -> None:
        c, o, a = self.config, self.obs_dim, self.act_dim
        self.actor = DeterministicActor(o, a, c.hidden_dim).to(self.device)
        self.actor_target = DeterministicActor(o, a, c.hidden_dim).to(self.device)
        self.actor_target.load_state_dict(self.actor.state_dict())
        self.q = TwinQ(o + a, c.hidden_dim).to(self.device)
        self.q_target = TwinQ(o + a, c.hidden_dim).to(self.device)
        self.q_target.load_state_dict(self.q.state_dict())
        self.actor_target.requires_grad_(False)
        self.q_target.requires_grad_(False)
        self.critic_optimizer = self.adam(self.q.parameters(), c.critic_lr)
        self.actor_optimizer = self.adam(self.actor.parameters(), c.actor_lr)
        self.rng = torch.Generator(device=self.device).manual_seed(c.seed + self.RNG_OFFSET)
        self._online = [*self.q.parameters(), *self.actor.parameters()]
        self._targets = [*self.q_target.parameters(), *self.actor_target.parameters()]
        self._last = torch.zeros(len(self.LOSS_NAMES), device=self.device)

    def adam(self, params, lr: float) -> torch.optim.Adam:
        return torch.optim.Adam(params, lr=lr, fused=self.device.type in ("cpu", "cuda"))

    def smoothing_noise(self, rows: int) -> torch.Tensor:
        """TD3's target policy smoothing: clip(N(0, policy_noise^2), +-noise_clip), (rows, act)."""
        c = self.config
        return (torch.randn((rows, self.act_dim), generator=self.rng, device=self.device) * c.policy_noise).clamp(
            -c.noise_clip, c.noise_clip)

    def soft_update_targets(self) -> None:
        with torch.no_grad():
            torch._foreach_lerp_(self._targets, self._online, self.config.tau)

    def losses_dict(self) -> dict[str, torch.Tensor]:
        return dict(zip(self.LOSS_NAMES, self._last.clone().unbind()))

    @torch.no_grad()
    def act(self, observations: np.ndarray, deterministic: bool = True) -> np.ndarray:
        """obs (obs_dim,) or (B, obs_dim) -> actions in [action_low, action_high] (deterministic policy)."""
        x, single = self.normalized_obs(observations)
        actions = self.unsquash_actions(self.actor(x).float().cpu().numpy()).astype(np.float32)
        return actions[0] if single else actions

    def network_state(self) -> dict[str, Any]:
        out = {name: getattr(self, name).state_dict() for name in (*self.NETWORKS, *self.OPTIMIZERS)}
        out.update(rng=self.rng.get_state(), last_losses=self._last.clone())
        return out

    def load_network_state(self, state: Mapping[str, Any]) -> None:
        for name in (*self.NETWORKS, *self.OPTIMIZERS):
            getattr(self, name).load_state_dict(state[name])
        restore_generator(self.rng, state["rng"], self.config.seed + self.RNG_OFFSET + int(state.get("step", 0)),
                          "TD3-BC checkpoint")
        self._last = state["last_losses"].to(self.device).clone()


class TD3BC(TD3Family):
    """TD3-BC learner; `update(batch)` is one critic step (and, every policy_freq, one actor step)."""

    NAME = "TD3BC"
    FORMAT = "cedge-td3bc-v2"  # v2: the TD3 family's shared state layout
    CONFIG = TD3BCConfig
    LOSS_NAMES = LOSS_NAMES
    RNG_OFFSET = 7

    def _build(self) -> None:
        self._build_td3()
        self._critic_fn: Callable | None = None
        self._actor_fn: Callable | None = None
        self.compile_failed = False

    def _autocast(self):
        return torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.config.matmul_dtype == "bfloat16")

    # ---- the two losses -----------------------------------------------------------------------------
    def critic_loss(self, batch: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
        """Sum over both critics of the mean squared TD error; ``eps``: the smoothing noise (B, act)."""
        c = self.config
        obs, act, _, rew, nxt, done = self.split(batch)
        with self._autocast():
            with torch.no_grad():
                next_act = (self.actor_target(nxt).float() + eps).clamp(-1.0, 1.0)
                target_q = self.q_target(torch.cat((nxt, next_act), 1)).min(0).values.float()
            qs = self.q(torch.cat((obs, act), 1)).float()
        y = rew + c.gamma * (1.0 - done) * target_q
        return (qs - y).square().mean(1).sum()

    def actor_loss(self, batch: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(-lambda mean Q_1(s, pi(s)) + BC, the BC term, mean Q_1) with lambda = alpha / mean|Q_1|."""
        obs, act = batch[:, : self.obs_dim], batch[:, self.obs_dim : self.obs_dim + self.act_dim]
        with self._autocast():
            pi = self.actor(obs).float()
            q1 = self.q(torch.cat((obs, pi), 1))[0].float()
        lam = self.config.alpha / q1.abs().mean().detach().clamp_min(1e-8)
        bc = (pi - act).square().mean()
        return -lam * q1.mean() + bc, bc, q1.mean().detach()

    # ---- one update ---------------------------------------------------------------------------------
    def update(self, batch: torch.Tensor) -> dict[str, torch.Tensor]:
        c = self.config
        if c.compile and self._critic_fn is None:
            self._critic_fn = compiled(self.critic_loss, self, "TD3BC critic")
            self._actor_fn = compiled(self.actor_loss, self, "TD3BC actor")
        critic_fn = self._critic_fn or self.critic_loss
        actor_fn = self._actor_fn or self.actor_loss
        critic_loss = critic_fn(batch, self.smoothing_noise(batch.shape[0]))
        self.critic_optimizer.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_optimizer.step()
        self.step += 1
        self._last[0] = critic_loss.detach()
        if self.step % c.policy_freq == 0:
            actor_loss, bc, q_mean = actor_fn(batch)
            self.actor_optimizer.zero_grad(set_to_none=True)
            actor_loss.backward()  # also reaches the critic's grads; the next critic step zeroes them
            self.actor_optimizer.step()
            self.soft_update_targets()
            self._last[1:] = torch.stack([actor_loss.detach(), bc.detach(), q_mean]).float()
        return self.losses_dict()


def train_td3bc(
    datasets: Sequence[Mapping[str, np.ndarray]],
    run_dir: str | os.PathLike,
    config: TD3BCConfig = TD3BCConfig(),
    **kwargs: Any,
) -> TD3BC:
    """Train TD3-BC on the union of ``datasets`` (each its own batch share); the arguments and the
    run directory are those of `cedge_agent.learners.iql.train_iql` (``td3bc_final.pt``, ``policy.zip``)."""
    return train_offline(TD3BC, datasets, run_dir, config, loss_names=LOSS_NAMES, export_fn=export_td3, **kwargs)


def export_td3(learner: TD3BC, path: str | os.PathLike, task: str | None = None) -> Path:
    """Write the policy as an SB3 TD3 zip that `stable_baselines3.TD3.load(path)` opens alone: the
    actor (and its target) into SB3's actor.mu, the twin critic (and its target) into q_networks,
    the observation normalizer folded into every first layer. TD3's deterministic action
    (tanh output rescaled to the bounds) equals `learner.predict(obs)`."""
    import gymnasium
    from stable_baselines3 import TD3

    obs_dim, act_dim, hidden = learner.obs_dim, learner.act_dim, learner.config.hidden_dim
    obs_space = gymnasium.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
    act_space = gymnasium.spaces.Box(learner.action_low, learner.action_high, (act_dim,), np.float32)
    model = TD3("MlpPolicy", spaces_only_env(obs_space, act_space), learning_rate=learner.config.actor_lr,
                gamma=learner.config.gamma, tau=learner.config.tau, buffer_size=1, learning_starts=0,
                policy_delay=learner.config.policy_freq, target_policy_noise=learner.config.policy_noise,
                target_noise_clip=learner.config.noise_clip,
                policy_kwargs={"net_arch": [hidden, hidden], "activation_fn": nn.ReLU, "n_critics": 2},
                seed=learner.config.seed, device="cpu", verbose=0)
    model.odrl_task = task or ""

    def folded(state: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        return fold_normalizer(state, learner.obs_mean, learner.obs_std, obs_dim)

    with torch.no_grad():
        for sb3_actor, ours in ((model.policy.actor, learner.actor), (model.policy.actor_target, learner.actor_target)):
            # SB3's mu is Linear-ReLU-Linear-ReLU-Linear-Tanh: the same keys as our MLP
            sb3_actor.mu.load_state_dict(folded(ours.net.state_dict()))
        for sb3_critic, ours in ((model.policy.critic, learner.q), (model.policy.critic_target, learner.q_target)):
            for i in range(2):
                sb3_critic.q_networks[i].load_state_dict(folded(ours.member_state(i)))
    return save_sb3_atomic(model, path)
