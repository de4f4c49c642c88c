"""Guided reverse diffusion: exact Gaussian tilting, inpainting, schedule, embeddings."""

from __future__ import annotations

import math

import pytest
import torch

from cedge_agent.config import GuidanceConfig
from cedge_agent.models.diffusion import CosineSchedule
from cedge_agent.models.nets import SinusoidalPosEmb
from cedge_agent.sampling.sampler import GuidedSampler

T = 20
M, V = 0.0, 1.0  # data: every entry ~ N(M, V) independently
C_TILT, W_TILT = 2.0, 1.0  # energy E(x) = (x - C)^2 / (2 W): tilted data N(M', V')
V_T = 1 / (1 / V + 1 / W_TILT)
M_T = V_T * (M / V + C_TILT / W_TILT)

pytestmark = pytest.mark.usefixtures("single_thread")


def _gauss_denoiser(sched: CosineSchedule, m: float, v: float):
    """Exact E[x0 | x_k] for x0 ~ N(m, v): the optimal tau_0-predicting denoiser."""
    def denoise(x, level, known):
        k = level.long()
        sab, ab = sched.sqrt_abar[k], sched.abar[k]
        return m + sab * v / (ab * v + 1 - ab) * (x - sab * m)
    return denoise


def _tilt_energy(sched: CosineSchedule):
    """Noise-aware quadratic energy whose -grad turns the N(M, V) score at level k into the tilted
    N(M', V') score at level k; at k = 0 it is (x - C)^2 / (2W) + const."""
    def energy(x, level):
        k = level.long()
        sab, ab = sched.sqrt_abar[k], sched.abar[k]
        e_t = 0.5 * (x - sab * M_T) ** 2 / (ab * V_T + 1 - ab)
        e_p = 0.5 * (x - sab * M) ** 2 / (ab * V + 1 - ab)
        return (e_t - e_p).flatten(1).sum(1)
    return energy


def _sampler(energy=True, guidance=None, horizon=2, obs_dim=1, act_dim=1):
    sched = CosineSchedule(T)
    g = guidance or GuidanceConfig(temperature=1.0, guidance_clip=None, guidance_scale=1.0)
    terms = {"tilt": (1.0, _tilt_energy(sched))} if energy else {}
    return GuidedSampler(_gauss_denoiser(sched, M, V), sched, horizon, obs_dim, act_dim, terms, g)


def _chain_moments(sched: CosineSchedule, m_t: float, v_t: float, temp: float = 1.0) -> tuple[float, float]:
    """Exact mean/variance of the discrete T-step chain with the exact (tilted) score, by affine
    recursion in float64: an independent closed form of Algorithm 3 on Gaussians."""
    mean, var = 0.0, temp**2
    for k in range(sched.n_timesteps, 0, -1):
        ab, sab = float(sched.abar[k]), float(sched.sqrt_abar[k])
        beta, sa, sig = float(sched.betas[k]), float(sched.sqrt_alphas[k]), float(sched.posterior_std[k])
        gain = sab * V / (ab * V + 1 - ab)  # x0_hat = M + gain (x - sab M)
        p_s, q_s = (sab * gain - 1) / (1 - ab), sab * (M - gain * sab * M) / (1 - ab)
        # guidance h = score_tilted - score_prior at level k (zero when m_t, v_t = M, V)
        p_h = -1 / (ab * v_t + 1 - ab) + 1 / (ab * V + 1 - ab)
        q_h = sab * m_t / (ab * v_t + 1 - ab) - sab * M / (ab * V + 1 - ab)
        a, b = (1 + beta * (p_s + p_h)) / sa, beta * (q_s + q_h) / sa
        mean, var = a * mean + b, a * a * var + sig * sig
    return mean, var


@pytest.mark.parametrize("guided", [False, True])
def test_sampler_matches_the_exact_discrete_chain(guided):
    # T = 20 DDPM ancestral sampling under-disperses (it ignores Var[x0 | x_k]); the sampler must
    # reproduce exactly that chain: any error in score, sqrt(alpha), beta, sigma or sign shows here.
    sched = CosineSchedule(T)
    mt, vt = (M_T, V_T) if guided else (M, V)
    mean, var = _chain_moments(sched, mt, vt)
    x = _sampler(energy=guided).sample(10000, generator=torch.Generator().manual_seed(1)).trajectories.double()
    assert abs(x.mean().item() - mean) < 0.02, (x.mean().item(), mean)
    assert abs(x.var().item() - var) < 0.03 * var, (x.var().item(), var)


