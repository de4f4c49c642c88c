"""CEDGE's hyperparameters as frozen, validated dataclasses: the prior, the energies, the guidance.

The defaults are the paper's values; the presets (``cedge_agent/presets/*.toml``) set the rest.
U-Net channel multipliers compound: channels[i] = base * prod(mults[: i + 1]), i.e. 32/128/256
for [1, 4, 2] and 32/64/128/256 for [1, 2, 2, 2].
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any, Literal

from cedge_agent.validation import (
    DTYPE,
    INTERVAL,
    SEED,
    STEPS,
    boolean,
    check_fields,
    int_tuple,
    integer,
    number,
    number_tuple,
    one_of,
    optional,
)
from odrl_envs.tasks import ROBOTS

MAX_CHANNELS = 1024  # widest U-Net layer a config may ask for (the paper's widest is 256)


@dataclass(frozen=True)
class PriorConfig:
    """Trajectory diffusion prior: temporal U-Net denoiser predicting tau_0, and its training."""

    horizon: int = 4
    dim_mults: tuple[int, ...] = (1, 4, 2)
    base_channels: int = 32
    time_emb_dim: int = 32
    kernel_size: int = 5
    n_groups: int = 8  # GroupNorm groups
    n_timesteps: int = 20  # T, discrete cosine schedule
    cosine_s: float = 0.008
    # Fraction of each training batch whose first state is noised like the rest (the paper's plain
    # tau_0-regression, Algorithm 1, is 1.0); the others keep it clean and out of the loss, as the
    # planner inpaints it, so one prior serves planning and unconditioned generation.
    uncond_prob: float = 0.25
    # An extra input channel flags the inpainted first state (1) to the denoiser; the paper's
    # denoiser sees the trajectory alone (False).
    mask_channel: bool = True
    lr: float = 2e-4
    weight_decay: float = 1e-5
    betas: tuple[float, float] = (0.9, 0.999)
    batch_size: int = 64
    steps: int = 500_000
    ema_decay: float = 0.9999  # effective decay min(ema_decay, (1+n)/(10+n)) warms up early
    grad_clip: float | None = None
    log_every: int = 100
    ckpt_every: int = 5_000
    # Training recipe. Defaults reproduce the plain recipe (fp32, cosine from the first step, every
    # entry weighted alike); the cpu preset uses large bfloat16 batches, warm-up and Diffuser's
    # first-action weight, which decide whether a prior trained for minutes can plan.
    dtype: Literal["float32", "bfloat16"] = "float32"  # autocast dtype of the training step (weights stay fp32)
    warmup_steps: int = 0  # linear warm-up of the learning rate, then cosine decay
    lr_final_ratio: float = 0.0  # the cosine decays to lr * lr_final_ratio
    action_weight: float = 1.0  # loss weight of a_0, the action a planner executes (Diffuser: 10)
    # Every N steps (0: never), the EMA prior's physical error: segments sampled from fixed first
    # states of the data, replayed through the true SOURCE simulator (see prior_model_error).
    model_error_every: int = 0
    model_error_states: int = 256

    def __post_init__(self) -> None:
        check_fields(self, {
            "horizon": integer(2, 1024), "dim_mults": int_tuple(1, 16, 1, 6), "base_channels": integer(1, 512),
            "time_emb_dim": integer(1, 1024), "kernel_size": integer(1, 31), "n_groups": integer(1, 256),
            "n_timesteps": integer(1, 1000), "cosine_s": number(0, 1, lo_open=True), "uncond_prob": number(0, 1), "mask_channel": boolean,
            "lr": number(0, 1, lo_open=True), "weight_decay": number(0, 10), "betas": number_tuple(2, 0, 1, hi_open=True),
            "batch_size": integer(1, 65_536), "steps": STEPS, "ema_decay": number(0, 1),
            "grad_clip": optional(number(0, 1e6, lo_open=True)), "log_every": INTERVAL, "ckpt_every": INTERVAL,
            "dtype": DTYPE, "warmup_steps": integer(0, 100_000_000), "lr_final_ratio": number(0, 1),
            "action_weight": number(0, 10_000, lo_open=True), "model_error_every": integer(0, 100_000_000),
            "model_error_states": integer(1, 100_000),
        })
        widths = self.channels()
        if max(widths) > MAX_CHANNELS:
            raise ValueError(f"PriorConfig: base_channels {self.base_channels} x dim_mults {list(self.dim_mults)} gives "
                             f"a {max(widths)}-channel layer (limit {MAX_CHANNELS}); lower base_channels")
        if self.kernel_size % 2 == 0:
            raise ValueError(f"PriorConfig: kernel_size must be odd (same-length convolutions), got {self.kernel_size}")
        if any(w % self.n_groups for w in widths):
            raise ValueError(f"PriorConfig: n_groups {self.n_groups} must divide every channel width {list(widths)}")

    def channels(self) -> tuple[int, ...]:
        """Compounded channel widths, e.g. (32, 128, 256)."""
        return self.channels_from(self.base_channels)

    def channels_from(self, base: int) -> tuple[int, ...]:
        """Compounded widths of the prior's multipliers from another base width."""
        out, c = [], int(base)
        for m in self.dim_mults:
            c *= m
            out.append(c)
        return tuple(out)


