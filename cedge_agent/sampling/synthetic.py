"""Synthetic target data: guided generation, reward annotation, terminal flags, two-stage filtering.

Pipeline (CEDGE-Policy)::

    segments (B, H, obs+act), env scale  <- guided sampler, unconditioned, from Gaussian noise
    -> per segment: domain energy E1 and return energy E2 (on the clean sample)
    -> two-stage filter: keep the keep_domain fraction with the lowest E1, then of those the
       keep_return fraction with the lowest E2
    -> transitions (s_t, a_t, s_{t+1}) for t < H-1 (the last action of a segment has no successor)
    -> rewards from the reward model r(s, a, s'); terminals from the task's own health rule on s'
    -> a D4RL-layout dataset (kind "synthetic") with metadata, summary statistics and the measured
       target-dynamics error of unguided / guided / guided+filtered samples next to source
       transitions replayed in the target world.

Terminal flags (decision): a synthetic transition is terminal when its s' violates the task's
gymnasium v5 health rule, read from the task's own env (`terminal_rule`); the segment's later
transitions are dropped, because the episode would have ended there. HalfCheetah never
terminates. A segment whose first state already violates the rule is discarded before filtering
(its episode would have ended earlier; counted in stats["n_segments_unhealthy_start"]), so the
filter fractions apply to the valid segments. Every segment's last kept transition carries `timeouts = True`, so each segment is one
(short) episode in the D4RL layout and no transition bootstraps across segments.
The rules, on observation o = [qpos[skip:], qvel] (x, and y for Ant, left out):
- Hopper: healthy iff all(state_min < o[1:] < state_max), z_min < o[0] < z_max, angle_min < o[1] <
  angle_max. The env checks qvel unclipped, the observation holds qvel clipped to +-10, so a
  velocity beyond +-100 cannot be seen from the observation (never met in practice).
- Walker2d: healthy iff z_min < o[0] < z_max and angle_min < o[1] < angle_max.
- Ant: healthy iff all(isfinite(o)) and z_min <= o[0] <= z_max.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from cedge_agent.config import GuidanceConfig
from cedge_agent.sampling.sampler import GuidedSampler
from cedge_agent.validation import check_fields
from odrl_envs.datasets.hdf5io import write_dataset
from odrl_envs.dynamics import TrueDynamics
from odrl_envs.tasks import robot_of

# --------------------------------------------------------------------------------------------------
# Terminal rules
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TerminalRule:
    """The health rule of one task on observations; `rule(next_obs (N, obs)) -> terminals (N,) bool`."""

    robot: str
    terminate_when_unhealthy: bool = False
    z_range: tuple[float, float] | None = None
    angle_range: tuple[float, float] | None = None
    state_range: tuple[float, float] | None = None

    def __call__(self, next_obs: np.ndarray) -> np.ndarray:
        o = np.asarray(next_obs, np.float64)
        if o.ndim != 2:
            raise ValueError(f"TerminalRule: next_obs must be (N, obs_dim); got shape {o.shape}")
        n = o.shape[0]
        if self.robot == "HalfCheetah" or not self.terminate_when_unhealthy:
            return np.zeros(n, bool)
        if self.robot == "Hopper":
            lo, hi = self.state_range
            healthy = np.all((o[:, 1:] > lo) & (o[:, 1:] < hi), axis=1)
            healthy &= (o[:, 0] > self.z_range[0]) & (o[:, 0] < self.z_range[1])
            healthy &= (o[:, 1] > self.angle_range[0]) & (o[:, 1] < self.angle_range[1])
        elif self.robot == "Walker2d":
            healthy = (o[:, 0] > self.z_range[0]) & (o[:, 0] < self.z_range[1])
            healthy &= (o[:, 1] > self.angle_range[0]) & (o[:, 1] < self.angle_range[1])
        elif self.robot == "Ant":
            healthy = np.all(np.isfinite(o), axis=1) & (o[:, 0] >= self.z_range[0]) & (o[:, 0] <= self.z_range[1])
        else:
            raise ValueError(f"TerminalRule: robot {self.robot!r} unknown; expected HalfCheetah, Hopper, Walker2d or Ant")
        return ~healthy


def terminal_rule(task: str) -> TerminalRule:
    """The health rule of `task` (any registered id), read from its own gymnasium env's settings."""
    import gymnasium

    import odrl_envs  # noqa: F401  (registers the ids)

    robot = robot_of(task)
    if robot not in ("HalfCheetah", "Hopper", "Walker2d", "Ant"):
        raise ValueError(f"terminal_rule: task {task!r} has no known robot; ids look like 'Hopper-gravity-0.5'")
    if task not in gymnasium.registry:
        raise ValueError(f"terminal_rule: task {task!r} is not a registered gymnasium id (import odrl_envs first?)")
    env = gymnasium.make(task)
    u = env.unwrapped
    env.close()

    def rng(name: str) -> tuple[float, float] | None:
        v = getattr(u, name, None)
        return None if v is None else (float(v[0]), float(v[1]))

    return TerminalRule(
        robot=robot,
        terminate_when_unhealthy=bool(getattr(u, "_terminate_when_unhealthy", False)),
        z_range=rng("_healthy_z_range"),
        angle_range=rng("_healthy_angle_range"),
        state_range=rng("_healthy_state_range"),
    )


