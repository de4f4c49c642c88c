"""Implicit Q-Learning (Kostrikov et al., 2021), readable top to bottom, CORL style.

One frozen dataclass holds every hyperparameter (`IQLConfig`); the learner (`IQL`) trains from any
list of D4RL-layout datasets, each with its own batch size (e.g. synthetic + target, 256 + 256),
and acts through an SB3-style `predict()`. `train_iql` adds the run loop: tqdm bar, CSV log,
periodic evaluation in the target world, resumable weights-only checkpoints. `export_sb3` writes
the actor as a `policy.zip` that `stable_baselines3.SAC.load()` opens with no project code.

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

import csv
import dataclasses
import hashlib
import json
import math
import os
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from cedge_agent.validation import check_fields
from odrl_envs.atomic import atomic_write, atomic_write_json

CHECKPOINT_FORMAT = "cedge-iql-v2"  # v2: twin Q stored as batched (2, out, in) weights
REQUIRED_KEYS = ("observations", "actions", "rewards", "next_observations", "terminals")


# --------------------------------------------------------------------------------------------------
# Hyperparameters
# --------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class IQLConfig:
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
    # torch.compile the loss computation (forward + backward fused by inductor; ~20-30 s of compile
    # once, then ~1.4x faster on CPU). Falls back to eager with a warning if compilation fails.
    compile: bool = False
    eval_every: int = 10_000  # steps between evaluations (0: never)
    eval_episodes: int = 10
    log_every: int = 1_000
    checkpoint_every: int = 50_000
    seed: int = 0

    def __post_init__(self) -> None:
        check_fields(self, {})  # every float finite
        checks = {
            "hidden_dim": 0 < self.hidden_dim <= 8192,
            "lr": self.lr > 0,
            "gamma": 0 <= self.gamma <= 1,
            "tau": 0 < self.tau <= 1,
            "expectile": 0 < self.expectile < 1,
            "temperature": self.temperature >= 0,
            "max_adv_weight": self.max_adv_weight > 0,
            "log_std_min": self.log_std_min < self.log_std_max,
            "batch_size": self.batch_size > 0,
            "max_steps": self.max_steps > 0,
            "action_clip_eps": 0 < self.action_clip_eps < 1,
            "obs_std_min": self.obs_std_min > 0,
            "matmul_dtype": self.matmul_dtype in ("float32", "bfloat16"),
            "eval_every": self.eval_every >= 0,
            "eval_episodes": self.eval_episodes > 0,
            "log_every": self.log_every > 0,
            "checkpoint_every": self.checkpoint_every > 0,
        }
        bad = [k for k, ok in checks.items() if not ok]
        if bad:
            raise ValueError(
                f"IQLConfig: invalid value for {', '.join(bad)} "
                f"({', '.join(f'{k}={getattr(self, k)!r}' for k in bad)}); see the field comments "
                "for the valid ranges"
            )

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> IQLConfig:
        return cls(**json.loads(text))


IQL_PRESETS: dict[str, IQLConfig] = {
    "paper": IQLConfig(compile=True),
    # a CPU-sized run: same method, a tenth of the steps, bfloat16 matmuls (AMX; ~1.6x on this CPU,
    # Q within ~1 % of float32 after 1000 identical updates, see benchmarks/bench_iql.py)
    "cpu": IQLConfig(max_steps=50_000, eval_every=5_000, checkpoint_every=10_000, matmul_dtype="bfloat16",
                     compile=True),
    # seconds: for tests and wiring checks
    "smoke": IQLConfig(max_steps=200, eval_every=100, eval_episodes=1, log_every=50, checkpoint_every=100),
}


# --------------------------------------------------------------------------------------------------
# Data: validation, normalizer, packed tensors
# --------------------------------------------------------------------------------------------------
def validate_dataset(data: Mapping[str, np.ndarray], name: str = "dataset") -> tuple[int, int, int]:
    """Check a D4RL-layout transition dict; returns (N, obs_dim, act_dim).

    Needs observations (N, obs), actions (N, act), rewards (N,) or (N, 1), next_observations
    (N, obs), terminals (N,); all finite.
    """
    missing = [k for k in REQUIRED_KEYS if k not in data]
    if missing:
        raise KeyError(
            f"{name}: missing key(s) {missing}; a D4RL-layout dataset needs {list(REQUIRED_KEYS)} "
            "(build next_observations from the episodes if your file lacks them)"
        )
    obs = np.asarray(data["observations"])
    act = np.asarray(data["actions"])
    if obs.ndim != 2 or act.ndim != 2:
        raise ValueError(
            f"{name}: observations and actions must be 2-D (N, dim); got {obs.shape} and {act.shape}"
        )
    n = obs.shape[0]
    if n == 0:
        raise ValueError(f"{name}: dataset is empty (0 transitions)")
    shapes = {
        "actions": (act.shape[0], n),
        "rewards": (np.asarray(data["rewards"]).reshape(-1).shape[0], n),
        "next_observations": (np.asarray(data["next_observations"]).shape[0], n),
        "terminals": (np.asarray(data["terminals"]).reshape(-1).shape[0], n),
    }
    bad = {k: got for k, (got, want) in shapes.items() if got != want}
    if bad:
        raise ValueError(f"{name}: length mismatch with observations ({n}): {bad}")
    if np.asarray(data["next_observations"]).shape != obs.shape:
        raise ValueError(
            f"{name}: next_observations shape {np.asarray(data['next_observations']).shape} != "
            f"observations shape {obs.shape}"
        )
    for k in ("observations", "actions", "rewards", "next_observations"):
        if not np.all(np.isfinite(np.asarray(data[k], dtype=np.float64))):
            raise ValueError(f"{name}: {k} holds non-finite values (NaN or inf); clean the dataset first")
    return n, obs.shape[1], act.shape[1]


def fit_normalizer(
    datasets: Sequence[Mapping[str, np.ndarray]], weights: Sequence[float], std_min: float = 1e-3
) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std (obs_dim,) float32 of the observations under the batch mixture.

    Each dataset enters with its weight (its share of the batch), so the normalizer matches the
    distribution the networks are trained on. std is floored at std_min.
    """
    w = np.asarray(weights, np.float64) / float(np.sum(weights))
    means = [np.asarray(d["observations"], np.float64).mean(0) for d in datasets]
    sq = [np.square(np.asarray(d["observations"], np.float64)).mean(0) for d in datasets]
    mean = sum(wi * m for wi, m in zip(w, means))
    var = sum(wi * s for wi, s in zip(w, sq)) - mean**2
    std = np.sqrt(np.maximum(var, 0.0))
    return mean.astype(np.float32), np.maximum(std, std_min).astype(np.float32)


