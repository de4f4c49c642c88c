"""Energy-guided reverse diffusion (the paper's Algorithm 3) with first-state inpainting.

On normalized trajectories x (N, H, obs+act), for k = T..1 (each index once):
    x0_hat = D(x_k, k)
    s      = -(x_k - sqrt(abar_k) x0_hat) / (1 - abar_k)                  (prior score)
    x_{k-1} = (x_k + beta_k s) / sqrt(alpha_k) + temperature * sigma_k z  (DDPM posterior; z = 0 at k = 1)
with guidance h = -grad E, E = l1 E1 + l2 E2 + l3 E3 (enabled terms only), entering where
``GuidanceConfig.form`` says: added to s (``score``, the paper's form), added to the posterior
mean as rho sigma_k^2 h (``mean``, classifier guidance), or moving x0_hat by rho h with h taken at
x0_hat (``x0``). x_T = temperature * z. With ``dynamics_pull`` alpha > 0 a target dynamics model f moves the clean
estimate's next states toward its predictions at every step, x0_hat[t+1, s] += alpha (f(x0_hat[t])
- x0_hat[t+1, s]), after the x0-form guidance; with ``dynamics_rollout`` beta > 0 the final sample
gets one more pass in time order, x[t+1, s] += beta (f(x[t]) - x[t+1, s]) for t = 0..H-2, each from
the already corrected state (beta = 1: a rollout of f under the sampled actions). When ``first_obs`` is given, x[:, 0, :obs] is set to it
before the first step and after every update (the known entries get no guidance and are excluded
from the norms).

Everything that does not depend on x is prepared once in ``__init__`` (schedule scalars, level
tensors, which steps are guided) or once per call (masks); the loop does no host synchronisation,
so it runs the same on CUDA. All tensors follow the device of the denoiser's parameters.
"""

from __future__ import annotations

import contextlib
import functools
import inspect
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import torch

from cedge_agent.config import GuidanceConfig
from cedge_agent.models.diffusion import CosineSchedule, TrajectoryPrior
from cedge_agent.runtime.devices import canonical_device
from cedge_agent.runtime.precision import sampling_dtype

EnergyFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]  # (N, H, C), (1,) level -> (N,)
DenoiseFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]


# Graphs of the compiled step one process may hold: every GuidedSampler shares the step's code, and
# each holds a graph per batch size, guided or not, and thread count (dynamo's default of 8 would
# send later graphs, such as a planner's after the synthetic stage's samplers, to eager mode).
RECOMPILE_LIMIT = 64
# torch >= 2.6 can run a warm graph on the guards that tell cached graphs apart (see _compiled_step)
_CAN_SKIP_GUARDS = hasattr(torch.compiler, "set_stance") and \
    "skip_guard_eval_unsafe" in inspect.signature(torch.compiler.set_stance).parameters


@contextlib.contextmanager
def _compiling():
    """Inductor's freezing for the compiled step only (a global setting would reach training graphs),
    and room for the graphs of every sampler of the process."""
    import torch._dynamo.config as dynamo_config
    import torch._inductor.config as inductor_config

    with inductor_config.patch(freezing=True), dynamo_config.patch(recompile_limit=RECOMPILE_LIMIT):
        yield


@dataclass
class SampleOutput:
    """``trajectories``: (N, H, obs+act) normalized samples; ``energies``: name -> (N,) float32 at k = 0
    for every available energy (enabled for guidance or not), in the energies' own units."""

    trajectories: torch.Tensor
    energies: dict[str, torch.Tensor] = field(default_factory=dict)