# --------------------------------------------------------------------------------------------------
# Filtering
# --------------------------------------------------------------------------------------------------


def n_kept(n: int, fraction: float) -> int:
    """How many of n items a fraction keeps: round(fraction * n), at least 1 when n > 0 and fraction > 0."""
    if not 0 < fraction <= 1:
        raise ValueError(f"filter fraction must lie in (0, 1]; got {fraction}")
    return 0 if n == 0 else max(1, int(round(fraction * n)))


def two_stage_filter(
    domain_energy: np.ndarray, return_energy: np.ndarray, keep_domain: float = 0.1, keep_return: float = 0.5
) -> np.ndarray:
    """Indices (K,) of the kept trajectories, ordered by return energy (lowest first).

    Stage 1 keeps the n_kept(M, keep_domain) trajectories with the lowest domain energy; stage 2
    keeps, of those, the n_kept(stage-1 size, keep_return) with the lowest return energy. Ties go
    to the lower index (stable sort). Non-finite energies rank last.
    """
    e1 = np.asarray(domain_energy, np.float64).reshape(-1)
    e2 = np.asarray(return_energy, np.float64).reshape(-1)
    if e1.shape != e2.shape:
        raise ValueError(f"two_stage_filter: domain_energy {e1.shape} and return_energy {e2.shape} differ in length")
    e1 = np.where(np.isfinite(e1), e1, np.inf)
    e2 = np.where(np.isfinite(e2), e2, np.inf)
    stage1 = np.argsort(e1, kind="stable")[: n_kept(len(e1), keep_domain)]
    stage1 = np.sort(stage1)  # index order, so ties in e2 also go to the lower index
    order = np.argsort(e2[stage1], kind="stable")[: n_kept(len(stage1), keep_return)]
    return stage1[order]


# --------------------------------------------------------------------------------------------------
# Segments -> transitions
# --------------------------------------------------------------------------------------------------