def test_quadratic_energy_gives_the_tilted_gaussian_as_steps_grow():
    # with many steps the discretisation error vanishes and the samples follow the tilted
    # Gaussian N(M', V') = N(1, 0.5) of the data N(0, 1) times exp(-(x - 2)^2 / 2)
    sched = CosineSchedule(400)
    g = GuidanceConfig(temperature=1.0, guidance_clip=None, guidance_scale=1.0)
    s = GuidedSampler(_gauss_denoiser(sched, M, V), sched, 1, 1, 1, {"tilt": (1.0, _tilt_energy(sched))}, g)
    x = s.sample(5000, generator=torch.Generator().manual_seed(5)).trajectories
    assert abs(x.mean().item() - M_T) < 0.03, (x.mean().item(), M_T)
    assert abs(x.var().item() - V_T) < 0.06 * V_T, (x.var().item(), V_T)
    # and the T = 20 chain is within a stated tolerance of it: mean 0.05, variance 25 %
    mean20, var20 = _chain_moments(CosineSchedule(T), M_T, V_T)
    assert abs(mean20 - M_T) < 0.05 and abs(var20 - V_T) < 0.25 * V_T, (mean20, var20)


def test_weight_and_scale_zero_disable_guidance_and_clip_bounds_it():
    gen = torch.Generator().manual_seed(2)
    g0 = GuidanceConfig(temperature=1.0, guidance_clip=None, guidance_scale=0.0)
    x = _sampler(guidance=g0).sample(8000, generator=gen).trajectories
    assert abs(x.mean().item() - M) < 0.05
    # a tiny relative clip keeps the samples close to the prior
    gc = GuidanceConfig(temperature=1.0, guidance_clip=0.01, guidance_scale=1.0)
    x = _sampler(guidance=gc).sample(8000, generator=gen).trajectories
    assert abs(x.mean().item() - M) < 0.15


def test_first_state_inpainting_holds_exactly_and_rest_is_sampled():
    s = _sampler(horizon=4, obs_dim=3, act_dim=2)
    first = torch.randn(64, 3)
    x = s.sample(first_obs=first, generator=torch.Generator().manual_seed(3)).trajectories
    assert torch.equal(x[:, 0, :3], first)
    assert x[:, 1:].std() > 0.3 and x[:, 0, 3:].std() > 0.3


def test_same_generator_seed_gives_identical_samples():
    s = _sampler()
    a = s.sample(16, generator=torch.Generator().manual_seed(7)).trajectories
    b = s.sample(16, generator=torch.Generator().manual_seed(7)).trajectories
    assert torch.equal(a, b)


def _zero_denoiser(x, k, m):
    return torch.zeros_like(x)


def _affine_coefs(sched: CosineSchedule, k: int) -> tuple[float, float]:
    """With a zero denoiser the update is x_{k-1} = a_k x_k + noise: a_k = (1 - beta/(1-abar)) / sqrt(alpha)."""
    beta, ab, sa = float(sched.betas[k]), float(sched.abar[k]), float(sched.sqrt_alphas[k])
    return (1 - beta / (1 - ab)) / sa, float(sched.posterior_std[k])


def test_temperature_scales_the_initial_noise_and_every_step_noise():
    sched = CosineSchedule(2)
    s = GuidedSampler(_zero_denoiser, sched, 1, 1, 1, None, GuidanceConfig(temperature=0.5, guidance_clip=None))
    gen = torch.Generator().manual_seed(4)
    z_T, z_2 = torch.randn((5, 1, 2), generator=gen), torch.randn((5, 1, 2), generator=gen)
    x = s.sample(5, generator=torch.Generator().manual_seed(4)).trajectories
    a2, sig2 = _affine_coefs(sched, 2)
    a1, _ = _affine_coefs(sched, 1)
    torch.testing.assert_close(x, a1 * (a2 * 0.5 * z_T + 0.5 * sig2 * z_2))


def _pull(c: float):
    """E(x) = ||x - c||^2 / 2 per sample, so h = -grad E = c - x."""
    return lambda x, level: 0.5 * (x - c).pow(2).flatten(1).sum(1)


