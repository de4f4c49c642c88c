"""Every trained piece on every device this machine has: CPU always, CUDA where present (skipped
elsewhere). Devices are named as a user names them ("cuda", not "cuda:0")."""

import warnings

import pytest
import torch
from helpers import rollout_dataset

from cedge_agent.experiments.presets import make_config
from cedge_agent.learners.iql import IQLConfig, train_iql
from cedge_agent.models.energies import train_energies
from cedge_agent.models.rewards import RewardConfig, train_reward_model
from cedge_agent.sampling.sampler import GuidedSampler
from cedge_agent.training.prior import train_prior

pytestmark = pytest.mark.usefixtures("single_thread")
DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device"))]


@pytest.fixture(scope="module")
def data():
    return rollout_dataset(n_episodes=2, ep_len=30, seed=0), rollout_dataset(n_episodes=2, ep_len=30, seed=5)


@pytest.mark.parametrize("device", DEVICES)
def test_prior_energies_and_guided_sampling(tmp_path, data, device):
    src, trg = data
    cfg = make_config("smoke", "HalfCheetah")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        prior = train_prior(src, cfg, str(tmp_path), steps=4, device=device, progress=False)
        energies = train_energies(src, trg, prior, cfg, str(tmp_path), device=device, steps=4, progress=False)
    sampler = GuidedSampler.from_models(prior, energies, cfg.guidance)
    out = sampler.sample(n=3, generator=torch.Generator(device=sampler.device).manual_seed(0))
    assert out.trajectories.shape == (3, cfg.prior.horizon, prior.transition_dim)
    assert out.trajectories.device.type == torch.device(device).type
    assert torch.isfinite(out.trajectories).all()


@pytest.mark.parametrize("device", DEVICES)
def test_reward_model_and_iql(tmp_path, data, device):
    src, trg = data
    model = train_reward_model([src, trg], RewardConfig(steps=4, log_every=2, checkpoint_every=2, hidden_dim=16),
                               tmp_path / "reward", device=device, progress=False)
    assert next(model.parameters()).device.type == torch.device(device).type
    cfg = IQLConfig(hidden_dim=16, batch_size=16, max_steps=4, log_every=2, checkpoint_every=2, eval_every=0)
    learner = train_iql([src], tmp_path / "iql", cfg, device=device, progress=False, export=False)
    assert learner.step == 4