def episode_return_scale(data: Mapping[str, np.ndarray]) -> float:
    """IQL's locomotion reward scale 1000 / (max episode return - min episode return).

    Episodes are cut at terminals and timeouts (`odrl_envs.datasets.episodes`). Use the result as
    `IQLConfig.reward_scale`; compute it on a dataset of whole episodes (source or target), not
    on synthetic segments.
    """
    from odrl_envs.datasets.episodes import episode_bounds

    r = np.asarray(data["rewards"], np.float64).reshape(-1)
    timeouts = data.get("timeouts", np.zeros_like(r, dtype=bool))
    returns = [r[a:b].sum() for a, b in episode_bounds(data["terminals"], timeouts)]
    spread = max(returns) - min(returns)
    if len(returns) < 2 or spread <= 0:
        raise ValueError(
            "episode_return_scale: need at least two episodes with different returns; "
            f"got {len(returns)} episode(s)"
        )
    return float(1000.0 / spread)  # a Python float: the same value and type after a JSON round trip


def dataset_fingerprint(datasets: Sequence[Mapping[str, np.ndarray]]) -> str:
    """sha256 over the arrays that IQL trains on (so a resume against other data is refused)."""
    h = hashlib.sha256()
    for d in datasets:
        for k in REQUIRED_KEYS:
            a = np.ascontiguousarray(np.asarray(d[k]).reshape(len(d[k]), -1).astype(np.float32))
            h.update(k.encode())
            h.update(str(a.shape).encode())
            h.update(a.tobytes())
    return h.hexdigest()


