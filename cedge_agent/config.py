"""All CEDGE hyperparameters, as frozen dataclasses with presets.

Presets:
- ``paper``: exactly the values of the method spec (issue 4), bracketed there.
- ``cpu``: the same architecture with step budgets sized so that one full HalfCheetah target
  (prior + energies) trains in well under an hour on 2 CPU cores, and bfloat16 sampling.
- ``smoke``: tiny budgets and nets, seconds; for tests and wiring checks only.

Robot-dependent architecture (horizon and U-Net channel multipliers) comes from ``ROBOT_ARCH``.
Multipliers compound: channels[i] = base * prod(mults[: i + 1]), i.e. 32/128/256 for [1, 4, 2]
and 32/64/128/256 for [1, 2, 2, 2].
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any, Literal

PRESETS = ("paper", "cpu", "smoke")

# robot -> (horizon H, channel multipliers)
ROBOT_ARCH: dict[str, tuple[int, tuple[int, ...]]] = {
    "HalfCheetah": (4, (1, 4, 2)),
    "Ant": (4, (1, 4, 2)),
    "Walker2d": (32, (1, 2, 2, 2)),
    "Hopper": (32, (1, 2, 2, 2)),
}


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
    # Fraction of each training batch trained WITHOUT first-state inpainting, so the same prior also
    # serves unconditioned sampling (synthetic generation). The denoiser sees a known-mask channel.
    # Not a paper value (the paper always inpaints); 0.0 reproduces it.
    uncond_prob: float = 0.25
    lr: float = 2e-4
    weight_decay: float = 1e-5
    betas: tuple[float, float] = (0.9, 0.999)
    batch_size: int = 64
    steps: int = 500_000
    ema_decay: float = 0.9999  # effective decay min(ema_decay, (1+n)/(10+n)) warms up early
    grad_clip: float | None = None
    log_every: int = 100
    ckpt_every: int = 5_000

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
    lr: float = 2e-4
    weight_decay: float = 1e-4
    batch_size: int = 64  # per domain for the classifiers: 64 source + 64 target
    steps: int = 200_000
    policy_min_log_std: float = -5.0
    policy_max_log_std: float = 2.0
    log_every: int = 100
    ckpt_every: int = 5_000


@dataclass(frozen=True)
class GuidanceConfig:
    """Energy-guided reverse diffusion (Algorithm 3) and the planner around it.

    E = l1 E1 + l2 E2 + l3 E3; h = -grad E; s~ = s + rho_k h with
    rho_k = guidance_scale, then the guidance drift is clipped per sample so that
    ||rho_k h|| <= guidance_clip * ||s|| (the prior's score norm at that step); ``None`` disables the
    clip. The relative clip keeps a badly scaled energy from overpowering the prior at any noise level.
    """

    use_domain: bool = True
    use_return: bool = True
    use_policy: bool = True
    lambda_domain: float = 1.0  # l1 in {0.1, 0.5, 1.0, 2.0}
    lambda_return: float = 1.0  # l2 in {0.1, 0.5, 1.0, 2.0}
    lambda_policy: float = 0.1  # l3
    guidance_scale: float = 1.0  # rho_k, constant over k
    guidance_clip: float | None = 1.0
    temperature: float = 0.5  # scales the initial noise tau_T only
    # E3's gradient reaches the actions only (False) or also the states (True). Measured on
    # HalfCheetah-gravity-0.5 (benchmarks/guidance_sweep.py): through the states it drags them to
    # where the behaviour policy is most peaked, off the data manifold (target-dynamics RMSE of
    # generated transitions 2.8 vs 0.72 unguided); on the actions only it stays at 0.74-0.82.
    policy_state_grad: bool = False
    n_candidates: int = 64
    dtype: Literal["float32", "bfloat16"] = "float32"  # autocast dtype of the networks
    # torch.compile the denoiser call and the guidance gradient (inductor fuses the elementwise work
    # that dominates on CPU); compiles once per batch size; eager with a warning if it fails
    compile: bool = False

    @classmethod
    def ablation(cls, name: str, **kw: Any) -> "GuidanceConfig":
        """The paper's ablations: none / domain / return / policy / all."""
        table = {
            "none": (False, False, False),
            "domain": (True, False, False),
            "return": (False, True, False),
            "policy": (False, False, True),
            "all": (True, True, True),
        }
        if name not in table:
            raise ValueError(f"ablation {name!r} unknown; expected one of {sorted(table)}")
        d, r, p = table[name]
        return cls(use_domain=d, use_return=r, use_policy=p, **kw)


@dataclass(frozen=True)
class CEDGEConfig:
    """Everything for one robot: prior, energies, guidance, seed."""

    robot: str = "HalfCheetah"
    preset: str = "paper"
    prior: PriorConfig = field(default_factory=PriorConfig)
    energy: EnergyConfig = field(default_factory=EnergyConfig)
    guidance: GuidanceConfig = field(default_factory=GuidanceConfig)
    seed: int = 0

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        # fields added later are left out at their "as before" default, so the JSON (and the
        # training-resume identity built from it) of an existing config does not change
        if d["energy"].get("return_base_channels") is None:
            d["energy"].pop("return_base_channels", None)
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "CEDGEConfig":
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


def robot_of(task: str) -> str:
    """'HalfCheetah-gravity-0.5' -> 'HalfCheetah'."""
    robot = task.split("-")[0]
    if robot not in ROBOT_ARCH:
        raise ValueError(f"task {task!r}: robot {robot!r} unknown; expected one of {sorted(ROBOT_ARCH)}")
    return robot


def make_config(preset: str = "paper", robot: str = "HalfCheetah", seed: int = 0, **overrides: Any) -> CEDGEConfig:
    """Build the config of a preset for a robot (or a task id such as 'Walker2d-friction-0.5').

    ``overrides`` replace top-level fields (``prior=``, ``energy=``, ``guidance=``).
    """
    if preset not in PRESETS:
        raise ValueError(f"preset {preset!r} unknown; expected one of {PRESETS}")
    robot = robot_of(robot)
    horizon, mults = ROBOT_ARCH[robot]
    prior = PriorConfig(horizon=horizon, dim_mults=mults)
    energy = EnergyConfig()
    # compiled sampling: ~2x on CPU (benchmarks/bench_sampler.py) for ~1 minute of compilation per
    # batch size, paid back within a few planner decisions or generation batches
    guidance = GuidanceConfig(compile=preset in ("paper", "cpu"))
    if preset == "cpu":
        # Measured on the loaded 2-core box with torch.set_num_threads(1): 0.105 s per prior step and
        # 0.059 s per energy step (HalfCheetah, batch 64): 8k + 6k steps ~ 20 min in total.
        prior = dataclasses.replace(prior, steps=8_000, ema_decay=0.999, log_every=50, ckpt_every=1_000)
        energy = dataclasses.replace(energy, steps=6_000, lr=1e-3, log_every=50, ckpt_every=1_000)
        # Half-width return network (16/64/128 for H=4). Measured on the loaded 2-core box, 1 thread:
        # its gradient at 640 samples drops 70 -> 32 ms (fp32), 49 -> 32 ms (bf16); it ranks the 64
        # candidates and guides, the prior (full width) still generates. The paper preset keeps 32.
        energy = dataclasses.replace(energy, return_base_channels=16)
        guidance = dataclasses.replace(guidance, dtype="bfloat16")
    elif preset == "smoke":
        prior = dataclasses.replace(
            prior, base_channels=8, time_emb_dim=8, n_groups=4, steps=60, batch_size=32,
            ema_decay=0.99, lr=2e-3, log_every=10, ckpt_every=30,
        )
        energy = dataclasses.replace(energy, hidden=32, steps=60, batch_size=32, lr=2e-3, log_every=10, ckpt_every=30)
        guidance = dataclasses.replace(guidance, n_candidates=8)
    cfg = CEDGEConfig(robot=robot, preset=preset, prior=prior, energy=energy, guidance=guidance, seed=seed)
    return dataclasses.replace(cfg, **overrides) if overrides else cfg