def test_mean_form_moves_the_posterior_mean_by_rho_sigma2_h():
    sched = CosineSchedule(3)
    rho, c = 0.7, 2.0
    g = GuidanceConfig(temperature=0.0, guidance_clip=None, guidance_scale=rho, form="mean")
    sampler = GuidedSampler(_zero_denoiser, sched, 1, 1, 1, {"pull": (1.0, _pull(c))}, g)
    x = torch.zeros(())
    var = sched.posterior_var.tolist()
    for k in (3, 2, 1):
        a, _ = _affine_coefs(sched, k)
        var_g = var[k] if k > 1 else var[2]
        x = a * x + rho * var_g * (c - x)
    out = sampler.sample(4).trajectories
    torch.testing.assert_close(out, torch.full((4, 1, 2), float(x)))


def test_x0_form_moves_the_clean_estimate_and_takes_the_energy_there():
    sched = CosineSchedule(3)
    rho, c = 0.3, -1.5
    seen = []

    def energy(x, level):
        seen.append(float(level))
        return _pull(c)(x, level)

    g = GuidanceConfig(temperature=0.0, guidance_clip=None, guidance_scale=rho, form="x0")
    sampler = GuidedSampler(_zero_denoiser, sched, 1, 1, 1, {"pull": (1.0, energy)}, g)
    out = sampler.sample(3).trajectories
    x = 0.0
    for k in (3, 2, 1):  # x0_hat = 0 moves to rho (c - 0); the posterior mean is taken from it
        ab, sab, beta, sa = (float(t[k]) for t in (sched.abar, sched.sqrt_abar, sched.betas, sched.sqrt_alphas))
        x0 = rho * c
        x = (x + beta * (sab * x0 - x) / (1 - ab)) / sa
    torch.testing.assert_close(out, torch.full((3, 1, 2), x))
    assert set(seen) == {0.0}  # the energy is evaluated at the clean level only


def test_clip_bounds_the_rms_displacement_of_the_x0_form():
    sched = CosineSchedule(1)
    g = GuidanceConfig(temperature=0.0, guidance_clip=0.1, guidance_scale=1.0, form="x0")
    out = GuidedSampler(_zero_denoiser, sched, 1, 1, 1, {"pull": (1.0, _pull(5.0))}, g).sample(2).trajectories
    # one step from x_1 = 0: x_0 equals the moved clean estimate, whose RMS is clipped to 0.1
    torch.testing.assert_close(out, torch.full((2, 1, 2), 0.1))


def test_stop_grad_and_skip_noisiest_leave_those_steps_unguided():
    sched = CosineSchedule(5)
    g = GuidanceConfig(temperature=1.0, guidance_clip=None, form="mean", stop_grad_steps=2, skip_noisiest=1)
    sampler = GuidedSampler(_zero_denoiser, sched, 1, 1, 1, {"pull": (1.0, _pull(1.0))}, g)
    assert sampler.guided_steps == frozenset({3, 4})
    off = GuidanceConfig(temperature=1.0, guidance_clip=None, form="mean", stop_grad_steps=5)
    unguided = GuidedSampler(_zero_denoiser, sched, 1, 1, 1, None, off)
    none = GuidedSampler(_zero_denoiser, sched, 1, 1, 1, {"pull": (1.0, _pull(1.0))}, off)
    a = none.sample(3, generator=torch.Generator().manual_seed(1)).trajectories
    b = unguided.sample(3, generator=torch.Generator().manual_seed(1)).trajectories
    torch.testing.assert_close(a, b)


def test_normalized_terms_ignore_an_energy_scale():
    sched = CosineSchedule(4)
    big = lambda x, level: 100.0 * _pull(1.0)(x, level)  # noqa: E731
    out = []
    for fn in (_pull(1.0), big):
        g = GuidanceConfig(temperature=1.0, guidance_clip=None, form="x0", normalize_terms=True, guidance_scale=0.2)
        sampler = GuidedSampler(_zero_denoiser, sched, 2, 1, 1, {"pull": (1.0, fn)}, g)
        out.append(sampler.sample(3, generator=torch.Generator().manual_seed(2)).trajectories)
    torch.testing.assert_close(out[0], out[1])


def test_schedule_step_indices_are_distinct_and_cover_every_level():
    sched = CosineSchedule(T)
    steps = sched.sampling_steps()
    assert steps == list(range(T, 0, -1))
    assert len(set(steps)) == len(steps) == T
    assert sched.abar[0] == 1 and sched.posterior_std[1] == 0  # no noise on the last update
    assert torch.all(sched.abar[1:] < sched.abar[:-1])
    assert sched.abar[T] < 1e-3
    # DDPM posterior variance
    k = 5
    expect = sched.betas[k] * (1 - sched.abar[k - 1]) / (1 - sched.abar[k])
    assert math.isclose(sched.posterior_var[k].item(), expect.item(), rel_tol=1e-5)