class GuidedSampler:
    """Guided sampler around a denoiser; use :meth:`from_models` for a trained prior + energies.

    Args:
        denoise: D(x (N, H, C), k (1,) float, known (N, H, 1)) -> x0 estimate (N, H, C).
        schedule: the prior's noise schedule.
        horizon, obs_dim, act_dim: segment layout.
        energies: name -> (weight l_i, E_i). Terms with weight 0 are not used for guidance but are
            still reported by ``sample(return_energies=True)``.
        dynamics: a TargetDynamics model (``residual(x)`` -> s_{t+1} - f(s_t, a_t)) for
            ``guidance.dynamics_pull``; required when the pull is on.
        guidance: scale, clip, temperature, dtype.
        device: where sampling runs.
    """

    def __init__(self, denoise: DenoiseFn, schedule: CosineSchedule, horizon: int, obs_dim: int, act_dim: int,
                 energies: Mapping[str, tuple[float, EnergyFn]] | None = None,
                 guidance: GuidanceConfig | None = None, device: str | torch.device = "cpu",
                 dynamics: torch.nn.Module | None = None) -> None:
        self.denoise = denoise
        self.guidance = guidance or GuidanceConfig()
        if self.guidance.dtype not in ("float32", "bfloat16"):
            raise ValueError(f"guidance.dtype must be 'float32' or 'bfloat16', got {self.guidance.dtype!r}")
        self.horizon, self.obs_dim, self.act_dim = int(horizon), int(obs_dim), int(act_dim)
        self.device = canonical_device(device)
        # a planner made where bfloat16 is native samples in float32 where it is emulated (10x slower)
        self.dtype = sampling_dtype(self.guidance.dtype, self.device)
        self.energies = dict(energies or {})
        self.active = [(w, fn) for w, fn in self.energies.values() if w != 0.0]
        self.steps = schedule.sampling_steps()
        if len(set(self.steps)) != len(self.steps):
            raise AssertionError("sampling schedule repeats a step index")
        g = self.guidance
        if g.form not in ("score", "mean", "x0"):
            raise ValueError(f"guidance.form must be 'score', 'mean' or 'x0', got {g.form!r}")
        if g.stop_grad_steps < 0 or g.skip_noisiest < 0:
            raise ValueError(f"guidance.stop_grad_steps ({g.stop_grad_steps}) and skip_noisiest ({g.skip_noisiest}) "
                             "must be >= 0")
        if g.temperature < 0:
            raise ValueError(f"guidance.temperature must be >= 0, got {g.temperature}")
        self.dynamics = dynamics if g.dynamics_pull > 0 else None
        self.rollout_model = dynamics if g.dynamics_rollout > 0 else None
        for name, value in (("dynamics_pull", g.dynamics_pull), ("dynamics_rollout", g.dynamics_rollout)):
            if value > 0 and dynamics is None:
                raise ValueError(f"guidance.{name}={value:g} needs energies trained with a dynamics model; retrain them "
                                 f"with --set cedge.energy.dynamics=true or set cedge.guidance.{name}=0")
        T = schedule.n_timesteps
        self.guided_steps = frozenset(k for k in self.steps
                                      if self.active and g.stop_grad_steps < k <= T - g.skip_noisiest)
        # python scalars, computed once: no per-step tensor indexing or host synchronisation
        sab, ab = schedule.sqrt_abar.tolist(), schedule.abar.tolist()
        betas, sqa, std = schedule.betas.tolist(), schedule.sqrt_alphas.tolist(), schedule.posterior_std.tolist()
        var = schedule.posterior_var.tolist()
        # classifier guidance's variance at k = 1 (where the posterior's is 0): k = 2's, as Diffuser clips it
        var_g = {k: var[k] if k > 1 or T < 2 else var[2] for k in self.steps}
        noise_std = {k: g.temperature * (std[k] if k > 1 else 0.0) for k in self.steps}
        self._coef = {k: (sab[k], 1.0 - ab[k], betas[k], sqa[k], noise_std[k], var_g[k]) for k in self.steps}
        self._levels = {k: torch.full((1,), float(k), device=self.device) for k in [*self.steps, 0]}
        self._step_fn: Callable | None = None  # the compiled step; None: eager
        self.compile_failed = False  # set when torch.compile failed and sampling runs eager
        self._warm_graphs: set[tuple] = set()  # keys of compiled graphs that have run (see _compiled_step)
        self._guarded_graphs: set[tuple] = set()  # keys whose graphs need every guard
        if g.compile:
            # freezing: the networks' weights become constants of the compiled step, so their bf16
            # casts and layout changes happen once at compile time and linear layers run on
            # prepacked oneDNN weights (faster decisions; benchmarks/bench_sampler.py).
            # A sampler therefore never sees later weight updates: build a new one after training.
            self._step_fn = torch.compile(self._step, dynamic=False)
            self._coef_t = {k: torch.tensor(c, device=self.device) for k, c in self._coef.items()}

    @property
    def compiled(self) -> bool:
        """Whether sampling runs the compiled step (one graph per batch size; False after a failed compile)."""
        return self._step_fn is not None

    @classmethod
    def from_models(cls, prior: TrajectoryPrior, energies: torch.nn.Module | None = None,
                    guidance: GuidanceConfig | None = None) -> GuidedSampler:
        """Sampler for a trained prior and (optionally) an EnergySet; checks they belong together."""
        g = guidance or GuidanceConfig()
        terms: dict[str, tuple[float, EnergyFn]] = {}
        dynamics = None
        if energies is not None:
            energies.check_prior(prior)
            terms = {
                "domain": (g.lambda_domain if g.use_domain else 0.0, energies.domain),
                "return": (g.lambda_return if g.use_return else 0.0, energies.ret),
                "policy": (g.lambda_policy if g.use_policy else 0.0,
                           functools.partial(energies.policy, state_grad=g.policy_state_grad,
                                             sign=1.0 if g.policy_energy == "log_likelihood" else -1.0)),
            }
            dynamics = getattr(energies, "dynamics", None)
            if dynamics is not None:
                terms["dynamics"] = (0.0, dynamics)  # reported (E4); guidance by it is the pull
        return cls(prior.denoise, prior.schedule(), prior.horizon, prior.obs_dim, prior.act_dim, terms, g, prior.device,
                   dynamics)

    def _autocast(self) -> torch.autocast:
        return torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.dtype == "bfloat16")

    def total_energy(self, x: torch.Tensor, level: torch.Tensor) -> torch.Tensor:
        """sum_i l_i E_i(x, level) over the guidance terms, (N,) float32."""
        e = torch.zeros(x.shape[0], device=x.device)
        for w, fn in self.active:
            e = e + w * fn(x, level).float()
        return e

    def _term_grads(self, x: torch.Tensor, level: torch.Tensor, functional: bool) -> torch.Tensor:
        """-grad_x of the weighted energy, each term's gradient first scaled to unit per-entry RMS
        per sample when ``normalize_terms`` (then only the weights l_i set the terms' balance)."""
        terms = list(self.active) if self.guidance.normalize_terms else [(1.0, self.total_energy)]
        out = torch.zeros_like(x, dtype=torch.float32)
        for w, fn in terms:
            def energy_sum(xx: torch.Tensor, fn=fn) -> torch.Tensor:
                with self._autocast():
                    return fn(xx, level).float().sum()

            if functional:  # torch.func.grad: w.r.t. x only, so compiled backward skips the weights
                grad = torch.func.grad(energy_sum)(x).float()
            else:
                with torch.enable_grad():
                    xg = x.detach().requires_grad_(True)
                    (grad,) = torch.autograd.grad(energy_sum(xg), xg)
                grad = grad.float()
            if self.guidance.normalize_terms:
                rms = grad.pow(2).mean(dim=(1, 2), keepdim=True).sqrt().clamp_min(1e-12)
                grad = grad / rms
            out = out - w * grad
        return out

    def guidance_grad(self, x: torch.Tensor, level: torch.Tensor) -> torch.Tensor:
        """h = -grad_x E(x, level), (N, H, C) float32 (autograd; the compiled step uses torch.func)."""
        return self._term_grads(x, level, functional=torch.compiler.is_compiling())

    def _step(self, x: torch.Tensor, level: torch.Tensor, known_ch: torch.Tensor, free: torch.Tensor,
              coef: tuple, noise: torch.Tensor | None, first_obs: torch.Tensor | None,
              guide: bool = False) -> torch.Tensor:
        """One reverse step k -> k-1 (coef = sqrt(abar), 1 - abar, beta, sqrt(alpha), noise std,
        guidance variance); ``guide``: whether this step is guided."""
        sab, one_m_ab, beta, sqrt_a, noise_std, var_g = coef
        g = self.guidance
        with self._autocast():
            x0 = self.denoise(x, level, known_ch).float()
        if guide and g.form == "mean":
            h_mean = self.guidance_grad(x, level) * free
        if guide and g.form == "x0":
            d = g.guidance_scale * self.guidance_grad(x0, self._levels[0]) * free
            d = _clip_rms(d, g.guidance_clip, free)
            if g.step_limit == "noise":  # x0 + d moves the mean by c * d, c = beta sqrt(abar) / ((1 - abar) sqrt(alpha))
                c = beta * sab / (one_m_ab * sqrt_a)
                d = _clip_rms(d * c, var_g ** 0.5, free) / c
            x0 = x0 + d
        if self.dynamics is not None:
            x_in = x0
            if first_obs is not None:  # the model steps from the known first state, not the denoiser's guess of it
                x_in = x0.clone()
                x_in[:, 0, : self.obs_dim] = first_obs
            with self._autocast():
                res = self.dynamics.residual(x_in).float()
            x0 = x0.clone()  # next states only: the first state and every action stay as denoised
            x0[:, 1:, : self.obs_dim] = x0[:, 1:, : self.obs_dim] - g.dynamics_pull * res
        score = (sab * x0 - x) / one_m_ab
        if guide and g.form == "score":
            gd = g.guidance_scale * self.guidance_grad(x, level) * free
            if g.guidance_clip is not None:
                s_norm = (score * free).flatten(1).norm(dim=1)
                g_norm = gd.flatten(1).norm(dim=1)
                factor = (g.guidance_clip * s_norm / g_norm.clamp_min(1e-12)).clamp(max=1.0)
                gd = gd * factor[:, None, None]
            if g.step_limit == "noise":  # the mean moves by beta / sqrt(alpha) * gd: held to the step's noise std
                gd = _clip_rms(gd * (beta / sqrt_a), var_g ** 0.5, free) * (sqrt_a / beta)
            score = score + gd
        x = (x + beta * score) / sqrt_a
        if guide and g.form == "mean":
            d = g.guidance_scale * var_g * h_mean
            clip = None if g.guidance_clip is None else g.guidance_clip * var_g ** 0.5
            if g.step_limit == "noise":  # the tighter of the clip and the noise std, with no tensor comparison
                clip = var_g ** 0.5 * (1.0 if g.guidance_clip is None else min(g.guidance_clip, 1.0))
            x = x + _clip_rms(d, clip, free)
        if noise is not None:
            x = x + noise_std * noise
        if first_obs is not None:
            x[:, 0, : self.obs_dim] = first_obs
        return x

    def _rollout(self, x: torch.Tensor) -> torch.Tensor:
        """The final pass of ``dynamics_rollout`` beta, in time order (the first state and the actions
        stay as sampled)."""
        od, beta = self.obs_dim, self.guidance.dynamics_rollout
        x = x.clone()
        for t in range(self.horizon - 1):
            with self._autocast():
                pred = self.rollout_model.predict(x[:, t, :od], x[:, t, od:]).float()
            x[:, t + 1, :od] += beta * (pred - x[:, t + 1, :od])
        return x

    def _graph_key(self, x: torch.Tensor, first_obs: torch.Tensor | None, guide: bool) -> tuple:
        """What selects (or would recompile) the compiled step's graph: the batch's shape, dtype and
        device, conditioning, guided or not, the guidance and networks it was traced with, and the
        global state dynamo guards (threads, grad mode, autocast, default dtype, determinism)."""
        return (tuple(x.shape), x.dtype, x.device, first_obs is None, bool(guide), self.guidance, id(self.denoise),
                tuple(id(fn) for _, fn in self.active), id(self.dynamics), torch.get_num_threads(),
                torch.is_grad_enabled(), torch.is_autocast_enabled(self.device.type), torch.get_default_dtype(),
                torch.are_deterministic_algorithms_enabled())

    def _compiled_step(self, key: tuple, *args: Any) -> torch.Tensor:
        """The compiled step on ``args`` (those of :meth:`_step`); if compilation fails, warn once and
        sample eagerly from then on. ``key``: :meth:`_graph_key` of the call's batch and guide flag.

        A graph that has already run for the same key skips dynamo's guard evaluation (about 1,300
        guards over the networks' modules and parameters: a noticeable share of a small decision).
        Only the guards that tell the cached graphs apart run; the key holds
        everything else those guards check that can change here, so a new key runs every guard and
        recompiles as before.
        """
        if self._step_fn is None:  # an earlier step of this call already fell back
            return self._step(*args)
        if key in self._warm_graphs:
            try:
                with torch.compiler.set_stance("default", skip_guard_eval_unsafe=True):
                    return self._step_fn(*args)
            except Exception as exc:
                if "skip_guard_eval_unsafe" not in str(exc):
                    return self._fall_back(exc, args)
                # dynamo found no graph by the telling guards alone: this key keeps every guard
                self._warm_graphs.discard(key)
                self._guarded_graphs.add(key)
        try:
            with _compiling():  # compilation (first call per batch size) happens inside the call
                out = self._step_fn(*args)
        except Exception as exc:  # inductor needs a C++ compiler; never lose a run over it
            return self._fall_back(exc, args)
        if _CAN_SKIP_GUARDS and key not in self._guarded_graphs:
            self._warm_graphs.add(key)
        return out

    def _fall_back(self, exc: Exception, args: tuple) -> torch.Tensor:
        """Warn once that the compiled step failed, and sample eagerly from then on."""
        warnings.warn(f"GuidedSampler: torch.compile failed ({type(exc).__name__}: {exc}); sampling in eager mode",
                      RuntimeWarning, stacklevel=4)
        self.compile_failed = True
        self._step_fn = None
        return self._step(*args)

    @torch.no_grad()
    def evaluate_energies(self, x: torch.Tensor, k: int = 0, names: tuple[str, ...] | None = None) -> dict[str, torch.Tensor]:
        """The available energies at level k on x (N, H, C), all or only ``names``: name -> (N,) float32."""
        unknown = set(names or ()) - set(self.energies)
        if unknown:
            raise ValueError(f"no energy named {sorted(unknown)}; this sampler has {sorted(self.energies)}")
        level = self._levels.get(k, torch.full((1,), float(k), device=x.device))
        with self._autocast():
            return {name: fn(x, level).float() for name, (_, fn) in self.energies.items()
                    if names is None or name in names}

    @torch.no_grad()
    def sample(self, n: int | None = None, first_obs: torch.Tensor | None = None,
               generator: torch.Generator | None = None, return_energies: bool = False,
               shard: tuple[int, int] | None = None) -> SampleOutput:
        """Draw N guided samples.

        Args:
            n: number of samples (required when ``first_obs`` is None; else must equal its rows).
            first_obs: None (unconditioned) or (N, obs_dim) NORMALIZED first states to inpaint.
            generator: torch.Generator on the sampler's device, for reproducibility.
            return_energies: also evaluate every available energy on the final samples (k = 0).
            shard: (first row, total rows): these N samples are rows first..first+N-1 of a call of
                ``total`` samples. The noise of the whole call is drawn (the generator advances as that
                call's would) and these rows' share is used, so shards of one call, sampled apart,
                are that call's samples (to the rounding of matmuls at another batch size).
        Returns:
            SampleOutput with trajectories (N, H, obs+act) normalized (float32).
        """
        od, H, C = self.obs_dim, self.horizon, self.obs_dim + self.act_dim
        if first_obs is not None:
            if first_obs.ndim != 2 or first_obs.shape[1] != od:
                raise ValueError(f"first_obs must have shape (N, {od}), got {tuple(first_obs.shape)}")
            if n is not None and n != first_obs.shape[0]:
                raise ValueError(f"n={n} but first_obs has {first_obs.shape[0]} rows; pass one first state per sample")
            n = int(first_obs.shape[0])
            first_obs = first_obs.to(self.device, torch.float32)
        elif n is None or n < 1:
            raise ValueError("pass n >= 1 (number of samples) when first_obs is None")
        dev, g = self.device, self.guidance
        lo, total = (0, n) if shard is None else (int(shard[0]), int(shard[1]))
        if not 0 <= lo <= total - n:
            raise ValueError(f"shard={shard}: rows {lo}..{lo + n - 1} are not inside a call of {total} rows")

        def randn() -> torch.Tensor:  # this shard's rows of the whole call's noise
            z = torch.randn((total, H, C), generator=generator, device=dev)
            return z if total == n else z[lo : lo + n]

        x = g.temperature * randn()
        cond = first_obs is not None
        known_ch = torch.zeros((n, H, 1), device=dev)
        free = torch.ones((1, H, C), device=dev)
        if cond:
            known_ch[:, 0] = 1.0
            free[:, 0, :od] = 0.0
            x[:, 0, :od] = first_obs
        if self._step_fn is None:
            for k in self.steps:
                noise = randn() if k > 1 else None
                x = self._step(x, self._levels[k], known_ch, free, self._coef[k], noise, first_obs,
                               k in self.guided_steps)
        else:
            # compiled: the step's scalars travel as one tensor (no recompilation per step; one graph
            # for guided and one for unguided steps)
            zeros = torch.zeros((n, H, C), device=dev)
            keys = {guide: self._graph_key(x, first_obs, guide) for guide in (False, True)}  # once per call
            for k in self.steps:
                noise = randn() if k > 1 else zeros
                guide = k in self.guided_steps
                x = self._compiled_step(keys[guide], x, self._levels[k], known_ch, free, self._coef_t[k], noise,
                                        first_obs, guide)
        if self.rollout_model is not None:
            x = self._rollout(x)
        out = SampleOutput(x)
        if return_energies:
            out.energies = self.evaluate_energies(x, 0)
        return out


def _clip_rms(d: torch.Tensor, limit: float | None, free: torch.Tensor) -> torch.Tensor:
    """Scale each sample's displacement d (N, H, C) so its per-entry RMS over the free entries is <= limit."""
    if limit is None:
        return d
    rms = (d.pow(2).sum(dim=(1, 2)) / free.sum()).sqrt()
    factor = (limit / rms.clamp_min(1e-12)).clamp(max=1.0)
    return d * factor[:, None, None]
