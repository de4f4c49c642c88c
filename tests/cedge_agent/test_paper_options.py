"""The options through which the `paper` preset is the paper's method: the prior's plain
tau_0-regression without a mask channel, E3's sign, the return energy's union batches, and every
guidance step held to the step's own noise scale."""

import dataclasses

import pytest
import torch
from helpers import rollout_dataset

from cedge_agent.config import GuidanceConfig
from cedge_agent.experiments.presets import make_config, preset_config
from cedge_agent.models import energies as energies_module
from cedge_agent.models.data import SegmentDataset
from cedge_agent.models.diffusion import CosineSchedule, TrajectoryPrior, prior_loss
from cedge_agent.models.energies import EnergySet, PolicyEnergy, energy_losses
from cedge_agent.sampling.sampler import GuidedSampler

pytestmark = pytest.mark.usefixtures("single_thread")


def test_the_paper_preset_resolves_to_the_papers_choices():
    c = preset_config("paper", "HalfCheetah-gravity-0.5", method="cedge-planner").cedge
    assert (c.prior.uncond_prob, c.prior.mask_channel) == (1.0, False)
    assert (c.guidance.policy_energy, c.guidance.policy_state_grad, c.guidance.guidance_clip) == ("log_likelihood", True, None)
    assert (c.guidance.step_limit, c.energy.return_batches, c.guidance.guidance_scale) == ("noise", "union", 1.0)
    cpu = preset_config("cpu", "HalfCheetah-gravity-0.5", method="cedge-planner").cedge
    assert (cpu.prior.mask_channel, cpu.guidance.policy_energy, cpu.guidance.step_limit) == (True, "neg_log_likelihood", "none")


def test_a_prior_without_mask_channel_trains_by_plain_mse_on_every_entry():
    cfg = make_config("smoke", "HalfCheetah")
    pc = dataclasses.replace(cfg.prior, uncond_prob=1.0, mask_channel=False)
    data = SegmentDataset(rollout_dataset(n_episodes=2, ep_len=20), pc.horizon)
    prior = TrajectoryPrior(pc, data.obs_dim, data.act_dim, data.normalizer)
    first = prior.model.downs[0][0]
    in_ch = next(m for m in first.modules() if isinstance(m, torch.nn.Conv1d) or hasattr(m, "in_channels")).in_channels
    assert in_ch == data.obs_dim + data.act_dim  # no extra known-mask input
    x0 = data.segments(torch.arange(8))
    gen = torch.Generator().manual_seed(0)
    loss = prior_loss(prior, x0, gen)
    gen = torch.Generator().manual_seed(0)  # the same draws, by hand: k, noise, then the conditioning draw
    sched = prior.schedule()
    k = torch.randint(1, sched.n_timesteps + 1, (8,), generator=gen)
    noise = torch.randn(x0.shape, generator=gen)
    plain = (prior.denoise(sched.q_sample(x0, k, noise), k.float()) - x0).pow(2).mean()
    torch.testing.assert_close(loss, plain)


def test_the_papers_policy_energy_is_the_log_likelihood_itself():
    pe = PolicyEnergy(3, 2, hidden=8)
    x = torch.randn(4, 5, 5)
    torch.testing.assert_close(pe(x, sign=1.0), -pe(x))
    assert torch.allclose(pe(x, sign=1.0), pe.policy.log_prob(x[..., :3], x[..., 3:]).float().sum(-1))


def test_union_batches_draw_the_return_energys_segments_by_dataset_size(monkeypatch):
    cfg = make_config("smoke", "HalfCheetah")
    src = SegmentDataset(rollout_dataset(n_episodes=6, ep_len=40, seed=0), 4)
    trg = SegmentDataset(rollout_dataset(n_episodes=1, ep_len=40, seed=9), 4)
    prior = TrajectoryPrior(cfg.prior, src.obs_dim, src.act_dim, src.normalizer)
    seen = []
    monkeypatch.setattr(energies_module, "return_loss", lambda es, prior, x0, y, gen: seen.append(x0) or x0.sum() * 0)
    source_rows = src.segments(torch.arange(len(src))).flatten(1)
    share = {}
    for mode in ("balanced", "union"):
        es = EnergySet(dataclasses.replace(cfg.energy, return_batches=mode), prior)
        seen.clear()
        energy_losses(es, prior, src, trg, lambda d: d.seg_return, 4000, torch.Generator().manual_seed(2))
        rows = seen[0].flatten(1)
        share[mode] = float((torch.cdist(rows, source_rows, compute_mode="donot_use_mm_for_euclid_dist").min(dim=1).values < 1e-6).float().mean())
    assert share["balanced"] == 0.5
    assert abs(share["union"] - len(src) / (len(src) + len(trg))) < 0.03


def test_the_noise_step_limit_holds_every_guided_step_to_the_steps_noise_scale():
    sched = CosineSchedule(5)
    huge = lambda x, level: 1e4 * x.pow(2).flatten(1).sum(1)  # noqa: E731  (a gradient far beyond any noise)
    moved = {}
    for limit in ("none", "noise"):
        g = GuidanceConfig(temperature=0.0, guidance_clip=None, guidance_scale=1.0, step_limit=limit)
        s = GuidedSampler(lambda x, k, m: torch.zeros_like(x), sched, 2, 1, 1, {"e": (1.0, huge)}, g)
        free = torch.ones(1, 2, 2)
        x = torch.full((3, 2, 2), 0.5)
        for k in (5, 3, 2):
            coef = s._coef[k]
            level = torch.full((1,), float(k))
            guided = s._step(x, level, torch.zeros(3, 2, 1), free, coef, None, None, guide=True)
            plain = s._step(x, level, torch.zeros(3, 2, 1), free, coef, None, None, guide=False)
            rms = (guided - plain).pow(2).mean(dim=(1, 2)).sqrt()
            moved[(limit, k)] = (rms, coef[5] ** 0.5)
    for k in (5, 3, 2):
        rms, noise_std = moved[("noise", k)]
        assert torch.all(rms <= noise_std * (1 + 1e-5)), (k, rms, noise_std)
        assert torch.all(moved[("none", k)][0] > 10 * noise_std)
