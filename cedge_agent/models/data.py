"""Datasets -> trajectory segments, the observation normalizer, transition batches.

A segment is H consecutive steps of ONE episode, laid out per step as [s_t, a_t]
(shape (H, obs_dim + act_dim)); observations are normalized by a Gaussian normalizer fitted on the
training data, actions stay in the environment's scale.

Episode boundaries and short tails: segments start at every step i of an episode with
i + H <= episode length (stride 1), so every step of an episode of length >= H is covered and no
segment crosses a terminal/timeout or is padded. Episodes shorter than H give no segment (their
count is recorded in ``SegmentDataset.n_short_episodes``). Segments are gathered on the fly from the
flat arrays through index arithmetic, so memory stays O(N), not O(N * H).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch

from cedge_agent.checkpoints import hash_arrays
from cedge_agent.runtime.devices import canonical_device
from odrl_envs.datasets.episodes import episode_bounds

REQUIRED_KEYS = ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")


def validate_dataset(data: Mapping[str, np.ndarray], name: str = "dataset") -> None:
    """Check the D4RL layout: keys, lengths, 2-D obs/actions, finiteness. Raises ValueError/KeyError."""
    missing = [k for k in REQUIRED_KEYS if k not in data]
    if missing:
        raise KeyError(f"{name}: missing key(s) {missing}; a D4RL-layout dict needs {list(REQUIRED_KEYS)}")
    n = len(data["observations"])
    for k in REQUIRED_KEYS:
        if len(data[k]) != n:
            raise ValueError(f"{name}: {k!r} has {len(data[k])} rows, 'observations' has {n}; all keys must match")
    for k in ("observations", "actions", "next_observations"):
        if np.asarray(data[k]).ndim != 2:
            raise ValueError(f"{name}: {k!r} must be 2-D (N, dim), got shape {np.asarray(data[k]).shape}")
    if np.asarray(data["next_observations"]).shape != np.asarray(data["observations"]).shape:
        raise ValueError(f"{name}: 'next_observations' shape differs from 'observations'")
    for k in ("observations", "actions", "rewards", "next_observations"):
        if not np.isfinite(np.asarray(data[k], dtype=np.float64)).all():
            raise ValueError(f"{name}: {k!r} holds NaN/inf values; clean the dataset first")
    if n == 0:
        raise ValueError(f"{name}: empty dataset")


class GaussianNormalizer:
    """x_norm = (x - mean) / std, per dimension. Dimensions with std < ``min_std`` use std = 1
    (a constant feature is only centred, never blown up)."""

    def __init__(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        self.mean = torch.as_tensor(mean, dtype=torch.float32)
        self.std = torch.as_tensor(std, dtype=torch.float32)
        if self.mean.shape != self.std.shape or self.mean.ndim != 1:
            raise ValueError(f"normalizer: mean {tuple(self.mean.shape)} and std {tuple(self.std.shape)} must be equal 1-D")
        if not (torch.isfinite(self.mean).all() and torch.isfinite(self.std).all() and (self.std > 0).all()):
            raise ValueError("normalizer: mean/std must be finite and std > 0")

    @classmethod
    def fit(cls, x: np.ndarray | torch.Tensor, min_std: float = 1e-6) -> GaussianNormalizer:
        """Fit on (N, dim) data."""
        x = torch.as_tensor(np.asarray(x), dtype=torch.float64)
        mean = x.mean(0)
        std = x.std(0, unbiased=False)
        std = torch.where(std < min_std, torch.ones_like(std), std)
        return cls(mean.float(), std.float())

    @property
    def dim(self) -> int:
        return int(self.mean.shape[0])

    def to(self, device: str | torch.device) -> GaussianNormalizer:
        return GaussianNormalizer(self.mean.to(device), self.std.to(device))

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        """(..., dim) env-scale -> normalized."""
        return (x - self.mean.to(x.device, x.dtype)) / self.std.to(x.device, x.dtype)

    def unnormalize(self, x: torch.Tensor) -> torch.Tensor:
        """(..., dim) normalized -> env-scale."""
        return x * self.std.to(x.device, x.dtype) + self.mean.to(x.device, x.dtype)

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {"mean": self.mean.clone(), "std": self.std.clone()}

    @classmethod
    def from_state_dict(cls, d: Mapping[str, torch.Tensor]) -> GaussianNormalizer:
        return cls(d["mean"].float().cpu(), d["std"].float().cpu())


def unnormalize_trajectories(traj: torch.Tensor, normalizer: GaussianNormalizer) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, H, obs+act) normalized segments -> (observations (B, H, obs) env-scale, actions (B, H, act))."""
    od = normalizer.dim
    return normalizer.unnormalize(traj[..., :od]), traj[..., od:]