@dataclass(frozen=True)
class EnergyConfig:
    """The three per-target energies and their joint training."""

    hidden: int = 256  # domain classifiers and behaviour policy (two hidden layers)
    return_kernel_size: int = 3  # half U-Net for the return energy
    # Base width of the return energy's half U-Net; None = the prior's base_channels (the paper:
    # "a half U-Net" of the prior's widths). The prior's multipliers are kept either way, so 16
    # gives 16/64/128 for HalfCheetah. Its gradient is the costliest term of a guided step.
    return_base_channels: int | None = None
    gamma: float = 0.99
    # "segment": sum_{t<H} gamma^t r_t (the spec); "rtg": discounted return-to-go from the
    # segment's first step to the end of its episode (longer-sighted, noisier target).
    return_target: Literal["segment", "rtg"] = "segment"
    # The return energy's segments per batch: "balanced" (half source, half target) or "union"
    # (uniform over D_src u D_trg, the paper's Algorithm 2)
    return_batches: Literal["balanced", "union"] = "balanced"
    lr: float = 2e-4
    weight_decay: float = 1e-4
    batch_size: int = 64  # per domain for the classifiers: 64 source + 64 target
    steps: int = 200_000
    policy_min_log_std: float = -5.0
    policy_max_log_std: float = 2.0
    log_every: int = 100
    ckpt_every: int = 5_000
    # Train the domain classifiers on noised segments x_k (k ~ U{0..T}, the first state inpainted as in
    # sampling) with k / T as an input, as the return energy is, so that guidance at x_k asks them
    # about the distribution they saw; False: clean transitions (the paper's), level ignored.
    domain_noise: bool = False
    # Also train a target dynamics model s' = f(s, a, domain) on source + target transitions (one
    # network, the domain as an input, so the 5,000 target transitions correct what the source data
    # teach), for the dynamics pull of guidance (GuidanceConfig.dynamics_pull) and the dynamics
    # energy E4 = sum_t ||(s'_t - f(s_t, a_t)) / sigma||^2 / 2 (sigma: its per-dim target residual RMS).
    dynamics: bool = False
    dynamics_hidden: int = 512  # three hidden layers
    dynamics_batch_size: int = 256  # source transitions per step (and target ones, unless set below)
    # target transitions per step; 0: a source dynamics model (E4 and the pull read its source head),
    # not the default: policies trained on its samples were worse than on a target head's
    dynamics_target_batch_size: int | None = None
    dynamics_standardize: bool = False  # learn the one-step change standardized per dimension
    dynamics_lr: float | None = None  # its own Adam group: this lr, no weight decay, warm-up + cosine
    dynamics_dtype: Literal["float32", "bfloat16"] = "float32"  # autocast of its training step
    # its own number of training steps (None: ``steps``): a regression trained to precision needs
    # many small steps, the classifiers and the return energy do as well with few large ones
    dynamics_steps: int | None = None
    # autocast of the domain, return and policy energies' training step (fp32 master weights; losses
    # and the policy's log-density in fp32): AMX runs bf16 matrix work several times faster
    dtype: Literal["float32", "bfloat16"] = "float32"
    # learning-rate schedule of the three energies: None = constant (as before); a step count =
    # linear warm-up over it, then cosine to lr * lr_final_ratio (what lets large batches use few steps)
    warmup_steps: int | None = None
    lr_final_ratio: float = 1.0

    def __post_init__(self) -> None:
        check_fields(self, {
            "dynamics": boolean, "dynamics_hidden": integer(1, 8192), "dynamics_batch_size": integer(1, 65_536),
            "dynamics_target_batch_size": optional(integer(0, 65_536)), "dynamics_standardize": boolean,
            "dynamics_lr": optional(number(0, 1, lo_open=True)), "dynamics_dtype": DTYPE, "dtype": DTYPE,
            "dynamics_steps": optional(STEPS), "warmup_steps": optional(integer(0, 100_000_000)), "lr_final_ratio": number(0, 1),
            "hidden": integer(1, 4096), "return_kernel_size": integer(1, 31),
            "return_base_channels": optional(integer(1, 512)), "gamma": number(0, 1), "return_target": one_of("segment", "rtg"),
            "return_batches": one_of("balanced", "union"),
            "lr": number(0, 1, lo_open=True), "weight_decay": number(0, 10), "batch_size": integer(2, 65_536),
            "steps": STEPS, "policy_min_log_std": number(-20, 5), "policy_max_log_std": number(-20, 5),
            "log_every": INTERVAL, "ckpt_every": INTERVAL, "domain_noise": boolean,
        })
        if self.policy_min_log_std >= self.policy_max_log_std:
            raise ValueError(f"EnergyConfig: policy_min_log_std ({self.policy_min_log_std}) must be below "
                             f"policy_max_log_std ({self.policy_max_log_std})")


