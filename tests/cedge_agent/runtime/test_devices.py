"""Device names made canonical at the edge, and random states carried across device kinds."""

import dataclasses
import warnings

import pytest
import torch
from helpers import rollout_dataset

from cedge_agent.experiments.grid import cpu_argv
from cedge_agent.experiments.presets import make_config
from cedge_agent.models.data import SegmentDataset
from cedge_agent.runtime.devices import canonical_device, restore_generator
from cedge_agent.training.prior import train_prior

pytestmark = pytest.mark.usefixtures("single_thread")
CUDA_STATE_BYTES = 16  # a CUDA (Philox) generator's state: seed and offset


def test_cuda_without_an_index_names_the_current_device():
    assert str(canonical_device("cuda")) == "cuda:0" or torch.cuda.is_available()
    assert canonical_device("cuda") == canonical_device(f"cuda:{canonical_device('cuda').index}")
    assert canonical_device("cuda:1") == torch.device("cuda", 1)
    assert canonical_device("cpu") == torch.device("cpu")


def test_a_fitting_state_resumes_the_stream_exactly():
    gen = torch.Generator().manual_seed(3)
    torch.rand(5, generator=gen)
    state, expected = gen.get_state(), torch.rand(4, generator=gen)
    fresh = torch.Generator().manual_seed(99)
    assert restore_generator(fresh, state, reseed=7, where="ckpt")
    assert torch.equal(torch.rand(4, generator=fresh), expected)


def test_a_state_no_generator_writes_is_refused_as_damaged():
    with pytest.raises(ValueError, match="no generator writes"):
        restore_generator(torch.Generator(), torch.zeros(7, dtype=torch.uint8), reseed=1, where="ckpt")


def test_a_state_of_another_device_kind_reseeds_with_a_warning():
    gen = torch.Generator()
    with pytest.warns(RuntimeWarning, match="another kind of device"):
        assert not restore_generator(gen, torch.zeros(CUDA_STATE_BYTES, dtype=torch.uint8), reseed=7, where="ckpt")
    assert torch.equal(torch.rand(3, generator=gen), torch.rand(3, generator=torch.Generator().manual_seed(7)))


def test_a_prior_checkpoint_from_another_device_kind_resumes(tmp_path):
    src = rollout_dataset(n_episodes=2, ep_len=30, seed=0)
    cfg = make_config("smoke", "HalfCheetah")
    cfg = dataclasses.replace(cfg, prior=dataclasses.replace(cfg.prior, steps=20, ckpt_every=10, log_every=10))
    run = str(tmp_path / "prior")
    train_prior(src, cfg, run, steps=20, progress=False)
    ckpt = f"{run}/prior_ckpt.pt"
    state = torch.load(ckpt, weights_only=True)
    state["gen"] = torch.zeros(CUDA_STATE_BYTES, dtype=torch.uint8)  # as a GPU run saves it
    state["step"] = 10
    torch.save(state, ckpt)
    with pytest.warns(RuntimeWarning, match="another kind of device"):
        prior = train_prior(src, cfg, run, steps=20, progress=False)
    assert prior.steps_trained == 20


def test_a_dataset_on_cuda_0_trains_under_the_name_cuda(tmp_path):
    if not torch.cuda.is_available():
        pytest.skip("no CUDA device here; the same comparison runs on canonical CPU devices below")
    src = SegmentDataset(rollout_dataset(n_episodes=2, ep_len=30), 4, device="cuda:0")
    cfg = make_config("smoke", "HalfCheetah")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        train_prior(src, cfg, str(tmp_path), steps=2, device="cuda", progress=False)


def test_a_dataset_device_and_the_training_device_compare_canonically():
    assert SegmentDataset(rollout_dataset(n_episodes=2, ep_len=30), 4, device="cpu").device == canonical_device("cpu")


def test_data_phases_of_a_gpu_grid_run_on_the_cpu():
    argv = ("--task", "T", "--device", "cuda", "--threads", "1")
    assert cpu_argv(argv) == ["--task", "T", "--device", "cpu", "--threads", "1"]
    assert cpu_argv(("--task", "T")) == ["--task", "T"]