# --------------------------------------------------------------------------------------------------
# Networks
# --------------------------------------------------------------------------------------------------
def _mlp(in_dim: int, hidden: int, out_dim: int | None) -> nn.Sequential:
    layers: list[nn.Module] = [nn.Linear(in_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU()]
    if out_dim is not None:
        layers.append(nn.Linear(hidden, out_dim))
    return nn.Sequential(*layers)


class TwinQ(nn.Module):
    """Two Q networks Q_i(s, a), each a two-layer MLP; input (B, obs+act), output (2, B).

    Both members are computed together with batched matmuls (one call per layer instead of two);
    ``weights[l]`` is (2, out, in) and ``biases[l]`` (2, 1, out), member i being the nn.Linear
    layer with weight ``weights[l][i]`` and bias ``biases[l][i, 0]`` (see :meth:`member_state`).
    """

    def __init__(self, in_dim: int, hidden: int, members: int = 2) -> None:
        super().__init__()
        dims = [(hidden, in_dim), (hidden, hidden), (1, hidden)]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for out_d, in_d in dims:
            bound = 1.0 / math.sqrt(in_d)  # nn.Linear's default init, per member
            self.weights.append(nn.Parameter(torch.empty(members, out_d, in_d).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(torch.empty(members, 1, out_d).uniform_(-bound, bound)))

    def forward(self, sa: torch.Tensor) -> torch.Tensor:
        h = sa.unsqueeze(0).expand(self.weights[0].shape[0], -1, -1)
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            h = torch.baddbmm(b, h, w.transpose(1, 2))
            if i < last:
                h = torch.relu(h)
        return h.squeeze(-1)

    def member_state(self, i: int) -> dict[str, torch.Tensor]:
        """Member i as the state dict of Linear-ReLU-Linear-ReLU-Linear (keys 0, 2, 4)."""
        out: dict[str, torch.Tensor] = {}
        for layer, (w, b) in enumerate(zip(self.weights, self.biases)):
            out[f"{2 * layer}.weight"] = w[i].detach().clone()
            out[f"{2 * layer}.bias"] = b[i, 0].detach().clone()
        return out


class Actor(nn.Module):
    """Tanh-squashed Gaussian policy on normalized observations (SB3 SAC actor layout).

    trunk: Linear-ReLU-Linear-ReLU; heads mu and log_std (state dependent, clamped).
    forward(obs (B, obs_dim)) -> (mu (B, act), log_std (B, act)); deterministic action tanh(mu).
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden: int, log_std_min: float, log_std_max: float) -> None:
        super().__init__()
        self.trunk = _mlp(obs_dim, hidden, None)
        self.mu = nn.Linear(hidden, act_dim)
        self.log_std = nn.Linear(hidden, act_dim)
        self.log_std_min, self.log_std_max = log_std_min, log_std_max

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.trunk(obs)
        return self.mu(h), self.log_std(h).clamp(self.log_std_min, self.log_std_max)


# --------------------------------------------------------------------------------------------------
# The learner
# --------------------------------------------------------------------------------------------------
class IQL:
    """IQL learner and its policy.

    obs_mean, obs_std: (obs_dim,) normalizer; action_low, action_high: (act_dim,) action bounds.
    `update(batch)` takes one packed batch (see `pack_transitions`) and returns its losses;
    `predict(obs)` follows SB3's contract and returns actions in [action_low, action_high].
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        config: IQLConfig = IQLConfig(),
        obs_mean: np.ndarray | None = None,
        obs_std: np.ndarray | None = None,
        action_low: np.ndarray | float = -1.0,
        action_high: np.ndarray | float = 1.0,
        device: str | torch.device = "cpu",
    ) -> None:
        self.obs_dim, self.act_dim, self.config = int(obs_dim), int(act_dim), config
        self.device = torch.device(device)
        c = config
        self.obs_mean = np.zeros(obs_dim, np.float32) if obs_mean is None else np.asarray(obs_mean, np.float32)
        self.obs_std = np.ones(obs_dim, np.float32) if obs_std is None else np.asarray(obs_std, np.float32)
        self.action_low = np.broadcast_to(np.asarray(action_low, np.float32), (act_dim,)).copy()
        self.action_high = np.broadcast_to(np.asarray(action_high, np.float32), (act_dim,)).copy()
        if self.obs_mean.shape != (obs_dim,) or self.obs_std.shape != (obs_dim,):
            raise ValueError(f"IQL: obs_mean/obs_std must have shape ({obs_dim},)")
        if np.any(self.obs_std <= 0) or not np.all(np.isfinite(self.obs_mean)):
            raise ValueError("IQL: obs_std must be positive and obs_mean finite")
        if not np.all(self.action_high > self.action_low) or not np.all(np.isfinite(self.action_high - self.action_low)):
            raise ValueError(
                f"IQL: action bounds must be finite with high > low; got low={self.action_low}, "
                f"high={self.action_high}"
            )

        self.actor = Actor(obs_dim, act_dim, c.hidden_dim, c.log_std_min, c.log_std_max).to(self.device)
        self.q = TwinQ(obs_dim + act_dim, c.hidden_dim).to(self.device)
        self.v = _mlp(obs_dim, c.hidden_dim, 1).to(self.device)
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
        self._mean_t = torch.as_tensor(self.obs_mean, device=self.device)
        self._std_t = torch.as_tensor(self.obs_std, device=self.device)
        self._loss_fn: Callable | None = None
        self.compile_failed = False  # set when torch.compile failed and updates run eager
        self.step = 0

    # ---- data -------------------------------------------------------------------------------------
    def pack_transitions(self, data: Mapping[str, np.ndarray]) -> torch.Tensor:
        """One dataset -> a (N, width) float32 tensor on the device, columns:
        [norm obs (obs) | squashed action (act) | atanh(squashed action) (act) | scaled reward (1) |
         norm next obs (obs) | terminal (1)]. Done once, so an update only indexes rows.
        """
        c = self.config
        obs = (np.asarray(data["observations"], np.float32) - self.obs_mean) / self.obs_std
        nxt = (np.asarray(data["next_observations"], np.float32) - self.obs_mean) / self.obs_std
        act = self.squash_actions(np.asarray(data["actions"], np.float32))
        act = np.clip(act, -1.0 + c.action_clip_eps, 1.0 - c.action_clip_eps)
        u = np.arctanh(act.astype(np.float64)).astype(np.float32)
        # in float64 whatever type the scale has: a numpy float64 scale (fresh run) and the same value
        # read back from JSON as a Python float (resumed run) must give the same float32 rewards
        r = np.asarray(data["rewards"], np.float64).reshape(-1, 1) * float(c.reward_scale) + float(c.reward_bias)
        d = np.asarray(data["terminals"]).reshape(-1, 1).astype(np.float32)
        packed = np.concatenate([obs, act, u, r, nxt, d], axis=1).astype(np.float32)
        return torch.as_tensor(packed, device=self.device)

    def squash_actions(self, actions: np.ndarray) -> np.ndarray:
        """Environment-scale actions (..., act) -> [-1, 1] (SB3's scale_action)."""
        return 2.0 * (actions - self.action_low) / (self.action_high - self.action_low) - 1.0

    def unsquash_actions(self, squashed: np.ndarray) -> np.ndarray:
        """[-1, 1] -> environment scale (SB3's unscale_action)."""
        return self.action_low + 0.5 * (squashed + 1.0) * (self.action_high - self.action_low)

    # ---- one gradient step --------------------------------------------------------------------------
    def losses(self, batch: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """(v_loss, q_loss, actor_loss, mean advantage) on a packed batch (B, width); no side effects."""
        c, o, a = self.config, self.obs_dim, self.act_dim
        obs, act, u = batch[:, :o], batch[:, o : o + a], batch[:, o + a : o + 2 * a]
        rew, nxt, done = batch[:, o + 2 * a], batch[:, o + 2 * a + 1 : 2 * o + 2 * a + 1], batch[:, -1]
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
            self._loss_fn = torch.compile(self.losses, dynamic=False)
        try:
            return self._loss_fn(batch)
        except Exception as exc:  # inductor needs a C++ compiler; never lose a run over it
            warnings.warn(f"IQL: torch.compile failed ({type(exc).__name__}: {exc}); continuing in eager mode",
                          RuntimeWarning, stacklevel=3)
            self._loss_fn = self.losses
            self.compile_failed = True
            return self.losses(batch)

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
        obs = np.asarray(observations, np.float32)
        single = obs.ndim == 1
        if obs.ndim not in (1, 2) or obs.shape[-1] != self.obs_dim:  # ndim first: a scalar has no shape[-1]
            raise ValueError(
                f"IQL.predict: observation shape {obs.shape} does not match the policy's "
                f"(obs_dim={self.obs_dim},) or (n_envs, {self.obs_dim})"
            )
        x = torch.as_tensor(obs.reshape(-1, self.obs_dim), device=self.device)
        mu, log_std = self.actor((x - self._mean_t) / self._std_t)
        squashed = torch.tanh(mu if deterministic else mu + torch.exp(log_std) * torch.randn_like(mu))
        actions = self.unsquash_actions(squashed.cpu().numpy()).astype(np.float32)
        return actions[0] if single else actions

    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, None]:
        """SB3's contract: (actions, state); single obs -> (act_dim,), batch -> (n_envs, act_dim)."""
        return self.act(observation, deterministic=deterministic), None

    # ---- state -------------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume or to act; tensors and primitives only (weights_only safe)."""
        return {
            "format": CHECKPOINT_FORMAT,
            "config": self.config.to_json(),
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "step": self.step,
            "obs_mean": torch.as_tensor(self.obs_mean),
            "obs_std": torch.as_tensor(self.obs_std),
            "action_low": torch.as_tensor(self.action_low),
            "action_high": torch.as_tensor(self.action_high),
            "actor": self.actor.state_dict(),
            "q": self.q.state_dict(),
            "q_target": self.q_target.state_dict(),
            "v": self.v.state_dict(),
            "optimizer": self.optimizer.state_dict(),
        }

    @classmethod
    def from_state_dict(cls, state: Mapping[str, Any], device: str | torch.device = "cpu") -> IQL:
        _check_format(state.get("format"), "state")
        learner = cls(
            int(state["obs_dim"]),
            int(state["act_dim"]),
            IQLConfig.from_json(state["config"]),
            obs_mean=state["obs_mean"].numpy(),
            obs_std=state["obs_std"].numpy(),
            action_low=state["action_low"].numpy(),
            action_high=state["action_high"].numpy(),
            device=device,
        )
        learner.actor.load_state_dict(state["actor"])
        learner.q.load_state_dict(state["q"])
        learner.q_target.load_state_dict(state["q_target"])
        learner.v.load_state_dict(state["v"])
        learner.optimizer.load_state_dict(state["optimizer"])
        learner.step = int(state["step"])
        return learner

    def save(self, path: str | os.PathLike, extra: Mapping[str, Any] | None = None) -> Path:
        """Atomic weights-only checkpoint (torch.save of tensors and primitives)."""
        state = self.state_dict()
        if extra:
            state["extra"] = dict(extra)
        return _atomic_torch_save(state, path)

    @classmethod
    def load(cls, path: str | os.PathLike, device: str | torch.device = "cpu") -> IQL:
        """Load a checkpoint written by `save` (never unpickles code: weights_only=True)."""
        state = _load_checkpoint(path)
        return cls.from_state_dict(state, device=device)


def _atomic_torch_save(obj: Any, path: str | os.PathLike) -> Path:
    return Path(atomic_write(path, lambda tmp: torch.save(obj, tmp)))


def _check_format(fmt: Any, where: str) -> None:
    """Refuse anything but this version's checkpoint format, saying which case it is."""
    if isinstance(fmt, str) and fmt.startswith("cedge-iql-") and fmt != CHECKPOINT_FORMAT:
        raise ValueError(f"{where}: IQL checkpoint of format {fmt!r}, written by another version of cedge_agent "
                         f"(this one reads {CHECKPOINT_FORMAT!r}); retrain, or load it with the version that wrote it")
    if fmt != CHECKPOINT_FORMAT:
        raise ValueError(f"{where}: not an IQL checkpoint (format {fmt!r}, expected {CHECKPOINT_FORMAT!r})")


def _load_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"IQL checkpoint {str(path)!r} does not exist")
    state = torch.load(path, map_location="cpu", weights_only=True)
    _check_format(state.get("format") if isinstance(state, dict) else None, repr(str(path)))
    for group in ("actor", "q", "v", "q_target"):
        for name, t in state[group].items():
            if not torch.isfinite(t).all():
                raise ValueError(f"{str(path)!r}: tensor {group}.{name} holds non-finite values")
    return state