class SegmentDataset:
    """One domain's data as segments and transitions, on a device, observations normalized.

    Attributes (tensors on ``device``): ``obs``/``next_obs`` (N, obs_dim) normalized, ``act`` (N, act_dim),
    ``rew`` (N,), ``starts`` (M,) valid segment start indices, ``seg_return`` (M,) =
    sum_{t<H} gamma^t r_{start+t}, ``rtg`` (M,) = discounted return-to-go from ``start`` to the end
    of its episode, plus, for an episode cut by a time limit rather than terminated, the tail
    gamma^L r_mean / (1 - gamma) of its mean reward r_mean (L: steps to the cut). ``content_hash``
    identifies the raw data (not the normalizer).
    """

    def __init__(
        self,
        data: Mapping[str, np.ndarray],
        horizon: int,
        normalizer: GaussianNormalizer | None = None,
        gamma: float = 0.99,
        device: str | torch.device = "cpu",
        name: str = "dataset",
    ) -> None:
        validate_dataset(data, name)
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        self.name = name
        self.horizon = int(horizon)
        self.gamma = float(gamma)
        self.content_hash = hash_arrays({k: np.asarray(data[k]) for k in REQUIRED_KEYS})
        obs = np.asarray(data["observations"], np.float32)
        self.normalizer = normalizer if normalizer is not None else GaussianNormalizer.fit(obs)
        if self.normalizer.dim != obs.shape[1]:
            raise ValueError(f"{name}: observations have {obs.shape[1]} dims, the normalizer {self.normalizer.dim}; "
                             "use the normalizer of a prior trained on the same robot")
        rew = np.asarray(data["rewards"], np.float64).reshape(-1)
        bounds = episode_bounds(np.asarray(data["terminals"]), np.asarray(data["timeouts"]))
        starts, rtg_all = [], np.zeros_like(rew)
        self.n_short_episodes = 0
        terminals = np.asarray(data["terminals"], bool)
        for lo, hi in bounds:
            # An episode cut by a time limit would have gone on: its tail is filled with the episode's
            # mean reward, r_mean / (1 - gamma), so the return-to-go does not depend on how far the
            # (unobservable) time limit is. An episode that terminated has no tail.
            acc = 0.0 if terminals[hi - 1] else float(rew[lo:hi].mean()) / (1.0 - self.gamma)
            for i in range(hi - 1, lo - 1, -1):  # discounted return-to-go within the episode
                acc = rew[i] + self.gamma * acc
                rtg_all[i] = acc
            if hi - lo >= horizon:
                starts.append(np.arange(lo, hi - horizon + 1))
            else:
                self.n_short_episodes += 1
        if not starts:
            raise ValueError(f"{name}: no episode is at least H={horizon} steps long, so no segment can be cut")
        starts_np = np.concatenate(starts)
        seg_ret = np.zeros(len(starts_np))
        for t in range(horizon):
            seg_ret += self.gamma**t * rew[starts_np + t]
        self.n_episodes = len(bounds)
        dev = canonical_device(device)
        self.obs = self.normalizer.normalize(torch.as_tensor(obs)).to(dev)
        self.next_obs = self.normalizer.normalize(torch.as_tensor(np.asarray(data["next_observations"], np.float32))).to(dev)
        self.act = torch.as_tensor(np.asarray(data["actions"], np.float32)).to(dev)
        self.rew = torch.as_tensor(rew, dtype=torch.float32).to(dev)
        self.starts = torch.as_tensor(starts_np, dtype=torch.long).to(dev)
        self.seg_return = torch.as_tensor(seg_ret, dtype=torch.float32).to(dev)
        self.rtg = torch.as_tensor(rtg_all[starts_np], dtype=torch.float32).to(dev)
        self._offsets = torch.arange(horizon, device=dev)

    @property
    def obs_dim(self) -> int:
        return int(self.obs.shape[1])

    @property
    def act_dim(self) -> int:
        return int(self.act.shape[1])

    @property
    def transition_dim(self) -> int:
        return self.obs_dim + self.act_dim

    @property
    def device(self) -> torch.device:
        return self.obs.device

    def __len__(self) -> int:
        """Number of segments."""
        return int(self.starts.shape[0])

    def segments(self, seg_idx: torch.Tensor) -> torch.Tensor:
        """(B,) segment indices -> (B, H, obs_dim + act_dim) normalized segments."""
        rows = self.starts[seg_idx][:, None] + self._offsets[None, :]
        return torch.cat([self.obs[rows], self.act[rows]], dim=-1)

    def sample_segment_idx(self, batch: int, generator: torch.Generator | None = None) -> torch.Tensor:
        return torch.randint(len(self), (batch,), generator=generator, device=self.device)

    def sample_segments(self, batch: int, generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Random segments and their return targets: ((B, H, D), seg_return (B,), rtg (B,))."""
        idx = self.sample_segment_idx(batch, generator)
        return self.segments(idx), self.seg_return[idx], self.rtg[idx]

    def sample_transitions(self, batch: int, generator: torch.Generator | None = None) -> tuple[torch.Tensor, ...]:
        """Random transitions: (s (B, obs) normalized, a (B, act), s' (B, obs) normalized)."""
        i = torch.randint(int(self.obs.shape[0]), (batch,), generator=generator, device=self.device)
        return self.obs[i], self.act[i], self.next_obs[i]