def segments_to_transitions(
    observations: np.ndarray, actions: np.ndarray, rule: Callable[[np.ndarray], np.ndarray] | None = None
) -> dict[str, np.ndarray]:
    """Cut segments into D4RL-layout transitions.

    observations (B, H, obs), actions (B, H, act), env scale -> transitions (s_t, a_t, s_{t+1}),
    t < H-1, in segment order; `rule(next_obs) -> bool` marks terminals and drops the rest of a
    segment after its first terminal. Each segment's last kept transition has timeouts = True
    (unless it is terminal). Returns the D4RL keys without rewards, plus `segment_index` (K,).
    """
    obs, act = np.asarray(observations, np.float32), np.asarray(actions, np.float32)
    if obs.ndim != 3 or act.ndim != 3 or obs.shape[:2] != act.shape[:2]:
        raise ValueError(f"segments_to_transitions: expected (B, H, obs) and (B, H, act); got {obs.shape} and {act.shape}")
    b, h = obs.shape[:2]
    if h < 2:
        raise ValueError(f"segments_to_transitions: a segment needs H >= 2 steps to hold a transition; got H={h}")
    s, a, s2 = obs[:, :-1].reshape(-1, obs.shape[2]), act[:, :-1].reshape(-1, act.shape[2]), obs[:, 1:].reshape(-1, obs.shape[2])
    term = (np.zeros(len(s), bool) if rule is None else np.asarray(rule(s2), bool)).reshape(b, h - 1)
    # keep steps up to and including the first terminal of each segment
    after_terminal = np.cumsum(term, axis=1) - term > 0
    keep = ~after_terminal
    last = np.zeros_like(keep)
    n_keep = keep.sum(1)
    last[np.arange(b), n_keep - 1] = True
    timeouts = last & ~term
    flat = keep.reshape(-1)
    return {
        "observations": s[flat],
        "actions": a[flat],
        "next_observations": s2[flat],
        "terminals": term.reshape(-1)[flat],
        "timeouts": timeouts.reshape(-1)[flat],
        "segment_index": np.repeat(np.arange(b), h - 1)[flat],
    }


# --------------------------------------------------------------------------------------------------
# Quality against the true simulator
# --------------------------------------------------------------------------------------------------


def dynamics_error(task: str, transitions: Mapping[str, np.ndarray], max_transitions: int = 2000, seed: int = 0) -> dict[str, float]:
    """Mean target-dynamics error of transitions (s, a, s') under the true simulator of `task`.

    Error of one transition: RMSE over observation dims (raw units) between s' and the simulator's
    next observation from (s, a). Averaged over up to max_transitions (a seeded random subset),
    over the transitions whose s determines the state exactly (no clipped velocity).
    """

    n = len(transitions["observations"])
    if n == 0:
        return {"mean_rmse": float("nan"), "n": 0}
    idx = np.arange(n)
    if n > max_transitions:
        idx = np.sort(np.random.default_rng(seed).choice(n, max_transitions, replace=False))
    err = TrueDynamics(task).transition_errors(
        transitions["observations"][idx], transitions["actions"][idx], transitions["next_observations"][idx]
    )
    exact = err.exact
    return {
        "mean_rmse": float(err.rmse[exact].mean()) if exact.any() else float("nan"),
        "mean_max_abs": float(err.max_abs[exact].mean()) if exact.any() else float("nan"),
        "n": int(exact.sum()),
    }


# --------------------------------------------------------------------------------------------------
# Generation
# --------------------------------------------------------------------------------------------------


START_STATES = ("noise", "target", "source+target")
#: what CEDGE-Policy's IQL trains on, one batch of `iql.batch_size` per dataset: the paper's
#: synthetic + target, or the source data beside them as well (the generated data then add to the
#: real data instead of replacing the source data)
DOWNSTREAM = ("synthetic+target", "synthetic+source+target")