# --------------------------------------------------------------------------------------------------
# Batches from several datasets
# --------------------------------------------------------------------------------------------------
class MixedSampler:
    """Draws b_i rows uniformly (with replacement) from each packed dataset i and concatenates them."""

    def __init__(self, packed: Sequence[torch.Tensor], batch_sizes: Sequence[int], seed: int) -> None:
        self.data = torch.cat(list(packed))
        self.sizes = [int(p.shape[0]) for p in packed]
        self.offsets = np.cumsum([0] + self.sizes[:-1]).tolist()
        self.batch_sizes = [int(b) for b in batch_sizes]
        self.generator = torch.Generator(device="cpu").manual_seed(seed)

    def sample(self) -> torch.Tensor:
        idx = torch.cat(
            [
                torch.randint(n, (b,), generator=self.generator) + off
                for n, b, off in zip(self.sizes, self.batch_sizes, self.offsets)
            ]
        )
        return self.data.index_select(0, idx.to(self.data.device))


# --------------------------------------------------------------------------------------------------
# Evaluation
# --------------------------------------------------------------------------------------------------
def evaluate_policy_in_env(
    policy: Any, env: str | Callable[[], Any], n_episodes: int = 10, seed: int = 0, task: str | None = None
) -> dict[str, float]:
    """Deterministic returns of `policy.predict` in a gymnasium env (id or factory).

    Returns mean/std return and, when the task has a reference score, the normalized score.
    Episodes are seeded seed, seed+1, ...
    """
    from odrl_envs.evaluation import deterministic_returns

    returns = deterministic_returns(policy, env, n_episodes, seed)
    out = {"eval_return_mean": float(np.mean(returns)), "eval_return_std": float(np.std(returns))}
    task = task or (env if isinstance(env, str) else None)
    if task is not None:
        from odrl_envs.scores import normalized_score

        try:
            out["eval_normalized_score"] = float(normalized_score(task, out["eval_return_mean"]))
        except KeyError:
            pass
    return out