# EnergyConfig fields added later, at their "as before" values: left out of the config's JSON, the
# energies' metadata and their resume identity, so artifacts made before them keep their hashes
ENERGY_LATER_DEFAULTS: dict[str, Any] = {"return_base_channels": None, "domain_noise": False, "dynamics": False,
                                         "dynamics_hidden": 512, "dynamics_batch_size": 256,
                                         "dynamics_target_batch_size": None, "dynamics_standardize": False,
                                         "dynamics_lr": None, "dynamics_dtype": "float32", "dtype": "float32",
                                         "dynamics_steps": None, "warmup_steps": None, "lr_final_ratio": 1.0,
                                         "return_batches": "balanced"}
# likewise for the prior (its cache key) and the guidance (a run's config)
PRIOR_LATER_DEFAULTS: dict[str, Any] = {"mask_channel": True}
GUIDANCE_LATER_DEFAULTS: dict[str, Any] = {"policy_energy": "neg_log_likelihood", "step_limit": "none"}


def _without_later_defaults(d: dict[str, Any], later: dict[str, Any]) -> dict[str, Any]:
    for name, default in later.items():
        if d.get(name) == default and type(d.get(name)) is type(default):
            d.pop(name)
    return d


def energy_dict(config: EnergyConfig) -> dict[str, Any]:
    return _without_later_defaults(dataclasses.asdict(config), ENERGY_LATER_DEFAULTS)


def prior_dict(config: PriorConfig) -> dict[str, Any]:
    return _without_later_defaults(dataclasses.asdict(config), PRIOR_LATER_DEFAULTS)


def guidance_dict(config: GuidanceConfig) -> dict[str, Any]:
    return _without_later_defaults(dataclasses.asdict(config), GUIDANCE_LATER_DEFAULTS)


