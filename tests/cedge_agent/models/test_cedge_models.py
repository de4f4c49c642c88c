"""Smoke training, provenance checks, domain-energy direction, network exactness, bf16 agreement."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from helpers import rollout_dataset, smoke_models, toy_dynamics_dataset

from cedge_agent.config import GuidanceConfig
from cedge_agent.experiments.presets import make_config
from cedge_agent.models.data import GaussianNormalizer, SegmentDataset
from cedge_agent.models.diffusion import TrajectoryPrior, prior_loss
from cedge_agent.models.energies import DomainEnergy, EnergySet, train_energies
from cedge_agent.models.nets import TemporalConv, TemporalDown, TemporalUnet, TemporalUp, conv_path
from cedge_agent.sampling.sampler import GuidedSampler
from cedge_agent.training.prior import train_prior

pytestmark = pytest.mark.usefixtures("single_thread")


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    d = tmp_path_factory.mktemp("cedge")
    src, trg, cfg, prior, es = smoke_models(str(d / "run"))
    return {"dir": d, "src": src, "trg": trg, "cfg": cfg, "prior": prior, "energies": es}


def test_smoke_training_reduces_the_prior_loss(trained):
    cfg, prior = trained["cfg"], trained["prior"]
    seg = SegmentDataset(trained["src"], cfg.prior.horizon, prior.normalizer)
    x0 = seg.segments(torch.arange(len(seg)))
    torch.manual_seed(cfg.seed)
    fresh = TrajectoryPrior(cfg.prior, prior.obs_dim, prior.act_dim, prior.normalizer)
    with torch.no_grad():
        before = prior_loss(fresh, x0, torch.Generator().manual_seed(0)).item()
        after = prior_loss(prior, x0, torch.Generator().manual_seed(0)).item()
    assert after < 0.9 * before, (before, after)


def test_smoke_training_reduces_the_energy_losses(trained):
    import csv
    rows = list(csv.DictReader(open(trained["dir"] / "run" / "energies_train.csv")))
    first, last = rows[0], rows[-1]
    assert float(last["policy_nll"]) < float(first["policy_nll"])
    assert float(last["domain_loss"]) < float(first["domain_loss"])
    assert int(last["step"]) == trained["cfg"].energy.steps


def test_artifacts_round_trip_and_resume_is_a_no_op(trained):
    d, prior = trained["dir"], trained["prior"]
    loaded = TrajectoryPrior.load(str(d / "run" / "prior"))
    assert loaded.content_hash() == prior.content_hash()
    # a second call finds the final checkpoint and returns the same weights without training
    again = train_prior(trained["src"], trained["cfg"], str(d / "run"), progress=False)
    assert again.content_hash() == prior.content_hash()
    with pytest.raises(ValueError, match="another prior config"):
        train_prior(trained["src"], dataclasses.replace(trained["cfg"], seed=9), str(d / "run"), progress=False)


def test_energies_refuse_a_different_prior(trained, tmp_path):
    cfg = trained["cfg"]
    other = TrajectoryPrior(cfg.prior, 17, 6, trained["prior"].normalizer)  # other weights
    with pytest.raises(ValueError, match="trained against prior"):
        EnergySet.load(str(trained["dir"] / "run" / "energies"), other)
    with pytest.raises(ValueError, match="trained against prior"):
        GuidedSampler.from_models(other, trained["energies"])
    ok = EnergySet.load(str(trained["dir"] / "run" / "energies"), trained["prior"])
    assert ok.content_hash() == trained["energies"].content_hash()


def test_domain_energy_gradient_points_toward_target_dynamics():
    # source: s' = s + 0.1 a; target: s' = s + 0.1 a + 0.3. Between the two, -dE1/ds' must point
    # toward the target's successor (positive), and E1 must be lower for target-like transitions.
    torch.manual_seed(0)
    src, trg = toy_dynamics_dataset(0.0, seed=0), toy_dynamics_dataset(0.3, seed=1)
    norm = GaussianNormalizer.fit(src["observations"])
    ds_s, ds_t = SegmentDataset(src, 2, norm), SegmentDataset(trg, 2, norm)
    dom = DomainEnergy(1, 1, hidden=64)
    opt = torch.optim.Adam(dom.parameters(), lr=3e-3)
    gen = torch.Generator().manual_seed(0)
    for _ in range(400):
        loss = dom.loss(ds_s.sample_transitions(128, gen), ds_t.sample_transitions(128, gen))
        opt.zero_grad(); loss.backward(); opt.step()
    s = torch.linspace(-1, 1, 9)
    a = torch.zeros(9)
    s2_mid = s + 0.15
    x = torch.stack([norm.normalize(s[:, None])[:, 0], a, norm.normalize(s2_mid[:, None])[:, 0], torch.zeros(9)], 1)
    x = x.view(9, 2, 2).requires_grad_(True)
    (g,) = torch.autograd.grad(dom(x).sum(), x)
    assert (-g[:, 1, 0] > 0).all(), (-g[:, 1, 0])
    xs = x.detach().clone(); xs[:, 1, 0] = norm.normalize(s[:, None])[:, 0]
    xt = x.detach().clone(); xt[:, 1, 0] = norm.normalize((s + 0.3)[:, None])[:, 0]
    assert (dom(xt) < dom(xs)).all()


@pytest.mark.parametrize("length", [1, 2, 3, 4, 8])
def test_matmul_convolutions_equal_torch_convolutions(length):
    torch.manual_seed(length)
    x = torch.randn(3, length, 6)
    c, d, u = TemporalConv(6, 7, 5), TemporalDown(6), TemporalUp(6)
    xt = x.transpose(1, 2)
    torch.testing.assert_close(c(x), F.conv1d(xt, c.weight, c.bias, padding=2).transpose(1, 2))
    torch.testing.assert_close(d(x), F.conv1d(xt, d.weight, d.bias, stride=2, padding=1).transpose(1, 2))
    torch.testing.assert_close(u(x), F.conv_transpose1d(xt, u.weight, u.bias, stride=2, padding=1).transpose(1, 2))


def test_temporal_conv_takes_torchs_kernel_where_measured_faster_with_the_same_result():
    conv = TemporalConv(32, 48, 5)
    big, small = torch.randn(64, 32, 32, requires_grad=True), torch.randn(4, 32, 32)
    assert conv_path(big, 32, 5) == "conv1d"  # float32 on CPU, long L, enough work
    assert conv_path(small, 32, 5) == "im2col"  # too little work
    assert conv_path(torch.randn(640, 2, 32), 32, 5) == "im2col"  # L = 2: the matmul form drops taps
    assert conv_path(big.double(), 32, 5) == "im2col"
    assert conv_path(torch.randn(640, 32, 32), 32, 1) == "im2col"  # 1x1: a plain matmul
    with torch.autocast("cpu", torch.bfloat16):
        assert conv_path(big, 32, 5) == "im2col"
    # both kernels compute the same convolution, forward and backward
    y = conv(big)
    assert torch.equal(y, conv.native(big)) and not torch.equal(y, conv.im2col(big))  # forward took conv1d
    assert torch.equal(conv(small), conv.im2col(small))
    ref = F.conv1d(big.detach().transpose(1, 2), conv.weight, conv.bias, padding=2).transpose(1, 2)
    torch.testing.assert_close(y, ref)
    torch.testing.assert_close(y, conv.im2col(big), rtol=1e-5, atol=1e-5)
    g = torch.randn_like(y)
    gx_native, gw_native = torch.autograd.grad(y, (big, conv.weight), g)
    gx_ours, gw_ours = torch.autograd.grad(conv.im2col(big), (big, conv.weight), g)
    torch.testing.assert_close(gx_native, gx_ours, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(gw_native, gw_ours, rtol=1e-4, atol=1e-3)
    assert y.is_contiguous() and y.shape == (64, 32, 48)


def test_unet_channels_compound_and_shapes_hold():
    cfg = make_config("paper", "HalfCheetah")
    assert cfg.prior.channels() == (32, 128, 256) and cfg.prior.horizon == 4
    w = make_config("paper", "Walker2d")
    assert w.prior.channels() == (32, 64, 128, 256) and w.prior.horizon == 32
    net = TemporalUnet(4, 23, (32, 128, 256))
    widths = [blk[0].block1.conv.out_channels for blk in net.downs]
    assert widths == [32, 128, 256]
    assert net(torch.randn(5, 4, 23), torch.full((5,), 3.0)).shape == (5, 4, 23)
    assert cfg.energy.steps == 200_000 and cfg.prior.steps == 500_000 and cfg.prior.ema_decay == 0.9999
    assert cfg.guidance.temperature == 0.5 and cfg.guidance.lambda_policy == 0.1 and cfg.prior.n_timesteps == 20


BF16_TOL = 0.1  # max |a_bf16 - a_fp32| over first actions; mean |tau_bf16 - tau_fp32| < BF16_TOL / 2


# the cpu preset samples in bfloat16 through the compiled step (where bfloat16 is native): hold that
# one to the tolerance too (slow: a compilation takes minutes on a 2-core AVX2 CPU)
@pytest.mark.parametrize("compiled", [False, pytest.param(True, marks=pytest.mark.slow)])
def test_bfloat16_samples_match_float32_within_tolerance(trained, monkeypatch, compiled):
    monkeypatch.setenv("CEDGE_NATIVE_BF16", "1")  # bfloat16 even where it is emulated: its numerics are the subject
    prior, es = trained["prior"], trained["energies"]
    first = prior.normalizer.normalize(torch.as_tensor(trained["src"]["observations"][:64]))
    outs = {}
    for dt, comp in (("float32", False), ("bfloat16", compiled)):
        s = GuidedSampler.from_models(prior, es, GuidanceConfig(dtype=dt, compile=comp))
        assert s.dtype == dt
        outs[dt] = s.sample(first_obs=first, generator=torch.Generator().manual_seed(0)).trajectories
    diff = (outs["bfloat16"] - outs["float32"]).abs()
    assert diff[:, 0, 17:].max() < BF16_TOL, (compiled, diff[:, 0, 17:].max())
    assert diff.mean() < BF16_TOL / 2, (compiled, diff.mean())


@pytest.mark.parametrize("length,channels", [(1, 16), (2, 32), (5, 16)])
def test_fused_group_norm_mish_equals_the_reference_forward_and_backward(length, channels):
    # the fused op must equal Mish(GroupNorm) of torch, values and all three gradients, to
    # float32 rounding; and its hand-written backward must pass a float64 numerical gradcheck
    from cedge_agent.models.nets import group_norm_mish
    torch.manual_seed(length)
    x = (torch.randn(6, length, channels) * 3 + 1).requires_grad_(True)
    w = (torch.randn(channels) + 1).requires_grad_(True)
    b = torch.randn(channels).requires_grad_(True)
    go = torch.randn(6, length, channels)
    ref = F.mish(F.group_norm(x.transpose(1, 2), 4, w, b, 1e-5).transpose(1, 2))
    out = group_norm_mish(x, w, b, 4)
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-5)
    g_ref = torch.autograd.grad(ref, (x, w, b), go)
    g_out = torch.autograd.grad(out, (x, w, b), go)
    for a, r in zip(g_out, g_ref):
        torch.testing.assert_close(a, r, rtol=1e-4, atol=1e-4)
    xd, wd, bd = (t.detach().double().requires_grad_(True) for t in (x[:2], w, b))
    assert torch.autograd.gradcheck(lambda x_, w_, b_: group_norm_mish(x_, w_, b_, 4), (xd, wd, bd))


def test_fast_mish_equals_torch_mish_without_overflow():
    from cedge_agent.models.nets import mish
    x = torch.linspace(-60.0, 100.0, 20001)
    y = mish(x)
    assert torch.isfinite(y).all()
    torch.testing.assert_close(y, F.mish(x), rtol=1e-5, atol=2e-6)


def test_one_exp_mish_and_its_derivative_match_the_float64_closed_form():
    # the fused norm's Mish (one exp per entry) against y tanh(softplus(y)) and its autograd
    # derivative in float64, across the range where exp overflows; the input is left untouched
    from cedge_agent.models.nets import _mish_and_grad
    y = torch.cat([torch.linspace(-100.0, 100.0, 40001), torch.tensor([-1e4, -88.5, 0.0, 20.0, 88.8, 1e4])])
    y_copy = y.clone()
    out_only, none = _mish_and_grad(y, need_grad=False)
    out, grad = _mish_and_grad(y, need_grad=True)
    assert none is None and torch.equal(y, y_copy)
    yd = y.double().requires_grad_(True)
    ref = yd * torch.tanh(F.softplus(yd))
    (ref_grad,) = torch.autograd.grad(ref.sum(), yd)
    for o in (out_only, out):
        assert torch.isfinite(o).all()
        torch.testing.assert_close(o.double(), ref.detach(), rtol=1e-5, atol=2e-6)
    assert torch.isfinite(grad).all()
    torch.testing.assert_close(grad.double(), ref_grad, rtol=1e-5, atol=2e-6)


def test_temporal_linear_is_one_flat_matmul_equal_to_f_linear():
    # (B, L, K) inputs, contiguous or not, give F.linear's values; the 1x1 convolution's input
    # gradient under torch.func.grad (the guidance's path) equals its closed form 2 W^T (W x + b)
    from cedge_agent.models.nets import _linear_blc
    torch.manual_seed(0)
    w, b = torch.randn(7, 5), torch.randn(7)
    x = torch.randn(4, 5, 6).transpose(1, 2)  # (4, 6, 5), not contiguous
    torch.testing.assert_close(_linear_blc(x, w, b), F.linear(x, w, b))
    conv = TemporalConv(5, 7, 1).requires_grad_(False)
    eager = torch.func.grad(lambda t: conv(t).pow(2).sum())(x)
    ref = 2 * F.linear(F.linear(x, conv.weight[:, :, 0], conv.bias), conv.weight[:, :, 0].T)
    torch.testing.assert_close(eager, ref)


def test_conv_matrix_cache_follows_weight_updates():
    # frozen weights reuse a cached matmul matrix; an in-place update or load_state_dict must be seen
    conv = TemporalConv(6, 7, 5).requires_grad_(False)
    x = torch.randn(3, 4, 6)
    ref = lambda: F.conv1d(x.transpose(1, 2), conv.weight, conv.bias, padding=2).transpose(1, 2)  # noqa: E731
    with torch.no_grad():
        torch.testing.assert_close(conv(x), ref())
        conv.weight.mul_(-2.0)
        torch.testing.assert_close(conv(x), ref())
        other = TemporalConv(6, 7, 5)
        conv.load_state_dict(other.state_dict())
        torch.testing.assert_close(conv(x), ref())
        with torch.autocast("cpu", dtype=torch.bfloat16):
            yb = conv(x)
    assert yb.dtype == torch.bfloat16
    torch.testing.assert_close(yb.float(), ref(), rtol=0.05, atol=0.05)


def test_narrower_return_energy_round_trips_and_bad_width_is_refused(tmp_path):
    cfg = make_config("cpu", "HalfCheetah")
    assert cfg.energy.return_base_channels == 16 and make_config("paper").energy.return_base_channels is None
    prior = TrajectoryPrior(cfg.prior, 17, 6, GaussianNormalizer(torch.zeros(17), torch.ones(17)))
    es = EnergySet(cfg.energy, prior)
    widths = [blk[0].block1.conv.out_channels for blk in es.ret.net.blocks]
    assert widths == [16, 64, 128]
    paper = EnergySet(make_config("paper").energy, prior)
    assert [blk[0].block1.conv.out_channels for blk in paper.ret.net.blocks] == [32, 128, 256]
    es.save(str(tmp_path / "e"))
    back = EnergySet.load(str(tmp_path / "e"), prior)
    x = torch.randn(4, 4, 23)
    with torch.no_grad():
        torch.testing.assert_close(back.ret(x, torch.full((1,), 3.0)), es.ret(x, torch.full((1,), 3.0)))
    with pytest.raises(ValueError, match="return_base_channels=12"):
        EnergySet(dataclasses.replace(cfg.energy, return_base_channels=12), prior)


def test_default_return_width_leaves_the_config_json_and_energy_metadata_unchanged():
    # artifacts and resumable checkpoints written before return_base_channels existed must still
    # hash/resume: the field is absent from the JSON at its default and present when set
    cfg = make_config("paper")
    assert "return_base_channels" not in cfg.to_dict()["energy"]
    assert make_config("cpu").to_dict()["energy"]["return_base_channels"] == 16
    from cedge_agent.config import CEDGEConfig
    assert CEDGEConfig.from_dict(make_config("cpu").to_dict()) == make_config("cpu")
    prior = TrajectoryPrior(cfg.prior, 17, 6, GaussianNormalizer(torch.zeros(17), torch.ones(17)))
    assert "return_base_channels" not in EnergySet(cfg.energy, prior).metadata()["config"]


def test_policy_energy_can_guide_actions_only():
    """state_grad=False: zero gradient on the states, the same gradient on the actions, same value."""
    from cedge_agent.models.energies import PolicyEnergy

    torch.manual_seed(0)
    e3 = PolicyEnergy(5, 3, hidden=16)
    x = torch.randn(4, 6, 8, requires_grad=True)
    (g_full,) = torch.autograd.grad(e3(x).sum(), x)
    (g_act,) = torch.autograd.grad(e3(x, state_grad=False).sum(), x)
    torch.testing.assert_close(e3(x, state_grad=False), e3(x))
    assert torch.count_nonzero(g_act[..., :5]) == 0 and torch.count_nonzero(g_full[..., :5]) > 0
    torch.testing.assert_close(g_act[..., 5:], g_full[..., 5:])
    # the compiled sampler differentiates with torch.func.grad: the stop-gradient holds there too
    g_func = torch.func.grad(lambda xx: e3(xx, state_grad=False).sum())(x.detach())
    torch.testing.assert_close(g_func, g_act)
    assert GuidanceConfig().policy_state_grad is False


def _toy_noised_energies(steps: int):
    """A noise-conditional domain energy trained by `noised_domain_loss` on the toy worlds
    (target: s' = s + 0.1 a + 0.3): (energies, normalizer, source segments, target segments)."""
    from cedge_agent.config import EnergyConfig
    from cedge_agent.models.energies import noised_domain_loss

    torch.manual_seed(0)
    src, trg = toy_dynamics_dataset(0.0, seed=0), toy_dynamics_dataset(0.3, seed=1)
    cfg = make_config("smoke", "HalfCheetah")
    norm = GaussianNormalizer.fit(src["observations"])
    prior = TrajectoryPrior(cfg.prior, 1, 1, norm)
    es = EnergySet(EnergyConfig(hidden=64, domain_noise=True), prior)
    es._sched = prior.schedule()
    ds_s, ds_t = SegmentDataset(src, prior.horizon, norm), SegmentDataset(trg, prior.horizon, norm)
    opt = torch.optim.Adam(es.domain.parameters(), lr=3e-3)
    gen = torch.Generator().manual_seed(0)
    for _ in range(steps):
        loss = noised_domain_loss(es, prior, ds_s.segments(ds_s.sample_segment_idx(128, gen)),
                                  ds_t.segments(ds_t.sample_segment_idx(128, gen)), gen)
        opt.zero_grad(); loss.backward(); opt.step()
    idx = torch.arange(256)
    return es, prior, ds_s.segments(idx), ds_t.segments(idx)


def test_noised_domain_loss_is_two_cross_entropies_and_the_level_is_an_input():
    es, prior, xs, xt = _toy_noised_energies(0)
    with torch.no_grad():  # logits 0: each classifier's cross-entropy is log 2
        for clf in (es.domain.clf_sas, es.domain.clf_sa):
            clf[-1].weight.zero_(); clf[-1].bias.zero_()
    from cedge_agent.models.energies import noised_domain_loss

    assert noised_domain_loss(es, prior, xs[:8], xt[:8]).item() == pytest.approx(2 * np.log(2), rel=1e-6)
    assert es.domain.clf_sa[0].in_features == 1 + 1 + 1  # s, a and k / T
    plain = DomainEnergy(1, 1, hidden=8)
    assert torch.equal(plain(xs[:4], torch.zeros(1)), plain(xs[:4], torch.full((1,), 20.0)))  # level ignored


def test_noise_conditional_domain_energy_separates_the_worlds_at_low_noise_only():
    es, prior, xs, xt = _toy_noised_energies(400)
    T = prior.config.n_timesteps
    with torch.no_grad():
        clean_gap = (es.domain(xs, torch.zeros(1)) - es.domain(xt, torch.zeros(1))).mean()
        sched = prior.schedule()
        gen = torch.Generator().manual_seed(1)
        gaps = []
        for k in (1, T):
            kk = torch.full((len(xs),), k)
            ns = sched.q_sample(xs, kk, torch.randn(xs.shape, generator=gen))
            nt = sched.q_sample(xt, kk, torch.randn(xt.shape, generator=gen))
            gaps.append((es.domain(ns, kk.float()) - es.domain(nt, kk.float())).mean().item())
    assert clean_gap > 1.0  # target segments have the lower energy
    assert gaps[0] > 0.5 and abs(gaps[1]) < 0.25 * gaps[0]  # at k = T the segments carry no domain signal
    assert not torch.equal(es.domain(xs[:4], torch.zeros(1)), es.domain(xs[:4], torch.full((1,), float(T))))


def test_domain_noise_trains_saves_and_loads_and_leaves_default_hashes_alone(tmp_path):
    import dataclasses as dc

    from cedge_agent.config import energy_dict

    src, trg = rollout_dataset(n_episodes=2, ep_len=30, seed=0), rollout_dataset(n_episodes=2, ep_len=30, seed=5)
    cfg = make_config("smoke", "HalfCheetah")
    assert "domain_noise" not in cfg.to_dict()["energy"] and "domain_noise" not in energy_dict(cfg.energy)
    noised = dc.replace(cfg, energy=dc.replace(cfg.energy, domain_noise=True, steps=30))
    assert noised.to_dict()["energy"]["domain_noise"] is True
    prior = train_prior(src, cfg, str(tmp_path / "p"), steps=20, progress=False)
    es = train_energies(src, trg, prior, noised, str(tmp_path / "e"), progress=False)
    back = EnergySet.load(str(tmp_path / "e" / "energies"), prior)
    assert back.domain.n_timesteps == cfg.prior.n_timesteps and back.content_hash() == es.content_hash()
    x = torch.randn(3, prior.horizon, prior.transition_dim)
    torch.testing.assert_close(back.domain(x, torch.full((1,), 5.0)), es.domain(x, torch.full((1,), 5.0)))


def test_target_dynamics_learns_each_world_scores_segments_and_round_trips(tmp_path):
    import dataclasses as dc

    from cedge_agent.config import energy_dict

    # toy worlds: s' = s + 0.1 a (source) and s' = s + 0.1 a + 0.3 (target)
    src, trg = toy_dynamics_dataset(0.0, seed=0), toy_dynamics_dataset(0.3, seed=1)
    cfg = make_config("smoke", "HalfCheetah")
    assert not {"dynamics", "dynamics_hidden", "dynamics_batch_size"} & set(energy_dict(cfg.energy))
    cfg = dc.replace(cfg, energy=dc.replace(cfg.energy, dynamics=True, dynamics_hidden=64, steps=400, lr=1e-3))
    prior = train_prior(src, cfg, str(tmp_path / "p"), steps=5, progress=False)
    es = train_energies(src, trg, prior, cfg, str(tmp_path / "e"), progress=False)
    norm = prior.normalizer
    s = torch.linspace(-1.5, 1.5, 31)[:, None]
    a = torch.linspace(-1, 1, 31)[:, None]
    with torch.no_grad():
        for domain, shift in ((1.0, 0.3), (0.0, 0.0)):
            pred = norm.unnormalize(es.dynamics.predict(norm.normalize(s), a, domain))
            assert (pred - (s + 0.1 * a + shift)).abs().mean().item() < 0.05, domain
    ds_s, ds_t = SegmentDataset(src, prior.horizon, norm), SegmentDataset(trg, prior.horizon, norm)
    xs, xt = ds_s.segments(torch.arange(200)), ds_t.segments(torch.arange(200))
    e4 = GuidedSampler.from_models(prior, es, GuidanceConfig()).evaluate_energies
    assert e4(xt)["dynamics"].mean() < 0.2 * e4(xs)["dynamics"].mean()  # the target world's segments fit f
    back = EnergySet.load(str(tmp_path / "e" / "energies"), prior)
    assert back.content_hash() == es.content_hash()
    torch.testing.assert_close(back.dynamics(xt[:5]), es.dynamics(xt[:5]))
    assert torch.all(back.dynamics.sigma < 0.5)  # the residual RMS was measured, not left at 1


def test_source_dynamics_recipe_standardizes_the_change_and_reads_the_source_head(tmp_path):
    import dataclasses as dc

    from cedge_agent.config import energy_dict

    # the recipe of the cpu preset at toy scale: no target rows, so E4 and the pull read the source head
    src, trg = toy_dynamics_dataset(0.0, seed=0), toy_dynamics_dataset(0.3, seed=1)
    cfg = make_config("smoke", "HalfCheetah")
    recipe = dict(dynamics=True, dynamics_hidden=64, dynamics_batch_size=512, dynamics_target_batch_size=0,
                  dynamics_standardize=True, dynamics_lr=3e-3, dynamics_dtype="bfloat16")
    cfg = dc.replace(cfg, energy=dc.replace(cfg.energy, steps=400, lr=1e-3, **recipe))
    assert set(recipe) <= set(energy_dict(cfg.energy))  # non-default recipe fields enter the config's identity
    prior = train_prior(src, cfg, str(tmp_path / "p"), steps=5, progress=False)
    es = train_energies(src, trg, prior, cfg, str(tmp_path / "e"), progress=False)
    f, norm = es.dynamics, prior.normalizer
    assert f.head == 0.0
    ds = SegmentDataset(src, prior.horizon, norm)
    change = ds.next_obs - ds.obs
    torch.testing.assert_close(f.delta_mean, change.mean(0))
    torch.testing.assert_close(f.delta_std, change.std(0))
    s = torch.linspace(-1.5, 1.5, 31)[:, None]
    a = torch.linspace(-1, 1, 31)[:, None]
    with torch.no_grad():
        pred = norm.unnormalize(f.predict(norm.normalize(s), a))
    assert (pred - (s + 0.1 * a)).abs().mean().item() < 0.05  # the source world, not the target's shift
    back = EnergySet.load(str(tmp_path / "e" / "energies"), prior)
    assert back.content_hash() == es.content_hash() and back.dynamics.head == 0.0
    torch.testing.assert_close(back.dynamics.delta_std, f.delta_std)



def _toy_dynamics_setup(tmp_path, **energy):
    import dataclasses as dc

    src, trg = toy_dynamics_dataset(0.0, seed=0), toy_dynamics_dataset(0.3, seed=1)
    cfg = make_config("smoke", "HalfCheetah")
    cfg = dc.replace(cfg, energy=dc.replace(cfg.energy, dynamics=True, dynamics_hidden=32, log_every=10, **energy))
    prior = train_prior(src, cfg, str(tmp_path / "p"), steps=3, progress=False)
    return src, trg, cfg, prior


def test_dynamics_steps_train_the_dynamics_model_alone_and_leave_the_energies_as_at_their_last_step(tmp_path):
    import csv
    import dataclasses as dc

    src, trg, cfg, prior = _toy_dynamics_setup(tmp_path, steps=20)
    short = train_energies(src, trg, prior, cfg, str(tmp_path / "a"), progress=False)
    longer_cfg = dc.replace(cfg, energy=dc.replace(cfg.energy, dynamics_steps=60))
    longer = train_energies(src, trg, prior, longer_cfg, str(tmp_path / "b"), progress=False)
    # the same draws for 20 steps, then only the dynamics model moves: Adam skips the energies
    for name in ("domain", "ret", "policy"):
        for (k, a), b in zip(getattr(short, name).state_dict().items(), getattr(longer, name).state_dict().values()):
            torch.testing.assert_close(a, b, rtol=0, atol=0, msg=f"{name}.{k}")
    assert not torch.equal(short.dynamics.net[0].weight, longer.dynamics.net[0].weight)
    rows = list(csv.DictReader(open(tmp_path / "b" / "energies_train.csv")))
    assert [int(r["step"]) for r in rows] == [10, 20, 30, 40, 50, 60]
    assert all(r["domain_loss"] and r["policy_nll"] for r in rows[:2])
    assert not any(r["domain_loss"] or r["return_loss"] or r["policy_nll"] for r in rows[2:])
    assert all(r["dynamics_mse"] for r in rows) and float(rows[-1]["dynamics_mse"]) < float(rows[1]["dynamics_mse"])
    # a shorter dynamics budget: the energies train to the end, the dynamics model stops at its step 10
    shorter_cfg = dc.replace(cfg, energy=dc.replace(cfg.energy, dynamics_steps=10))
    shorter = train_energies(src, trg, prior, shorter_cfg, str(tmp_path / "c"), progress=False)
    ten = train_energies(src, trg, prior, cfg, str(tmp_path / "d"), steps=10, progress=False)
    for (k, a), b in zip(ten.dynamics.state_dict().items(), shorter.dynamics.state_dict().values()):
        if k != "sigma":
            torch.testing.assert_close(a, b, rtol=0, atol=0, msg=k)
    rows = list(csv.DictReader(open(tmp_path / "c" / "energies_train.csv")))
    assert rows[0]["dynamics_mse"] and not rows[1]["dynamics_mse"] and rows[1]["domain_loss"]


def test_energy_warmup_cosine_schedule_bf16_and_their_defaults_leave_hashes_alone(tmp_path):

    from cedge_agent.checkpoints import load_training_state
    from cedge_agent.config import EnergyConfig, energy_dict
    from cedge_agent.models.diffusion import lr_factor

    assert not {"dtype", "warmup_steps", "lr_final_ratio", "dynamics_steps"} & set(energy_dict(EnergyConfig()))
    src, trg, cfg, prior = _toy_dynamics_setup(tmp_path, steps=30, warmup_steps=5, lr_final_ratio=0.1,
                                               dtype="bfloat16", dynamics_dtype="bfloat16", dynamics_lr=2e-3)
    assert {"dtype", "warmup_steps", "lr_final_ratio"} <= set(energy_dict(cfg.energy))
    es = train_energies(src, trg, prior, cfg, str(tmp_path / "e"), progress=False)
    groups = load_training_state(str(tmp_path / "e" / "energies_ckpt.pt"))["opt"]["param_groups"]
    ec = cfg.energy
    assert groups[0]["lr"] == pytest.approx(ec.lr * lr_factor(29, 30, 5, 0.1))  # the last step's rate
    assert groups[0]["lr"] < 0.15 * ec.lr
    back = EnergySet.load(str(tmp_path / "e" / "energies"), prior)
    assert back.content_hash() == es.content_hash() and back.config == ec
    x = torch.randn(4, prior.horizon, prior.transition_dim)
    assert torch.isfinite(back.domain(x)).all() and torch.isfinite(back.ret(x, torch.zeros(4))).all()
    with pytest.raises(ValueError, match="dtype"):
        EnergyConfig(dtype="float16")


def test_validation_losses_are_reproducible_fall_with_training_and_use_normalized_state_units(tmp_path):

    from cedge_agent.models.energies import validation_losses

    src, trg, cfg, prior = _toy_dynamics_setup(tmp_path, steps=200, lr=1e-3, dynamics_standardize=True)
    es = train_energies(src, trg, prior, cfg, str(tmp_path / "e"), progress=False)
    norm = prior.normalizer
    v_src = SegmentDataset(toy_dynamics_dataset(0.0, n=600, seed=5), prior.horizon, norm, name="held-out source")
    v_trg = SegmentDataset(toy_dynamics_dataset(0.3, n=600, seed=6), prior.horizon, norm, name="held-out target")
    first = validation_losses(es, prior, v_src, v_trg, n=512, seed=3)
    assert first == validation_losses(es, prior, v_src, v_trg, n=512, seed=3) and es.training is False
    torch.manual_seed(0)
    fresh = EnergySet(cfg.energy, prior)
    fresh.dynamics.fit_delta(v_src.obs, v_src.next_obs)
    fresh.ret.ret_mean.copy_(es.ret.ret_mean)
    fresh.ret.ret_std.copy_(es.ret.ret_std)
    untrained = validation_losses(fresh, prior, v_src, v_trg, n=512, seed=3)
    for k in ("domain", "policy", "dynamics"):
        assert first[k] < untrained[k], k
    # the dynamics figure is the target head's next-state MSE in normalized units, not / delta_std
    gen = torch.Generator().manual_seed(3)
    from cedge_agent.models.energies import energy_losses
    energy_losses(es, prior, v_src, v_trg, lambda d: d.rtg, 512, gen)  # the draws before it
    s, a, s2 = v_trg.sample_transitions(512, gen)
    with torch.no_grad():
        mse = (es.dynamics.predict(s, a, 1.0) - s2).pow(2).mean().item()
    assert first["dynamics"] == pytest.approx(mse, rel=1e-5)
    assert not torch.allclose(es.dynamics.delta_std, torch.ones_like(es.dynamics.delta_std))
