"""Reward model r(s, a, s') for annotating synthetic transitions.

A two-layer MLP (hidden 256) on [norm(s), a, norm(s')] regressing the standardized reward, trained
by mean squared error with Adam (lr 3e-4, batch 64) on source + target transitions. Observations
use a Gaussian normalizer fitted on the training data, rewards are standardized for training and
mapped back, so `predict` returns rewards in the datasets' own units.

    model = train_reward_model([source, target], RewardConfig(steps=200_000), run_dir)
    r = model.predict(obs, actions, next_obs)      # (N,) float32
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from cedge_agent.checkpoints import CsvLog
from cedge_agent.runtime.devices import restore_generator
from cedge_agent.validation import check_fields
from odrl_envs.atomic import atomic_write

REWARD_FORMAT = "cedge-reward-model-v1"


@dataclass(frozen=True)
class RewardConfig:
    """Hyperparameters of the reward model (paper values by default)."""

    hidden_dim: int = 256
    lr: float = 3e-4
    batch_size: int = 64
    steps: int = 200_000
    holdout_fraction: float = 0.02  # transitions kept out of training to report held-out R^2
    obs_std_min: float = 1e-3
    log_every: int = 5_000
    checkpoint_every: int = 50_000
    seed: int = 0

    def __post_init__(self) -> None:
        check_fields(self, {})  # every float finite
        bad = [k for k, ok in {
            "hidden_dim": 0 < self.hidden_dim <= 8192, "lr": self.lr > 0, "batch_size": self.batch_size > 0,
            "steps": self.steps > 0, "holdout_fraction": 0 <= self.holdout_fraction < 0.5,
            "obs_std_min": self.obs_std_min > 0, "log_every": self.log_every > 0,
            "checkpoint_every": self.checkpoint_every > 0,
        }.items() if not ok]
        if bad:
            raise ValueError(f"RewardConfig: invalid {', '.join(f'{k}={getattr(self, k)!r}' for k in bad)}")


class RewardModel(nn.Module):
    """r(s, a, s'): inputs obs (N, obs), actions (N, act), next_obs (N, obs) in raw units -> (N,)."""

    def __init__(self, obs_dim: int, act_dim: int, config: RewardConfig = RewardConfig()) -> None:
        super().__init__()
        self.obs_dim, self.act_dim, self.config = int(obs_dim), int(act_dim), config
        h = config.hidden_dim
        self.net = nn.Sequential(
            nn.Linear(2 * obs_dim + act_dim, h), nn.ReLU(), nn.Linear(h, h), nn.ReLU(), nn.Linear(h, 1)
        )
        self.register_buffer("obs_mean", torch.zeros(obs_dim))
        self.register_buffer("obs_std", torch.ones(obs_dim))
        self.register_buffer("reward_mean", torch.zeros(()))
        self.register_buffer("reward_std", torch.ones(()))

    def forward_standardized(self, obs: torch.Tensor, act: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
        """Standardized reward prediction (N,) (the training target's scale)."""
        x = torch.cat(((obs - self.obs_mean) / self.obs_std, act, (next_obs - self.obs_mean) / self.obs_std), dim=-1)
        return self.net(x).squeeze(-1)

    def forward(self, obs: torch.Tensor, act: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
        return self.forward_standardized(obs, act, next_obs) * self.reward_std + self.reward_mean

    @torch.no_grad()
    def predict(self, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray, batch_size: int = 65_536) -> np.ndarray:
        """Rewards (N,) float32 for numpy transitions, evaluated in chunks of batch_size."""
        obs, actions, next_obs = (np.asarray(x, np.float32) for x in (obs, actions, next_obs))
        if obs.ndim != 2 or obs.shape[1] != self.obs_dim or next_obs.shape != obs.shape or actions.shape != (len(obs), self.act_dim):
            raise ValueError(
                f"RewardModel.predict: expected obs/next_obs (N, {self.obs_dim}) and actions (N, {self.act_dim}); "
                f"got {obs.shape}, {next_obs.shape}, {actions.shape}"
            )
        device = self.obs_mean.device
        out = [
            self(*(torch.as_tensor(x[i : i + batch_size], device=device) for x in (obs, actions, next_obs))).cpu().numpy()
            for i in range(0, len(obs), batch_size)
        ]
        return np.concatenate(out).astype(np.float32) if out else np.zeros(0, np.float32)

    def save(self, path: str | os.PathLike, extra: Mapping[str, Any] | None = None) -> Path:
        """Atomic weights-only file: the state dict plus config/dims as JSON text."""
        state = {
            "format": REWARD_FORMAT,
            "config": json.dumps(dataclasses.asdict(self.config)),
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "state_dict": self.state_dict(),
            "extra": json.dumps(dict(extra or {}), default=str),
        }
        return Path(atomic_write(path, lambda tmp: torch.save(state, tmp)))

    @classmethod
    def load(cls, path: str | os.PathLike, device: str | torch.device = "cpu") -> RewardModel:
        """Load a file written by `save` (torch.load with weights_only=True; values checked finite)."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"reward model file {str(path)!r} does not exist")
        state = torch.load(path, map_location="cpu", weights_only=True)
        if not isinstance(state, dict) or state.get("format") != REWARD_FORMAT:
            raise ValueError(f"{str(path)!r} is not a reward model file (expected format {REWARD_FORMAT!r})")
        model = cls(int(state["obs_dim"]), int(state["act_dim"]), RewardConfig(**json.loads(state["config"])))
        for name, t in state["state_dict"].items():
            if not torch.isfinite(t).all():
                raise ValueError(f"{str(path)!r}: tensor {name} holds non-finite values")
        model.load_state_dict(state["state_dict"])
        return model.to(device)


def _stack(datasets: Sequence[Mapping[str, np.ndarray]]) -> tuple[np.ndarray, ...]:
    if len(datasets) == 0:
        raise ValueError("train_reward_model: `datasets` is empty; pass source and target datasets")
    cols = []
    for key in ("observations", "actions", "next_observations", "rewards"):
        parts = []
        for i, d in enumerate(datasets):
            if key not in d:
                raise KeyError(f"train_reward_model: dataset[{i}] lacks {key!r} (D4RL layout expected)")
            parts.append(np.asarray(d[key], np.float32).reshape(len(d[key]), -1))
        widths = {p.shape[1] for p in parts}
        if len(widths) != 1:
            raise ValueError(f"train_reward_model: datasets disagree on the width of {key!r}: {sorted(widths)}")
        cols.append(np.concatenate(parts))
    obs, act, nxt, rew = cols
    if not (len(obs) == len(act) == len(nxt) == len(rew)):
        raise ValueError("train_reward_model: observations/actions/next_observations/rewards lengths differ")
    for name, x in zip(("observations", "actions", "next_observations", "rewards"), cols):
        if not np.all(np.isfinite(x)):
            raise ValueError(f"train_reward_model: {name} holds non-finite values")
    return obs, act, nxt, rew[:, 0]


def _data_sha256(*arrays: np.ndarray) -> str:
    """sha256 over the stacked training arrays (so a resume against other data is refused)."""
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype.str}|{a.shape}|".encode())
        h.update(memoryview(a).cast("B"))
    return h.hexdigest()


def train_reward_model(
    datasets: Sequence[Mapping[str, np.ndarray]],
    config: RewardConfig = RewardConfig(),
    run_dir: str | os.PathLike | None = None,
    *,
    device: str = "cpu",
    progress: bool = True,
    resume: bool = True,
) -> RewardModel:
    """Fit r(s, a, s') on the union of `datasets` (D4RL-layout dicts); returns the model in eval mode.

    With run_dir: writes reward_log.csv (step, train MSE on standardized rewards, held-out R^2),
    a resumable reward_checkpoint.pt every checkpoint_every steps, and reward_model.pt at the end;
    the model also records `holdout_r2` in `model.metrics`.
    """
    torch.set_flush_denormal(True)  # weight decay leaves many weights denormal; on CPU they cost ~10x per matmul
    from tqdm.auto import tqdm

    obs, act, nxt, rew = _stack(datasets)
    n = len(obs)
    data_sha = _data_sha256(obs, act, nxt, rew)
    rng = np.random.default_rng(config.seed)
    perm = rng.permutation(n)
    n_hold = int(round(config.holdout_fraction * n)) if n >= 50 else 0
    hold, train = perm[:n_hold], perm[n_hold:]

    torch.manual_seed(config.seed)
    model = RewardModel(obs.shape[1], act.shape[1], config).to(device)
    both = np.concatenate([obs[train], nxt[train]])
    model.obs_mean.copy_(torch.as_tensor(both.mean(0)))
    model.obs_std.copy_(torch.as_tensor(np.maximum(both.std(0), config.obs_std_min)))
    model.reward_mean.fill_(float(rew[train].mean()))
    model.reward_std.fill_(float(max(rew[train].std(), 1e-6)))
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
    generator = torch.Generator(device=device).manual_seed(config.seed)  # indices drawn on the device

    t = {k: torch.as_tensor(v[train], device=device) for k, v in (("o", obs), ("a", act), ("n", nxt), ("r", rew))}
    t["r"] = (t["r"] - model.reward_mean) / model.reward_std
    h = {k: torch.as_tensor(v[hold], device=device) for k, v in (("o", obs), ("a", act), ("n", nxt), ("r", rew))}

    start = 0
    run = Path(run_dir) if run_dir is not None else None
    ckpt = run / "reward_checkpoint.pt" if run is not None else None
    if run is not None:
        run.mkdir(parents=True, exist_ok=True)
        if resume and ckpt.exists():
            state = torch.load(ckpt, map_location="cpu", weights_only=True)
            # checkpoints written before data hashes were recorded are checked by size only
            other_data = state.get("n") != n or state.get("data_sha256", data_sha) != data_sha
            if state.get("config") != json.dumps(dataclasses.asdict(config)) or other_data:
                raise ValueError(f"{ckpt} was written for another config or other data; use a fresh run_dir or resume=False")
            model.load_state_dict(state["model"])
            optimizer.load_state_dict(state["optimizer"])
            restore_generator(generator, state["generator"], config.seed + int(state["step"]), str(ckpt))
            start = int(state["step"])
        # rows after the checkpoint (a killed run's) are dropped, so the log never holds two histories
        log = CsvLog(str(run / "reward_log.csv"), ["step", "train_mse", "holdout_r2"], resume_step=start,
                     tag="reward")

    def holdout_r2() -> float:
        if len(hold) == 0:
            return float("nan")
        with torch.no_grad():
            pred = model(h["o"], h["a"], h["n"])
        var = float(h["r"].var(unbiased=False))
        return 1.0 - float((pred - h["r"]).square().mean()) / max(var, 1e-12)

    model.train()
    bar = tqdm(total=config.steps, initial=start, desc="reward model", disable=not progress, dynamic_ncols=True)
    running, count = torch.zeros((), device=device), 0  # summed on the device: no host sync per step
    for step in range(start + 1, config.steps + 1):
        idx = torch.randint(len(train), (config.batch_size,), generator=generator, device=device)
        loss = (model.forward_standardized(t["o"][idx], t["a"][idx], t["n"][idx]) - t["r"][idx]).square().mean()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        running, count = running + loss.detach(), count + 1
        bar.update(1)
        if run is not None and (step % config.log_every == 0 or step == config.steps):
            r2 = holdout_r2()
            mse = float(running) / count  # the one host sync, at logging time
            log.write(step=step, train_mse=mse, holdout_r2=r2)
            bar.set_postfix(mse=f"{mse:.3g}", r2=f"{r2:.3f}")
            running, count = torch.zeros((), device=device), 0  # summed on the device: no host sync per step
        if run is not None and (step % config.checkpoint_every == 0 or step == config.steps):
            state = {"config": json.dumps(dataclasses.asdict(config)), "n": n, "data_sha256": data_sha, "step": step,
                     "model": model.state_dict(), "optimizer": optimizer.state_dict(),
                     "generator": generator.get_state()}
            atomic_write(ckpt, lambda tmp: torch.save(state, tmp))  # noqa: B023  (called at once)
    bar.close()
    if run is not None:
        log.close()
    model.eval()
    model.metrics = {"holdout_r2": holdout_r2(), "n_train": int(len(train)), "n_holdout": int(len(hold))}
    if run is not None:
        model.save(run / "reward_model.pt", extra=model.metrics)
    return model