@dataclass(frozen=True)
class GuidanceConfig:
    """Energy-guided reverse diffusion (Algorithm 3) and the planner around it.

    E = l1 E1 + l2 E2 + l3 E3 and h = -grad E. Where the guidance acts is ``form``:

    - ``"score"`` (the paper's Algorithm 3): h is taken at the noisy sample (x_k, k) and added to
      the prior's score, s~ = s + rho h, the drift clipped per sample to
      ||rho h|| <= guidance_clip * ||s||; x_{k-1} = (x_k + beta_k s~) / sqrt(alpha_k) + noise. The
      update multiplies the drift by beta_k / sqrt(alpha_k) (31.6 at k = T).
    - ``"mean"`` (classifier guidance, as Diffuser): h at (x_k, k) moves the posterior mean by
      rho sigma_k^2 h, the displacement's per-entry RMS clipped to guidance_clip * sigma_k.
    - ``"x0"``: h is taken at the denoiser's clean estimate x0_hat (level 0, where the energies
      were trained) and moves it, x0~ = x0_hat + rho h, per-entry RMS clipped to guidance_clip
      (normalized units); the posterior mean is computed from x0~.

    ``normalize_terms`` scales each term's gradient to unit per-entry RMS per sample before the
    weights l_i, so rho is a displacement size, not an energy-unit product. No guidance is applied
    at the ``skip_noisiest`` noisiest steps nor at the last ``stop_grad_steps`` steps
    (Diffuser's t_stopgrad).

    ``dynamics_pull`` (alpha, needs energies trained with ``energy.dynamics``) acts at every step
    on the clean estimate, after the terms above: x0~[t+1, s] += alpha (f(x0~[t]) - x0~[t+1, s]),
    the x0-form gradient step of sum_t ||s'_t - f(s_t, a_t)||^2 / 2 with the target dynamics model
    f held fixed (no gradient through its inputs: through them the step is ill-conditioned and
    raises the energy it descends). It corrects the prior's own physics error as well as
    the source-target shift, which E1 (a density ratio) cannot; 0 = off (the paper's guidance). The
    score form's clip is relative to the score computed from the pulled estimate.
    """

    use_domain: bool = True
    use_return: bool = True
    use_policy: bool = True
    lambda_domain: float = 1.0  # l1 in {0.1, 0.5, 1.0, 2.0}
    lambda_return: float = 1.0  # l2 in {0.1, 0.5, 1.0, 2.0}
    lambda_policy: float = 0.1  # l3
    guidance_scale: float = 1.0  # rho_k, constant over the guided steps
    guidance_clip: float | None = 1.0
    form: Literal["score", "mean", "x0"] = "score"
    normalize_terms: bool = False
    stop_grad_steps: int = 0  # no guidance at k <= stop_grad_steps
    skip_noisiest: int = 0  # no guidance at k > T - skip_noisiest
    # The reverse-sampling temperature: scales the initial noise tau_T and the noise of every
    # reverse step (1 = the prior's own distribution; lower = more typical samples).
    temperature: float = 0.5
    # E3's gradient reaches the actions only (False) or the whole segment (True, the paper's):
    # through the states it drags them off the data manifold, to where the policy peaks (docs/design.md)
    policy_state_grad: bool = False
    # E3 = +sum_t log pi(a_t|s_t) ("log_likelihood", the paper's Eq. 9: descending it moves actions
    # away from the source policy's preferences) or -sum_t log pi ("neg_log_likelihood": toward them)
    policy_energy: Literal["neg_log_likelihood", "log_likelihood"] = "neg_log_likelihood"
    # "noise": each sample's guidance displacement of a reverse step is held to a per-entry RMS of
    # that step's posterior noise std (the paper is silent on rho_k); "none": as rho_k gives it
    step_limit: Literal["none", "noise"] = "none"
    n_candidates: int = 64
    dtype: Literal["float32", "bfloat16"] = "float32"  # autocast dtype of the networks
    # torch.compile the denoiser call and the guidance gradient (inductor fuses the elementwise work
    # that dominates on CPU); compiles once per batch size; eager with a warning if it fails
    compile: bool = False
    dynamics_pull: float = 0.0
    # After the last reverse step, a pass in time order: s_{t+1} += beta (f(s_t, a_t) - s_{t+1}) for
    # t = 0 .. H-2, each from the already corrected s_t (the pull above moves all next states at once
    # from the previous estimate of s_t, so even alpha = 1 leaves s_{t+1} != f(s_t, a_t)); beta = 1 is a
    # rollout of f under the sampled actions. 0 = off.
    dynamics_rollout: float = 0.0

    def __post_init__(self) -> None:
        weight = number(0, 1e6)
        check_fields(self, {
            "use_domain": boolean, "use_return": boolean, "use_policy": boolean, "lambda_domain": weight,
            "lambda_return": weight, "lambda_policy": weight, "guidance_scale": weight,
            "guidance_clip": optional(number(0, 1e6, lo_open=True)), "form": one_of("score", "mean", "x0"),
            "normalize_terms": boolean, "stop_grad_steps": integer(0, 1000), "skip_noisiest": integer(0, 1000),
            "temperature": number(0, 10), "policy_state_grad": boolean,
            "policy_energy": one_of("neg_log_likelihood", "log_likelihood"), "step_limit": one_of("none", "noise"),
            "n_candidates": integer(1, 4096), "dtype": DTYPE, "compile": boolean, "dynamics_pull": number(0, 1),
            "dynamics_rollout": number(0, 1),
        })

@dataclass(frozen=True)
class CEDGEConfig:
    """Everything for one robot: prior, energies, guidance, seed."""

    robot: str = "HalfCheetah"
    preset: str = "paper"
    prior: PriorConfig = field(default_factory=PriorConfig)
    energy: EnergyConfig = field(default_factory=EnergyConfig)
    guidance: GuidanceConfig = field(default_factory=GuidanceConfig)
    seed: int = 0

    def __post_init__(self) -> None:
        check_fields(self, {"robot": one_of(*ROBOTS), "seed": SEED})
        if not isinstance(self.preset, str) or not self.preset:
            raise ValueError(f"CEDGEConfig: preset must be a preset's name, got {self.preset!r}")

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        # fields added later are left out at their "as before" default, so the JSON (and the
        # training-resume identity built from it) of an existing config does not change
        d["energy"] = energy_dict(self.energy)
        d["prior"] = prior_dict(self.prior)
        d["guidance"] = guidance_dict(self.guidance)
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CEDGEConfig:
        return cls(
            robot=d["robot"],
            preset=d["preset"],
            prior=prior_config_from_dict(d["prior"]),
            energy=EnergyConfig(**d["energy"]),
            guidance=GuidanceConfig(**d["guidance"]),
            seed=int(d["seed"]),
        )


def prior_config_from_dict(d: dict[str, Any]) -> PriorConfig:
    d = dict(d)
    d["dim_mults"] = tuple(d["dim_mults"])
    d["betas"] = tuple(d["betas"])
    return PriorConfig(**d)