# --------------------------------------------------------------------------------------------------
# The run loop
# --------------------------------------------------------------------------------------------------
LOG_FIELDS = (
    "step", "time_s", "updates_per_s", "v_loss", "q_loss", "actor_loss", "adv_mean",
    "eval_return_mean", "eval_return_std", "eval_normalized_score",
)


def train_iql(
    datasets: Sequence[Mapping[str, np.ndarray]],
    run_dir: str | os.PathLike,
    config: IQLConfig = IQLConfig(),
    *,
    batch_sizes: Sequence[int] | None = None,
    action_low: np.ndarray | float = -1.0,
    action_high: np.ndarray | float = 1.0,
    eval_env: str | Callable[[], Any] | None = None,
    eval_fn: Callable[[IQL], Mapping[str, float]] | None = None,
    task: str | None = None,
    device: str = "cpu",
    resume: bool = True,
    export: bool = True,
    progress: bool = True,
    dataset_names: Sequence[str] | None = None,
    stop_at_step: int | None = None,
) -> IQL:
    """Train IQL on the union of `datasets`, each contributing its own batch per step.

    datasets: D4RL-layout dicts (observations (N, obs) ... terminals (N,)); timeouts are not
        dones. batch_sizes: one per dataset (default config.batch_size each).
    action_low/high: the env's action bounds (dataset actions are in that scale).
    eval_env: env id or factory for periodic deterministic evaluation (every config.eval_every
        steps and at the end); eval_fn: alternatively any callable learner -> metrics dict.
    run_dir receives config.json, log.csv, checkpoint.pt (resumable, every checkpoint_every
        steps), and at the end iql_final.pt (native weights) and, if export, policy.zip (SB3 SAC).
    resume: continue from run_dir/checkpoint.pt if present (refused if config or data differ).
    stop_at_step: end this call early at that step with a checkpoint (a time-sliced run; a later
        call resumes); the final weights and the export are written only at config.max_steps.
    """
    from tqdm.auto import tqdm

    if len(datasets) == 0:
        raise ValueError("train_iql: `datasets` is empty; pass at least one D4RL-layout dataset")
    names = list(dataset_names or [f"dataset[{i}]" for i in range(len(datasets))])
    dims = [validate_dataset(d, n) for d, n in zip(datasets, names)]
    if len({(o, a) for _, o, a in dims}) != 1:
        raise ValueError(f"train_iql: datasets disagree on (obs_dim, act_dim): {[(o, a) for _, o, a in dims]}")
    _, obs_dim, act_dim = dims[0]
    batch_sizes = list(batch_sizes or [config.batch_size] * len(datasets))
    if len(batch_sizes) != len(datasets) or any(int(b) <= 0 for b in batch_sizes):
        raise ValueError(
            f"train_iql: batch_sizes must hold one positive int per dataset ({len(datasets)}); got {batch_sizes}"
        )

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    ckpt_path, log_path = run_dir / "checkpoint.pt", run_dir / "log.csv"
    fingerprint = dataset_fingerprint(datasets)
    meta = {
        "algorithm": "IQL",
        "config": dataclasses.asdict(config),
        "batch_sizes": batch_sizes,
        "dataset_names": names,
        "dataset_sizes": [n for n, _, _ in dims],
        "data_sha256": fingerprint,
        "task": task,
        "eval_env": eval_env if isinstance(eval_env, str) else None,
    }
    torch.manual_seed(config.seed)
    np.random.seed(config.seed)

    learner: IQL | None = None
    sampler_state = None
    if resume and ckpt_path.exists():
        state = _load_checkpoint(ckpt_path)
        extra = state.get("extra", {})
        if extra.get("data_sha256") != fingerprint or state["config"] != config.to_json() or extra.get("batch_sizes") != batch_sizes:
            raise ValueError(
                f"train_iql: {ckpt_path} was written for other data, config or batch sizes; "
                "use a fresh run_dir or pass resume=False"
            )
        learner = IQL.from_state_dict(state, device=device)
        sampler_state = extra["sampler_rng"]
    if learner is None:
        mean, std = fit_normalizer(datasets, batch_sizes, config.obs_std_min)
        learner = IQL(obs_dim, act_dim, config, mean, std, action_low, action_high, device)
        _write_json_atomic(run_dir / "config.json", meta)
        _write_log(log_path, [])
    else:  # keep only the log rows the checkpoint covers
        _write_log(log_path, [r for r in _read_log(log_path) if int(r["step"]) <= learner.step])

    sampler = MixedSampler([learner.pack_transitions(d) for d in datasets], batch_sizes, config.seed)
    if sampler_state is not None:
        sampler.generator.set_state(sampler_state)

    def checkpoint() -> None:
        learner.save(ckpt_path, extra={"data_sha256": fingerprint, "batch_sizes": batch_sizes, "sampler_rng": sampler.generator.get_state()})

    def evaluate() -> dict[str, float]:
        if eval_fn is not None:
            return dict(eval_fn(learner))
        if eval_env is not None:
            return evaluate_policy_in_env(learner, eval_env, config.eval_episodes, seed=config.seed + 10_000, task=task)
        return {}

    t0, window_t, window_step = time.perf_counter(), time.perf_counter(), learner.step
    bar = tqdm(total=config.max_steps, initial=learner.step, desc="IQL", disable=not progress, dynamic_ncols=True)
    losses: dict[str, torch.Tensor] = {}
    end = config.max_steps if stop_at_step is None else min(int(stop_at_step), config.max_steps)
    while learner.step < end:
        losses = learner.update(sampler.sample())
        step = learner.step
        bar.update(1)
        is_eval = config.eval_every > 0 and step % config.eval_every == 0 or step == config.max_steps
        if step % config.log_every == 0 or is_eval:
            now = time.perf_counter()
            row: dict[str, Any] = {"step": step, "time_s": round(now - t0, 3),
                                   "updates_per_s": round((step - window_step) / max(now - window_t, 1e-9), 2)}
            row.update({k: float(v) for k, v in losses.items()})
            if is_eval and (eval_fn is not None or eval_env is not None):
                row.update(evaluate())
            _append_log(log_path, row)
            bar.set_postfix({k: f"{row[k]:.3g}" for k in ("q_loss", "actor_loss", "eval_return_mean") if k in row})
            window_t, window_step = time.perf_counter(), step
        if step % config.checkpoint_every == 0 or step == end:
            checkpoint()
    bar.close()
    if learner.step < config.max_steps:
        return learner

    learner.save(run_dir / "iql_final.pt", extra={"data_sha256": fingerprint, "task": task or ""})
    if export:
        export_sb3(learner, run_dir / "policy.zip", task=task)
    return learner


