"""The prior's training recipe (warm-up + cosine, first-action weight, bfloat16) and its physics probe."""

from __future__ import annotations

import csv
import dataclasses
import math

import numpy as np
import pytest
import torch
from helpers import rollout_dataset

from cedge_agent.diagnostics.prior_quality import PriorProbe, source_task
from cedge_agent.experiments.presets import make_config
from cedge_agent.models.data import SegmentDataset
from cedge_agent.models.diffusion import TrajectoryPrior, lr_factor, prior_loss
from cedge_agent.training.prior import train_prior

pytestmark = pytest.mark.usefixtures("single_thread")


def test_lr_factor_warms_up_linearly_then_decays_by_cosine_to_the_final_ratio():
    assert [lr_factor(n, 110, 10, 0.1) for n in range(3)] == [0.1, 0.2, 0.3]
    assert lr_factor(9, 110, 10, 0.1) == 1.0
    assert lr_factor(10, 110, 10, 0.1) == pytest.approx(1.0)
    assert lr_factor(60, 110, 10, 0.1) == pytest.approx(0.1 + 0.9 * 0.5)
    assert lr_factor(110, 110, 10, 0.1) == pytest.approx(0.1)
    assert lr_factor(25, 100, 0, 0.0) == pytest.approx(0.5 * (1 + math.cos(math.pi / 4)))


def _prior_and_batch(action_weight: float):
    data = rollout_dataset(n_episodes=2, ep_len=30, seed=1)
    cfg = make_config("smoke", "HalfCheetah")
    pc = dataclasses.replace(cfg.prior, action_weight=action_weight, uncond_prob=0.0)
    seg = SegmentDataset(data, pc.horizon)
    torch.manual_seed(0)
    prior = TrajectoryPrior(pc, seg.obs_dim, seg.act_dim, seg.normalizer)
    return prior, seg.segments(torch.arange(8))


def test_action_weight_weighs_the_first_action_in_the_loss():
    # the same network, noise and levels: the weighted loss is a closed-form mix of the per-entry errors
    prior, x0 = _prior_and_batch(1.0)
    heavy, _ = _prior_and_batch(10.0)
    heavy.load_state_dict(prior.state_dict())
    od, C, H = prior.obs_dim, prior.transition_dim, prior.horizon

    def errors(p):
        gen = torch.Generator().manual_seed(3)
        k = torch.randint(1, p.config.n_timesteps + 1, (8,), generator=gen)
        noise = torch.randn(x0.shape, generator=gen)
        torch.rand(8, generator=gen)  # the conditioning draw of prior_loss
        sched = p.schedule()
        xk = sched.q_sample(x0, k, noise)
        xk[:, 0, :od] = x0[:, 0, :od]
        ch = torch.zeros(8, H, 1)
        ch[:, 0] = 1
        return (p.denoise(xk, k.float(), ch) - x0).pow(2)

    with torch.no_grad():
        e = errors(prior)
        free = torch.ones(8, H, C)
        free[:, 0, :od] = 0
        a0 = e[:, 0, od:].sum()
        rest = (e * free).sum() - a0
        n_a0, n_rest = 8 * (C - od), free.sum() - 8 * (C - od)
        expected = (10 * a0 + rest) / (10 * n_a0 + n_rest)
        got = prior_loss(heavy, x0, torch.Generator().manual_seed(3))
        plain = prior_loss(prior, x0, torch.Generator().manual_seed(3))
    torch.testing.assert_close(got, expected)
    torch.testing.assert_close(plain, (e * free).sum() / free.sum())


def test_bfloat16_recipe_trains_and_logs_the_model_error_at_its_interval(tmp_path):
    data = rollout_dataset(n_episodes=3, ep_len=40, seed=0)
    cfg = make_config("smoke", "HalfCheetah")
    cfg = dataclasses.replace(cfg, prior=dataclasses.replace(
        cfg.prior, dtype="bfloat16", warmup_steps=10, lr_final_ratio=0.1, action_weight=10.0,
        model_error_every=30, model_error_states=16))
    prior = train_prior(data, cfg, str(tmp_path), progress=False)
    assert all(torch.isfinite(p).all() for p in prior.parameters())
    with open(tmp_path / "prior_train.csv") as f:
        rows = list(csv.DictReader(f))
    measured = [r for r in rows if r["model_error"]]
    assert [int(r["step"]) for r in measured] == [30, 60]
    assert all(float(r["model_error"]) > 0 and float(r["a0_error_k1"]) > 0 for r in measured)
    assert float(rows[-1]["lr"]) == pytest.approx(cfg.prior.lr * 0.1, rel=1e-3)


def test_the_probe_scores_real_segments_as_exact_in_their_own_world_and_not_in_a_shifted_one():
    # the yardstick itself: data of a world replayed in that world has (numerically) no error, and a
    # world with half the gravity does not reproduce it
    data = rollout_dataset("HalfCheetah-source", n_episodes=2, ep_len=30, seed=2)
    seg = SegmentDataset(data, 4)
    probe = PriorProbe.from_dataset(seg, source_task("HalfCheetah"), n=12)
    obs = seg.normalizer.unnormalize(probe.segments[..., : seg.obs_dim]).numpy()
    act = probe.segments[..., seg.obs_dim :].numpy()
    assert probe.segment_error(obs, act) < 1e-4
    shifted = PriorProbe(task="HalfCheetah-gravity-0.5", segments=probe.segments)
    assert shifted.segment_error(obs, act) > 1e-3
    assert np.isfinite(probe.a0_error_k1(TrajectoryPrior(make_config("smoke").prior, seg.obs_dim, seg.act_dim,
                                                          seg.normalizer)))