@dataclass(frozen=True)
class SyntheticConfig:
    """Generation and filtering settings (paper values by default)."""

    budget_transitions: int = 1_000_000  # transitions generated before filtering ((H-1) per segment)
    batch_segments: int = 2048  # segments per sampler call
    keep_domain: float = 0.1  # stage 1: fraction with the lowest domain energy
    keep_return: float = 0.5  # stage 2: of those, fraction with the lowest return energy
    # stage 1's energy: "domain" (E1, the paper's) or "dynamics" (E4, the target dynamics model's
    # residual; needs energies trained with energy.dynamics)
    first_stage: str = "domain"
    # where segments start: "noise" (the paper's: unconditioned, the whole segment generated) or
    # first states inpainted from real data, "target" or "source+target" (drawn uniformly per
    # segment): generation then branches from the states the target world and its data visit
    start_states: str = "noise"
    downstream: str = "synthetic+target"  # IQL's datasets (DOWNSTREAM); the paper's D_syn u D_trg
    # rows of the synthetic data in each IQL batch; 0 gives it iql.batch_size like every other dataset
    # (the paper's 256 per replay buffer). Fewer weight the real target data more.
    synthetic_batch: int = 0
    quality_transitions: int = 2000  # transitions per group checked against the true simulator
    unguided_segments: int = 2048  # segments sampled without guidance, for the quality report only
    seed: int = 0

    def __post_init__(self) -> None:
        check_fields(self, {})  # every float finite
        bad = [k for k, ok in {
            "budget_transitions": self.budget_transitions > 0, "batch_segments": self.batch_segments > 0,
            "keep_domain": 0 < self.keep_domain <= 1, "keep_return": 0 < self.keep_return <= 1,
            "quality_transitions": self.quality_transitions >= 0, "unguided_segments": self.unguided_segments >= 0,
            "first_stage": self.first_stage in ("domain", "dynamics"),
            "start_states": self.start_states in START_STATES,
            "downstream": self.downstream in DOWNSTREAM, "synthetic_batch": self.synthetic_batch >= 0,
        }.items() if not ok]
        if bad:
            raise ValueError(f"SyntheticConfig: invalid {', '.join(f'{k}={getattr(self, k)!r}' for k in bad)}")


#: sample_fn(n_segments, seed) -> (observations (n, H, obs), actions (n, H, act)) in env scale
SampleFn = Callable[[int, int], tuple[np.ndarray, np.ndarray]]
#: energy_fn(observations, actions) -> (domain_energy (n,), return_energy (n,)) of clean segments
EnergyFn = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]


