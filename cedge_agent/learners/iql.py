"""Implicit Q-Learning (Kostrikov et al., 2021), readable top to bottom, CORL style.

One frozen dataclass holds every hyperparameter (`IQLConfig`); the learner (`IQL`) trains from any
list of D4RL-layout datasets, each with its own batch size (e.g. synthetic + target, 256 + 256),
and acts through an SB3-style `predict()`. `train_iql` is the shared run loop of
`cedge_agent.learners.offline_rl` (tqdm bar, CSV log, periodic evaluation in the target world, resumable
weights-only checkpoints). `export_sb3` writes the actor as a `policy.zip` that
`stable_baselines3.SAC.load()` opens with no project code.

Conventions inside the learner
- Observations are normalized with a Gaussian normalizer fitted on the training data (the batch
  mixture of the datasets, see `fit_normalizer`); the networks only see normalized observations.
- Actions are rescaled from the action bounds [low, high] to [-1, 1] ("squashed space", as in
  SB3's SAC). The actor is a tanh-squashed Gaussian a = tanh(u), u ~ N(mu(s), std(s)) with
  log std clamped to [log_std_min, log_std_max]; its deterministic action is tanh(mu(s)), mapped
  back to [low, high].
- Losses (all from the same pre-update parameters, as in the reference implementation):
    V:     expectile regression of min_i Q_target_i(s, a) on V(s), expectile tau
    Q:     mean squared error of both Q_i(s, a) to r + gamma * (1 - terminal) * V(s')
    actor: advantage-weighted log-likelihood, weights exp(temperature * (Q_target - V)) clipped
           at max_adv_weight; log pi(a|s) of a squashed Gaussian up to the tanh Jacobian, which
           does not depend on the parameters.
  Because the three losses touch disjoint parameters through detached inputs, one backward pass
  of their sum and one fused Adam step over three parameter groups equal three separate updates.
"""

from __future__ import annotations

import math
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

CHECKPOINT_FORMAT = "cedge-iql-v2"  # v2: twin Q stored as batched (2, out, in) weights
LOSS_NAMES = ("v_loss", "q_loss", "actor_loss", "adv_mean")


# --------------------------------------------------------------------------------------------------
# Hyperparameters
# --------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class IQLConfig(LearnerConfig):
    """Every IQL hyperparameter (paper / CORL values by default)."""

    hidden_dim: int = 256  # width of the two hidden layers of actor, twin Q and V
    lr: float = 3e-4  # Adam, all three networks
    gamma: float = 0.99
    tau: float = 0.005  # target-network rate
    expectile: float = 0.7
    temperature: float = 3.0  # advantage inverse temperature (beta)
    max_adv_weight: float = 100.0  # clip of exp(beta * advantage)
    log_std_min: float = -20.0
    log_std_max: float = 2.0
    batch_size: int = 256  # per dataset, unless train_iql gets batch_sizes
    max_steps: int = 500_000
    actor_cosine_lr: bool = True  # cosine decay of the actor lr over max_steps, as in IQL / CORL
    reward_scale: float = 1.0  # r -> reward_scale * r + reward_bias (see episode_return_scale)
    reward_bias: float = 0.0
    action_clip_eps: float = 1e-5  # squashed dataset actions are clipped to +-(1 - eps) for atanh
    obs_std_min: float = 1e-3  # guard for (near-)constant observation dimensions
    matmul_dtype: str = "float32"  # "bfloat16": autocast matmuls (CPU AMX / GPU); see benchmarks
    # torch.compile the loss computation (forward + backward fused by inductor: seconds of compile
    # once, then faster updates; docs/performance.md). Falls back to eager with a warning if it fails.
    compile: bool = False
    eval_every: int = 10_000  # steps between evaluations (0: never)
    eval_episodes: int = 10
    log_every: int = 1_000
    checkpoint_every: int = 50_000
    seed: int = 0

    def checks(self) -> dict[str, bool]:
        return {
            "hidden_dim": 0 < self.hidden_dim <= 8192, "lr": self.lr > 0, "gamma": 0 <= self.gamma <= 1,
            "tau": 0 < self.tau <= 1, "expectile": 0 < self.expectile < 1, "temperature": self.temperature >= 0,
            "max_adv_weight": self.max_adv_weight > 0, "log_std_min": self.log_std_min < self.log_std_max,
            "matmul_dtype": self.matmul_dtype in ("float32", "bfloat16"),
        }


