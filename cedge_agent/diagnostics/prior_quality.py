"""How physical a trajectory prior is: its samples replayed through the true simulator.

``model_error``: segments are sampled unguided (DDPM, temperature 1) from a fixed set of first
states of the data, cut into transitions (s_t, a_t, s_{t+1}) and each s_{t+1} is compared with the
true simulator's next observation from (s_t, a_t): the RMSE over observation dimensions in raw
units, averaged over the transitions whose s_t fixes the simulator state exactly. It is the same
yardstick as the synthetic-data report, measured against the world the prior was trained on (the
source world), so it can be compared with a target's dynamics gap (source data replayed in the
target world).

``a0_error_k1``: mean squared error of the denoiser's estimate of the first action at the last
noise level (k = 1) on data segments with their first state inpainted. A planner executes a_0, so
this ten-second check tells whether a prior can plan at all.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from cedge_agent.config import GuidanceConfig
from cedge_agent.models.data import SegmentDataset, unnormalize_trajectories
from cedge_agent.models.diffusion import TrajectoryPrior, first_state_mask
from cedge_agent.sampling.sampler import GuidedSampler
from cedge_agent.sampling.synthetic import dynamics_error, segments_to_transitions


@dataclass
class PriorProbe:
    """A fixed set of data segments (first states and clean segments) to measure a prior on.

    ``task``: the world whose true simulator judges the samples (the source world of the data).
    """

    task: str
    segments: torch.Tensor  # (N, H, C) normalized data segments
    seed: int = 0

    @classmethod
    def from_dataset(cls, data: SegmentDataset, task: str, n: int = 256, seed: int = 0) -> PriorProbe:
        if n < 1:
            raise ValueError(f"model_error_states must be >= 1, got {n}")
        gen = torch.Generator(device=data.device)
        gen.manual_seed(seed)
        idx = data.sample_segment_idx(n, gen)
        return cls(task, data.segments(idx), seed)

    @torch.no_grad()
    def model_error(self, prior: TrajectoryPrior) -> float:
        """Mean RMSE of generated transitions against the true simulator of ``task`` (raw units)."""

        od = prior.obs_dim
        sampler = GuidedSampler(prior.denoise, prior.schedule(), prior.horizon, od, prior.act_dim, None,
                                GuidanceConfig(temperature=1.0), prior.device)
        gen = torch.Generator(device=prior.device)
        gen.manual_seed(self.seed + 1)
        x = sampler.sample(first_obs=self.segments[:, 0, :od].to(prior.device), generator=gen).trajectories
        obs, act = unnormalize_trajectories(x, prior.normalizer)
        return self.segment_error(obs.cpu().numpy(), act.cpu().numpy())

    def segment_error(self, observations: np.ndarray, actions: np.ndarray) -> float:
        """Mean RMSE of the transitions inside env-scale segments (B, H, obs), (B, H, act) against
        the true simulator of ``task``, over the transitions whose state is exact."""

        tr = segments_to_transitions(observations, actions)
        return float(dynamics_error(self.task, tr, max_transitions=len(tr["observations"]))["mean_rmse"])

    @torch.no_grad()
    def a0_error_k1(self, prior: TrajectoryPrior) -> float:
        """MSE of the denoised first action at k = 1 (first state inpainted), action units."""
        x0 = self.segments.to(prior.device)
        b, od = x0.shape[0], prior.obs_dim
        sched = prior.schedule()
        gen = torch.Generator(device=prior.device)
        gen.manual_seed(self.seed + 2)
        k = torch.ones(b, dtype=torch.long, device=prior.device)
        noise = torch.randn(x0.shape, generator=gen, device=prior.device)
        known, ch = first_state_mask(b, prior.horizon, od, prior.transition_dim, None, prior.device)
        xk = torch.where(known, x0, sched.q_sample(x0, k, noise))
        pred = prior.denoise(xk, k.float(), ch).float()
        return float((pred[:, 0, od:] - x0[:, 0, od:]).pow(2).mean())


def source_task(robot: str) -> str:
    """The source world of a robot: the world a prior's source data come from."""
    return f"{robot}-source"


def replayed_gap(task: str, data, n: int = 2000, seed: int = 0) -> float:
    """A target's dynamics gap: mean RMSE of source transitions replayed in the target world."""

    return float(dynamics_error(task, {k: np.asarray(data[k]) for k in ("observations", "actions", "next_observations")},
                                max_transitions=n, seed=seed)["mean_rmse"])