def generate_synthetic(
    task: str,
    sample_fn: SampleFn,
    energy_fn: EnergyFn,
    reward_fn: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray],
    config: SyntheticConfig = SyntheticConfig(),
    *,
    out_path: str | None = None,
    unguided_sample_fn: SampleFn | None = None,
    source_data: Mapping[str, np.ndarray] | None = None,
    provenance: Mapping[str, Any] | None = None,
    progress: bool = True,
    verbose: bool = True,
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Generate, filter and annotate synthetic target transitions; optionally write them.

    task: the target task id (terminal rule, dynamics check, dataset metadata).
    sample_fn / energy_fn: the guided sampler and the energies (see `sampler_fns` for CEDGE's).
    reward_fn(obs, actions, next_obs) -> rewards (N,): e.g. `RewardModel.predict`.
    unguided_sample_fn, source_data: optional, for the quality report (unguided samples; source
        transitions replayed in the target world).
    Returns (arrays in D4RL layout, metadata); with out_path also writes them via
    `odrl_envs.datasets.write_dataset` (atomic, content-hashed).
    """
    from tqdm.auto import tqdm

    rule = terminal_rule(task)
    t0 = time.perf_counter()
    obs_parts, act_parts, e1_parts, e2_parts = [], [], [], []
    generated, batch_i, n_nonfinite, n_unhealthy_start = 0, 0, 0, 0
    bar = tqdm(total=config.budget_transitions, desc="synthetic transitions", unit="tr", disable=not progress, dynamic_ncols=True)
    horizon = None
    while generated < config.budget_transitions:
        remaining = config.budget_transitions - generated
        # every call draws a full batch (a compiled sampler then never recompiles for a last, smaller
        # batch); the segments beyond the budget are dropped
        n = config.batch_segments
        o, a = sample_fn(n, config.seed + batch_i)
        o, a = np.asarray(o, np.float32), np.asarray(a, np.float32)
        if o.ndim != 3 or a.ndim != 3 or o.shape[:2] != a.shape[:2] or o.shape[0] != n:
            raise ValueError(f"sample_fn returned shapes {o.shape} and {a.shape}; expected ({n}, H, obs) and ({n}, H, act)")
        horizon = o.shape[1]
        if horizon < 2:
            raise ValueError(f"sample_fn returned segments of H={horizon}; transitions need H >= 2")
        n = min(n, math.ceil(remaining / (horizon - 1)))
        o, a = o[:n], a[:n]
        finite = np.isfinite(o).all((1, 2)) & np.isfinite(a).all((1, 2))
        n_nonfinite += int((~finite).sum())
        o, a = o[finite], a[finite]
        # a segment that starts in an unhealthy state belongs to an episode that had already ended
        healthy_start = ~rule(o[:, 0])
        n_unhealthy_start += int((~healthy_start).sum())
        o, a = o[healthy_start], a[healthy_start]
        e1, e2 = energy_fn(o, a)
        obs_parts.append(o), act_parts.append(a)
        e1_parts.append(np.asarray(e1, np.float64).reshape(-1)), e2_parts.append(np.asarray(e2, np.float64).reshape(-1))
        step = n * (horizon - 1)
        generated += step
        batch_i += 1
        bar.update(min(step, remaining))
    bar.close()
    gen_time = time.perf_counter() - t0
    obs, act = np.concatenate(obs_parts), np.concatenate(act_parts)
    e1, e2 = np.concatenate(e1_parts), np.concatenate(e2_parts)
    if len(obs) == 0:
        raise RuntimeError(
            "generate_synthetic: every sampled segment was non-finite or started in an unhealthy state; "
            "check the sampler, its prior and the guidance scale"
        )

    kept = np.sort(two_stage_filter(e1, e2, config.keep_domain, config.keep_return))
    trans = segments_to_transitions(obs[kept], act[kept], rule)
    trans["rewards"] = np.asarray(reward_fn(trans["observations"], trans["actions"], trans["next_observations"]), np.float32).reshape(-1)
    if trans["rewards"].shape != (len(trans["observations"]),) or not np.isfinite(trans["rewards"]).all():
        raise ValueError("reward_fn must return finite rewards of shape (N,)")
    seg_index = trans.pop("segment_index")

    # quality: target-dynamics error of unguided / guided / guided+filtered / replayed source
    q: dict[str, Any] = {}
    if config.quality_transitions > 0:
        # a seeded subset of the unfiltered segments (enough for quality_transitions transitions)
        n_seg = min(len(obs), math.ceil(config.quality_transitions / (horizon - 1)))
        sub = np.sort(np.random.default_rng(config.seed).choice(len(obs), n_seg, replace=False))
        guided_all = segments_to_transitions(obs[sub], act[sub])
        q["guided"] = dynamics_error(task, guided_all, config.quality_transitions, config.seed)
        q["guided_filtered"] = dynamics_error(task, trans, config.quality_transitions, config.seed)
        if unguided_sample_fn is not None and config.unguided_segments > 0:
            uo, ua = unguided_sample_fn(config.unguided_segments, config.seed + 999_983)
            uo, ua = np.asarray(uo, np.float32), np.asarray(ua, np.float32)
            ok = np.isfinite(uo).all((1, 2)) & np.isfinite(ua).all((1, 2))
            q["unguided"] = dynamics_error(task, segments_to_transitions(uo[ok], ua[ok]), config.quality_transitions, config.seed)
        if source_data is not None:
            q["source_replayed"] = dynamics_error(task, source_data, config.quality_transitions, config.seed)
    quality = {f"{k}_dynamics_rmse": v["mean_rmse"] for k, v in q.items()}

    seg_returns = np.bincount(seg_index, weights=trans["rewards"].astype(np.float64), minlength=len(kept))
    stats = {
        "n_segments_generated": int(len(obs) + n_nonfinite + n_unhealthy_start),
        "n_segments_nonfinite": int(n_nonfinite),
        "n_segments_unhealthy_start": int(n_unhealthy_start),
        "n_segments_valid": int(len(obs)),
        "n_segments_after_domain_filter": int(n_kept(len(obs), config.keep_domain)),
        "first_stage_energy": config.first_stage,  # with "dynamics" the domain_energy_* rows hold E4
        "n_segments_kept": int(len(kept)),
        "n_transitions_generated": int(len(obs) * (horizon - 1)),
        "n_transitions": int(len(trans["observations"])),
        "horizon": int(horizon),
        "terminal_fraction": float(trans["terminals"].mean()),
        "reward_mean": float(trans["rewards"].mean()),
        "reward_std": float(trans["rewards"].std()),
        "domain_energy_all": _summary(e1),
        "domain_energy_kept": _summary(e1[kept]),
        "return_energy_all": _summary(e2),
        "return_energy_kept": _summary(e2[kept]),
        "generation_seconds": round(gen_time, 3),
        "segments_per_second": float(len(obs) / max(gen_time, 1e-9)),
        "transitions_per_second": float(len(obs) * (horizon - 1) / max(gen_time, 1e-9)),
    }
    metadata: dict[str, Any] = {
        "task": task,
        "kind": "synthetic",
        "generator": "cedge guided diffusion (unconditioned) + two-stage filter",
        "synthetic_config": dataclasses.asdict(config),
        "terminal_rule": dataclasses.asdict(rule),
        "stats": stats,
        "quality": quality,
        "quality_detail": q,
        # every segment is a short episode: its return is not an episode return of the task
        "return_mean": float(seg_returns.mean()),
        "return_std": float(seg_returns.std()),
        "normalized_score": None,
        "return_note": f"returns are over synthetic segments of at most {horizon - 1} transitions",
        "provenance": dict(provenance or {}),
    }
    arrays = {k: trans[k] for k in ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")}
    if verbose:
        print(format_quality(quality, stats))
    if out_path is not None:
        metadata = write_dataset(out_path, arrays, metadata)
    return arrays, metadata


def _summary(x: np.ndarray) -> dict[str, float]:
    x = np.asarray(x, np.float64)
    x = x[np.isfinite(x)]
    if len(x) == 0:
        return {"mean": float("nan"), "min": float("nan"), "max": float("nan")}
    return {"mean": float(x.mean()), "std": float(x.std()), "min": float(x.min()), "max": float(x.max())}


def format_quality(quality: Mapping[str, float], stats: Mapping[str, Any]) -> str:
    """One readable block: dynamics error per group and the filter's counts."""
    lines = [
        f"synthetic data: {stats['n_transitions']} transitions kept of {stats['n_transitions_generated']} generated "
        f"({stats['n_segments_kept']}/{stats['n_segments_generated']} segments, H={stats['horizon']}); "
        f"{stats['transitions_per_second']:.0f} transitions/s",
        "mean target-dynamics RMSE of (s, a, s') vs the true simulator (lower = more target-like):",
    ]
    for name in ("source_replayed", "unguided", "guided", "guided_filtered"):
        key = f"{name}_dynamics_rmse"
        if key in quality:
            lines.append(f"  {name:<16s} {quality[key]:.4f}")
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------------
# CEDGE's sampler and energies behind the SampleFn / EnergyFn interface
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SamplerFns:
    """`sample` (guided), `unguided_sample` (the prior alone) and `energy` for `generate_synthetic`."""

    sample: SampleFn
    unguided_sample: SampleFn
    energy: EnergyFn


def sampler_fns(
    prior: Any, energies: Any, guidance: Any = None, energy_batch: int = 8192,
    action_low: float | np.ndarray = -1.0, action_high: float | np.ndarray = 1.0, first_stage: str = "domain",
    start_states: np.ndarray | None = None,
) -> SamplerFns:
    """Wrap a trained `TrajectoryPrior` and `EnergySet` for generation.

    Without ``start_states`` sampling is unconditioned (no first-state inpainting): every segment
    starts from Gaussian noise at the guidance temperature, guided by the enabled energy terms of
    `guidance` (a GuidanceConfig; default: all three). With ``start_states`` (M, obs_dim), env-scale
    observations, each segment's first state is one of them, drawn uniformly with the call's seed,
    and inpainted; the unguided sampler of the quality report draws the same ones. Segments come back in env scale: observations
    unnormalized with the prior's normalizer, actions as sampled (the prior's action scale, i.e.
    the env's), clipped to [action_low, action_high] ([-1, 1] for every robot here). `energy` evaluates E1 (domain)
    and E2 (return, = -J) at noise level 0 on the normalized clean segments, in chunks; with
    ``first_stage="dynamics"`` it gives E4 (the target dynamics model's energy) in E1's place.
    """
    import torch

    g = guidance or GuidanceConfig()
    if first_stage == "dynamics" and getattr(energies, "dynamics", None) is None:
        raise ValueError("synthetic.first_stage='dynamics' needs energies trained with a dynamics model; "
                         "retrain them with --set cedge.energy.dynamics=true or use synthetic.first_stage=domain")
    guided = GuidedSampler.from_models(prior, energies, g)
    # the unguided sampler only feeds the one-off quality report: never worth a compilation
    unguided = GuidedSampler.from_models(prior, None, dataclasses.replace(g, compile=False, dynamics_pull=0.0,
                                                                    dynamics_rollout=0.0))
    norm = prior.normalizer.to(prior.device)
    od = prior.obs_dim
    low = torch.as_tensor(np.broadcast_to(np.asarray(action_low, np.float32), (prior.act_dim,)).copy(), device=prior.device)
    high = torch.as_tensor(np.broadcast_to(np.asarray(action_high, np.float32), (prior.act_dim,)).copy(), device=prior.device)

    def to_env(x: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
        obs = norm.unnormalize(x[..., :od]).cpu().numpy().astype(np.float32)
        act = torch.maximum(torch.minimum(x[..., od:].float(), high), low).cpu().numpy().astype(np.float32)
        return obs, act

    pool = None
    if start_states is not None:
        pool = np.asarray(start_states, np.float32)
        if pool.ndim != 2 or pool.shape[0] < 1 or pool.shape[1] != od or not np.isfinite(pool).all():
            raise ValueError(f"start_states must be finite observations of shape (M >= 1, {od}), "
                             f"got shape {pool.shape}; pass the target (or source + target) observations")

    def make_sample(sampler: GuidedSampler) -> SampleFn:
        def sample(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
            gen = torch.Generator(device=prior.device).manual_seed(int(seed))
            if pool is None:
                return to_env(sampler.sample(n, generator=gen).trajectories)
            rows = np.random.default_rng(int(seed)).integers(len(pool), size=n)
            first = norm.normalize(torch.as_tensor(pool[rows], device=prior.device))
            return to_env(sampler.sample(first_obs=first, generator=gen).trajectories)

        return sample

    def energy(obs: np.ndarray, act: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        e1, e2 = [], []
        for i in range(0, len(obs), energy_batch):
            o = torch.as_tensor(obs[i : i + energy_batch], device=prior.device)
            a = torch.as_tensor(act[i : i + energy_batch], device=prior.device)
            e = guided.evaluate_energies(torch.cat([norm.normalize(o), a], -1), 0)
            e1.append(e[first_stage].cpu().numpy()), e2.append(e["return"].cpu().numpy())
        return np.concatenate(e1), np.concatenate(e2)

    return SamplerFns(sample=make_sample(guided), unguided_sample=make_sample(unguided), energy=energy)