# --------------------------------------------------------------------------------------------------
# Networks
# --------------------------------------------------------------------------------------------------
class Actor(nn.Module):
    """Tanh-squashed Gaussian policy on normalized observations (SB3 SAC actor layout).

    trunk: Linear-ReLU-Linear-ReLU; heads mu and log_std (state dependent, clamped).
    forward(obs (B, obs_dim)) -> (mu (B, act), log_std (B, act)); deterministic action tanh(mu).
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden: int, log_std_min: float, log_std_max: float) -> None:
        super().__init__()
        self.trunk = mlp(obs_dim, hidden, None)
        self.mu = nn.Linear(hidden, act_dim)
        self.log_std = nn.Linear(hidden, act_dim)
        self.log_std_min, self.log_std_max = log_std_min, log_std_max

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.trunk(obs)
        return self.mu(h), self.log_std(h).clamp(self.log_std_min, self.log_std_max)


# --------------------------------------------------------------------------------------------------
# The learner
# --------------------------------------------------------------------------------------------------
class IQL(OfflineLearner):
    """IQL learner and its policy (the shared parts: `cedge_agent.learners.offline_rl.OfflineLearner`).

    obs_mean, obs_std: (obs_dim,) normalizer; action_low, action_high: (act_dim,) action bounds.
    `update(batch)` takes one packed batch (see `pack_transitions`) and returns its losses;
    `predict(obs)` follows SB3's contract and returns actions in [action_low, action_high].
    """

    NAME = "IQL"
    FORMAT = CHECKPOINT_FORMAT
    CONFIG = IQLConfig
    NETWORKS = ("actor", "q", "q_target", "v")

    def _build(self) -> None:
        c, obs_dim, act_dim = self.config, self.obs_dim, self.act_dim
        self.actor = Actor(obs_dim, act_dim, c.hidden_dim, c.log_std_min, c.log_std_max).to(self.device)
        self.q = TwinQ(obs_dim + act_dim, c.hidden_dim).to(self.device)
        self.v = mlp(obs_dim, c.hidden_dim, 1).to(self.device)
        self.q_target = TwinQ(obs_dim + act_dim, c.hidden_dim).to(self.device)
        self.q_target.load_state_dict(self.q.state_dict())
        self.q_target.requires_grad_(False)

        fused = self.device.type in ("cpu", "cuda")
        self.optimizer = torch.optim.Adam(
            [
                {"params": list(self.v.parameters()), "name": "v"},
                {"params": list(self.q.parameters()), "name": "q"},
                {"params": list(self.actor.parameters()), "name": "actor"},
            ],
            lr=c.lr,
            fused=fused,
        )
        self._q_params = list(self.q.parameters())
        self._q_target_params = list(self.q_target.parameters())
        self._loss_fn: Callable | None = None
        self.compile_failed = False  # set when torch.compile failed and updates run eager

    # ---- one gradient step --------------------------------------------------------------------------
    def losses(self, batch: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """(v_loss, q_loss, actor_loss, mean advantage) on a packed batch (B, width); no side effects."""
        c, a = self.config, self.act_dim
        obs, act, u, rew, nxt, done = self.split(batch)
        sa = torch.cat((obs, act), dim=1)
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=c.matmul_dtype == "bfloat16"):
            with torch.no_grad():
                target_q = self.q_target(sa).min(0).values.float()
                next_v = self.v(nxt).squeeze(-1).float()
            v = self.v(obs).squeeze(-1).float()
            qs = self.q(sa).float()
            mu, log_std = self.actor(obs)
            mu, log_std = mu.float(), log_std.float()

        adv = target_q - v
        v_loss = (torch.abs(c.expectile - (adv < 0).float()) * adv.square()).mean()
        q_backup = rew + c.gamma * (1.0 - done) * next_v
        q_loss = (qs - q_backup).square().mean()
        # log N(u; mu, std) summed over action dims (the tanh Jacobian is parameter free)
        log_prob = (-0.5 * ((u - mu) * torch.exp(-log_std)).square() - log_std).sum(-1) - 0.5 * a * math.log(2 * math.pi)
        weights = torch.exp(c.temperature * adv.detach()).clamp(max=c.max_adv_weight)
        actor_loss = -(weights * log_prob).mean()
        return v_loss, q_loss, actor_loss, adv.detach().mean()

    def _compiled_losses(self, batch: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """`losses` through torch.compile, built on first use; eager (with a warning) if that fails."""
        if self._loss_fn is None:
            self._loss_fn = compiled(self.losses, self, "IQL")
        return self._loss_fn(batch)

    def update(self, batch: torch.Tensor) -> dict[str, torch.Tensor]:
        """One IQL step on a packed batch (B, width); returns detached scalar losses (tensors)."""
        c = self.config
        v_loss, q_loss, actor_loss, adv_mean = self._compiled_losses(batch) if c.compile else self.losses(batch)
        if c.actor_cosine_lr:
            self.optimizer.param_groups[2]["lr"] = c.lr * 0.5 * (1.0 + math.cos(math.pi * min(self.step, c.max_steps) / c.max_steps))
        self.optimizer.zero_grad(set_to_none=True)
        (v_loss + q_loss + actor_loss).backward()
        self.optimizer.step()
        with torch.no_grad():
            torch._foreach_lerp_(self._q_target_params, self._q_params, c.tau)
        self.step += 1
        return {"v_loss": v_loss.detach(), "q_loss": q_loss.detach(), "actor_loss": actor_loss.detach(), "adv_mean": adv_mean}

    # ---- acting ---------------------------------------------------------------------------------------
    @torch.no_grad()
    def act(self, observations: np.ndarray, deterministic: bool = True) -> np.ndarray:
        """obs (obs_dim,) or (B, obs_dim) -> actions (act_dim,) or (B, act_dim), env scale, float32."""
        x, single = self.normalized_obs(observations)
        mu, log_std = self.actor(x)
        squashed = torch.tanh(mu if deterministic else mu + torch.exp(log_std) * torch.randn_like(mu))
        actions = self.unsquash_actions(squashed.cpu().numpy()).astype(np.float32)
        return actions[0] if single else actions



# --------------------------------------------------------------------------------------------------
# The run loop
# --------------------------------------------------------------------------------------------------
def train_iql(
    datasets: Sequence[Mapping[str, np.ndarray]],
    run_dir: str | os.PathLike,
    config: IQLConfig = IQLConfig(),
    **kwargs: Any,
) -> IQL:
    """Train IQL on the union of `datasets`, each contributing its own batch per step; the keyword
    arguments (batch_sizes, action bounds, eval_env / eval_fn, task, device, resume, export,
    progress, dataset_names, stop_at_step) are `cedge_agent.learners.offline_rl.train_offline`'s.

    run_dir receives config.json, log.csv, checkpoint.pt (resumable, every checkpoint_every
    steps), and at the end iql_final.pt (native weights) and, if export, policy.zip (SB3 SAC).
    """
    return train_offline(IQL, datasets, run_dir, config, loss_names=LOSS_NAMES, export_fn=export_sb3, **kwargs)


# --------------------------------------------------------------------------------------------------
# Export to a Stable-Baselines3 SAC zip
# --------------------------------------------------------------------------------------------------
def export_sb3(learner: IQL, path: str | os.PathLike, task: str | None = None) -> Path:
    """Write `learner` as an SB3 SAC model zip that `stable_baselines3.SAC.load(path)` opens alone.

    The SAC is built by SB3's own class (MlpPolicy, net_arch [hidden, hidden], ReLU) on
    Box(-inf, inf, (obs_dim,)) observations and Box(action_low, action_high) actions. The
    observation normalizer is folded into the first layer of every network:
    W' = W / std (per input column), b' = b - W' @ mean. The actor's mu / log_std heads map one to
    one, so SB3's deterministic action tanh(mu) rescaled to the action bounds equals
    `learner.predict(obs, deterministic=True)`. The twin Q (and its target) go into SB3's critic
    (their action input is the [-1, 1]-scaled action, as SB3's replay buffer stores it), so the
    zip can also be fine-tuned online with SAC. The pickled content references only gymnasium,
    numpy, torch and stable_baselines3. ``task`` is recorded as the plain field ``odrl_task`` (SB3
    keeps it as an attribute), so an evaluation can check the policy meets the world it was trained for.
    """
    import gymnasium
    from stable_baselines3 import SAC

    obs_dim, act_dim, hidden = learner.obs_dim, learner.act_dim, learner.config.hidden_dim
    obs_space = gymnasium.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
    act_space = gymnasium.spaces.Box(learner.action_low, learner.action_high, (act_dim,), np.float32)
    model = SAC(
        "MlpPolicy",
        spaces_only_env(obs_space, act_space),
        learning_rate=learner.config.lr,
        gamma=learner.config.gamma,
        tau=learner.config.tau,
        buffer_size=1,  # the zip never carries a replay buffer; keep construction cheap
        learning_starts=0,
        policy_kwargs={"net_arch": [hidden, hidden], "activation_fn": nn.ReLU, "n_critics": 2},
        seed=learner.config.seed,
        device="cpu",
        verbose=0,
    )
    model.odrl_task = task or ""

    def folded_state(state: Mapping[str, torch.Tensor], n_obs_cols: int) -> dict[str, torch.Tensor]:
        return fold_normalizer(state, learner.obs_mean, learner.obs_std, n_obs_cols)

    with torch.no_grad():
        actor = model.policy.actor
        actor.latent_pi.load_state_dict(folded_state(learner.actor.trunk.state_dict(), obs_dim))
        actor.mu.load_state_dict({k: v.detach().cpu() for k, v in learner.actor.mu.state_dict().items()})
        actor.log_std.load_state_dict({k: v.detach().cpu() for k, v in learner.actor.log_std.state_dict().items()})
        for sb3_critic, ours in ((model.policy.critic, learner.q), (model.policy.critic_target, learner.q_target)):
            for i in range(2):
                sb3_critic.q_networks[i].load_state_dict(folded_state(ours.member_state(i), obs_dim))
    return save_sb3_atomic(model, path)