def test_timestep_embedding_uses_every_frequency_for_integer_levels():
    emb = SinusoidalPosEmb(32, scale=1000.0 / T)
    e = emb(torch.arange(T + 1))  # integer input is cast to float
    assert e.dtype == torch.float32
    sin_part = e[:, :16]
    varying = (sin_part.std(0) > 1e-3).sum().item()
    assert varying >= 12, f"only {varying} of 16 frequencies vary over the schedule"


def test_bad_first_obs_shape_is_a_clear_error():
    with pytest.raises(ValueError, match="first_obs must have shape"):
        _sampler().sample(first_obs=torch.zeros(4, 3))
    with pytest.raises(ValueError, match="pass n"):
        _sampler().sample()


class _AffineDynamics(torch.nn.Module):
    """s' = 2 s + a + 1: a dynamics model with a closed form, in TargetDynamics' interface."""

    def predict(self, s, a):
        return 2 * s + a + 1

    def residual(self, x):
        return x[:, 1:, :1] - self.predict(x[:, :-1, :1], x[:, :-1, 1:])


def _sample_affine(**guidance):
    """Noise-free samples of the zero denoiser (H = 3, 1-dim state and action) from three first
    states, with _AffineDynamics as the model: (first states (3, 1), trajectories (3, 3, 2))."""
    g = GuidanceConfig(temperature=0.0, guidance_clip=None, **guidance)
    sampler = GuidedSampler(_zero_denoiser, CosineSchedule(4), 3, 1, 1, None, g, dynamics=_AffineDynamics())
    s0 = torch.tensor([[0.5], [-1.0], [3.0]])
    return s0, sampler.sample(first_obs=s0).trajectories


@pytest.mark.parametrize("alpha", [1.0, 0.5])
def test_dynamics_pull_moves_next_states_toward_the_model_from_the_known_first_state(alpha):
    # zero denoiser: x0_hat = 0, so at k = 1 (where x_0 = x0_hat exactly) the pulled estimate is the
    # sample: actions 0, s_1 = alpha f(s_0, 0) with s_0 the inpainted first state, and s_2 = alpha
    # f(0, 0) = alpha (each next state pulled from the denoised state before it, all at once)
    s0, out = _sample_affine(dynamics_pull=alpha)
    torch.testing.assert_close(out[:, 0, 0], s0[:, 0])
    torch.testing.assert_close(out[:, :, 1], torch.zeros(3, 3))  # actions are not pulled
    torch.testing.assert_close(out[:, 1, 0], alpha * (2 * s0[:, 0] + 1))
    torch.testing.assert_close(out[:, 2, 0], torch.full((3,), alpha))
    torch.testing.assert_close(_sample_affine()[1][:, 1:, 0], torch.zeros(3, 2))  # unpulled


@pytest.mark.parametrize("beta", [1.0, 0.5])
def test_dynamics_rollout_steps_each_state_from_the_corrected_one_before_it(beta):
    # zero denoiser, no pull: the sampled next states are 0 and the actions 0, so the in-order pass
    # gives s_1 = beta f(s_0) and s_2 = beta f(s_1) from the corrected s_1 (the all-at-once pull
    # would give s_2 = beta f(0) = beta); beta = 1 is a rollout of f: s_{t+1} = f(s_t, a_t) exactly
    s0, out = _sample_affine(dynamics_rollout=beta)
    s1 = beta * (2 * s0[:, 0] + 1)
    torch.testing.assert_close(out[:, 0, 0], s0[:, 0])
    torch.testing.assert_close(out[:, :, 1], torch.zeros(3, 3))  # the actions stay as sampled
    torch.testing.assert_close(out[:, 1, 0], s1)
    torch.testing.assert_close(out[:, 2, 0], beta * (2 * s1 + 1))
    if beta == 1.0:
        torch.testing.assert_close(_AffineDynamics().residual(out), torch.zeros(3, 2, 1))


def test_dynamics_pull_without_a_model_is_refused_naming_the_fix():
    with pytest.raises(ValueError, match="cedge.energy.dynamics=true"):
        GuidedSampler(_zero_denoiser, CosineSchedule(4), 2, 1, 1, None, GuidanceConfig(dynamics_pull=0.3))
    with pytest.raises(ValueError, match="dynamics_rollout=0"):
        GuidedSampler(_zero_denoiser, CosineSchedule(4), 2, 1, 1, None, GuidanceConfig(dynamics_rollout=1.0))