def _write_json_atomic(path: Path, obj: Any) -> None:
    atomic_write_json(path, obj, indent=2, sort_keys=True, default=str)


def _read_log(path: Path) -> list[dict[str, str]]:
    if not path.exists():
        return []
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def _write_log(path: Path, rows: list[Mapping[str, Any]]) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=LOG_FIELDS, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    os.replace(tmp, path)


def _append_log(path: Path, row: Mapping[str, Any]) -> None:
    with open(path, "a", newline="", encoding="utf-8") as f:
        csv.DictWriter(f, fieldnames=LOG_FIELDS, extrasaction="ignore").writerow(row)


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
        _spaces_only_env(obs_space, act_space),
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
    mean = torch.as_tensor(learner.obs_mean, dtype=torch.float64)
    std = torch.as_tensor(learner.obs_std, dtype=torch.float64)

    def folded_state(state: Mapping[str, torch.Tensor], n_obs_cols: int) -> dict[str, torch.Tensor]:
        # first layer on raw obs: W[:, :obs] / std, bias - (W[:, :obs] / std) @ mean (in float64)
        state = {k: v.detach().cpu().clone() for k, v in state.items()}
        w = state["0.weight"].double()
        w[:, :n_obs_cols] = w[:, :n_obs_cols] / std
        state["0.bias"] = (state["0.bias"].double() - w[:, :n_obs_cols] @ mean).float()
        state["0.weight"] = w.float()
        return state

    with torch.no_grad():
        actor = model.policy.actor
        actor.latent_pi.load_state_dict(folded_state(learner.actor.trunk.state_dict(), obs_dim))
        actor.mu.load_state_dict({k: v.detach().cpu() for k, v in learner.actor.mu.state_dict().items()})
        actor.log_std.load_state_dict({k: v.detach().cpu() for k, v in learner.actor.log_std.state_dict().items()})
        for sb3_critic, ours in ((model.policy.critic, learner.q), (model.policy.critic_target, learner.q_target)):
            for i in range(2):
                sb3_critic.q_networks[i].load_state_dict(folded_state(ours.member_state(i), obs_dim))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    stem = path.with_suffix("") if path.suffix == ".zip" else path
    final = stem.with_name(stem.name + ".zip")
    tmp = stem.with_name(f".{stem.name}.tmp{os.getpid()}.zip")  # SB3 keeps an existing suffix
    model.save(tmp)
    os.replace(tmp, final)
    return final


def _spaces_only_env(observation_space: Any, action_space: Any) -> Any:
    """The minimum SB3 needs to build a SAC from spaces; it is never stepped nor saved in the zip."""
    import gymnasium

    class SpacesOnlyEnv(gymnasium.Env):
        def __init__(self) -> None:
            self.observation_space, self.action_space = observation_space, action_space

        def reset(self, *, seed: int | None = None, options: dict | None = None):
            super().reset(seed=seed)
            return np.zeros(observation_space.shape, np.float32), {}

        def step(self, action):
            return np.zeros(observation_space.shape, np.float32), 0.0, True, False, {}

    return SpacesOnlyEnv()
