"""bfloat16 only where the hardware runs it natively: presets, the sampler and the warnings."""

import warnings

import pytest
import torch

from cedge_agent.config import GuidanceConfig
from cedge_agent.experiments.presets import RunSpec, make_config, resolve_config
from cedge_agent.runtime import precision


@pytest.fixture(params=["1", "0"])
def native(request, monkeypatch):
    monkeypatch.setenv(precision.ENV_OVERRIDE, request.param)
    return request.param == "1"


def test_the_cpu_preset_asks_for_bfloat16_only_where_it_is_native(native):
    want = "bfloat16" if native else "float32"
    cfg = make_config("cpu", "Walker2d")
    assert (cfg.prior.dtype, cfg.guidance.dtype) == (want, want)
    run = resolve_config(RunSpec(task="HalfCheetah-gravity-0.5", method="cedge-policy", preset="cpu"))
    assert (run.cedge.prior.dtype, run.cedge.guidance.dtype, run.bosa.matmul_dtype) == (want, want, want)
    # the paper preset (meant for a GPU) and explicit overrides are left alone
    assert make_config("paper", "Walker2d").prior.dtype == "float32"
    forced = resolve_config(RunSpec(task="HalfCheetah-gravity-0.5", method="cedge-planner", preset="cpu"),
                            ["cedge.prior.dtype=bfloat16"])
    assert forced.cedge.prior.dtype == "bfloat16"


def test_the_sampler_falls_back_to_float32_where_bfloat16_is_emulated(native):
    from cedge_agent.models.diffusion import CosineSchedule
    from cedge_agent.sampling.sampler import GuidedSampler

    def denoise(x, k, known=None):
        return x * 0.5

    g = GuidanceConfig(dtype="bfloat16", n_candidates=2)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        precision._warn_once.cache_clear()
        sampler = GuidedSampler(denoise, CosineSchedule(5), 4, 3, 2, guidance=g)
    assert sampler.dtype == ("bfloat16" if native else "float32")
    assert sampler._autocast().fast_dtype == torch.bfloat16
    assert sampler._autocast()._enabled is native
    assert any("emulated" in str(w.message) for w in caught) is not native


def test_training_in_emulated_bfloat16_warns_and_float32_does_not(monkeypatch):
    monkeypatch.setenv(precision.ENV_OVERRIDE, "0")
    with pytest.warns(RuntimeWarning, match="prior training.*emulates it"):
        precision.warn_if_emulated("bfloat16", "cpu", "prior training")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        precision.warn_if_emulated("float32", "cpu", "prior training")
        monkeypatch.setenv(precision.ENV_OVERRIDE, "1")
        precision.warn_if_emulated("bfloat16", "cpu", "prior training")


def test_a_bad_override_is_refused_by_name(monkeypatch):
    monkeypatch.setenv(precision.ENV_OVERRIDE, "yes")
    with pytest.raises(ValueError, match="CEDGE_NATIVE_BF16='yes'"):
        precision.native_bfloat16("cpu")


def test_the_hardware_check_without_override_matches_onednn(monkeypatch):
    monkeypatch.delenv(precision.ENV_OVERRIDE, raising=False)
    assert precision.native_bfloat16("cpu") is bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    assert precision.preset_dtype("cpu") == ("bfloat16" if precision.native_bfloat16("cpu") else "float32")


def test_the_quickstart_budget_follows_the_precision(native):
    from cedge_agent.experiments.presets import preset_config

    qs = preset_config("quickstart", "HalfCheetah-gravity-0.5")
    want = (1_500, 1_500, 2) if native else (1_000, 1_000, 3)
    assert (qs.cedge.prior.steps, qs.cedge.energy.steps, qs.planner_replan_every) == want
    assert qs.cedge.prior.dtype == ("bfloat16" if native else "float32")
