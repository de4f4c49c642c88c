"""The whole pipeline of one run: datasets -> prior -> energies -> planner, or synthetic data -> IQL.

Methods and the stages they run, in order:

    cedge-planner  data, prior (source), energies, planner, evaluate
    cedge-policy   data, prior (source), energies, reward, synthetic, iql, evaluate
    diffuser       data, prior (source + target), energies, planner (return-to-go value guidance), evaluate
    iql            data, iql (on --data: source, target or source+target), evaluate
    td3bc          data, td3bc (on --data), evaluate
    bosa           data, bosa (VAE supports pre-trained, then supported TD3 on source + target), evaluate
    mobody         data, dara (domain classifiers), mobody (target model, rollouts, TD3 + Q-weighted BC), evaluate
    dara           data, dara (domain classifiers), iql (reward-augmented source + target), evaluate

The prior is the expensive part and depends only on the robot, its training data and its config,
so it lives in a shared cache (`runs/priors/` by default) under a key made of those, and every
target of the same robot reuses it: the run record says `"reused": true` for that stage.
Each stage is recorded in the run directory's `run.json` when complete and skipped on rerun; an
interrupted stage resumes from its own checkpoints.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import typing
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from cedge_agent.baselines.bosa import BOSAConfig
from cedge_agent.baselines.dara import DARAConfig
from cedge_agent.baselines.mobody import MOBODYConfig
from cedge_agent.baselines.td3bc import TD3BCConfig
from cedge_agent.config import (
    ENERGY_LATER_DEFAULTS, CEDGEConfig, GuidanceConfig, diffuser_guidance, make_config, prior_config_from_dict,
)
from cedge_agent.iql import IQLConfig
from cedge_agent.precision import preset_dtype
from cedge_agent.rewards import RewardConfig
from cedge_agent.runs import Run, sha256_json
from cedge_agent.synthetic import SyntheticConfig
from cedge_agent.validation import SEED, boolean, check_fields, integer, one_of, optional

METHODS = ("cedge-planner", "cedge-policy", "diffuser", "iql", "td3bc", "dara", "bosa", "mobody")
GUIDANCE_CHOICES = ("all", "none", "domain", "return", "policy")
DATA_CHOICES = ("source", "target", "source+target")
PRIOR_DATA_CHOICES = ("source", "source+target")  # PipelineConfig.prior_data
PLANNER_RANKS = ("return", "critic")  # PipelineConfig.planner_rank
PRESETS = ("paper", "cpu", "quickstart", "smoke")


@dataclass(frozen=True)
class DataConfig:
    """Which datasets a run trains on (built on demand by the data store)."""

    source_transitions: int = 1_000_000
    target_transitions: int = 5_000
    # None: the store's medium data: the task's shipped target-world policy as it is where one ships
    # (tasks where the fine-tuned source policy misses ODRL's medium band), else the source policy
    # fine-tuned 15,000 SAC steps; an integer: the source policy fine-tuned that long, for every task
    target_finetune_steps: int | None = None
    seed: int = 0  # the datasets are the benchmark's: one fixed seed, whatever the run's seed
    # the user's own files (D4RL, ODRL, Minari "minari://ID" or this package's hdf5) instead of the
    # store's; validated against the task, recorded with their content hash
    source_path: str | None = None
    target_path: str | None = None
    target_quality: str = "medium"  # ODRL's target qualities: random, medium (the paper's), expert

    def __post_init__(self) -> None:
        n = integer(1, 100_000_000)
        check_fields(self, {"source_transitions": n, "target_transitions": n,
                            "target_finetune_steps": optional(integer(0, 100_000_000)), "seed": SEED,
                            "target_quality": one_of("random", "medium", "expert")})
        for name in ("source_path", "target_path"):
            v = getattr(self, name)
            if v is not None and (not isinstance(v, str) or not v):
                raise ValueError(f"DataConfig: {name} must be a file path or minari://ID, got {v!r}")


@dataclass(frozen=True)
class EvalConfig:
    """Evaluation in the target world at the end of a run."""

    episodes: int = 10
    n_envs: int = 5
    planner_episodes: int = 10  # planners are slow on a CPU: their own episode count
    # None: the benchmark's 1000-step episodes. A shorter limit gives scores that are NOT
    # comparable with ODRL's table; only the smoke preset uses one, to keep tests fast.
    max_episode_steps: int | None = None

    def __post_init__(self) -> None:
        check_fields(self, {"episodes": integer(1, 100_000), "n_envs": integer(1, 256),
                            "planner_episodes": integer(1, 100_000), "max_episode_steps": optional(integer(1, 1_000_000))})


@dataclass(frozen=True)
class PipelineConfig:
    """Every setting of a run, in one place; `run.json` records it resolved."""

    data: DataConfig = field(default_factory=DataConfig)
    cedge: CEDGEConfig = field(default_factory=CEDGEConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    synthetic: SyntheticConfig = field(default_factory=SyntheticConfig)
    iql: IQLConfig = field(default_factory=IQLConfig)
    td3bc: TD3BCConfig = field(default_factory=lambda: TD3BCConfig(max_steps=500_000))
    dara: DARAConfig = field(default_factory=DARAConfig)
    bosa: BOSAConfig = field(default_factory=BOSAConfig)
    mobody: MOBODYConfig = field(default_factory=MOBODYConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    # IQL's locomotion reward scaling: rewards x 1000 / (max - min episode return of the real data).
    iql_reward_normalization: bool = True
    # The planner executes this many actions of each chosen segment before planning again
    # (1 = every step, the paper's MPC).
    planner_replan_every: int = 1
    # What CEDGE's prior trains on: "source" (the paper's: one prior per robot, every target steered
    # at sampling time) or "source+target" (one prior per target, as the Diffuser baseline's, which
    # always trains on both: on HalfCheetah-friction-0.1 Diffuser planned at 24.1 on such a prior where
    # every planner on the source prior stayed near 9.4; docs/RESULTS.md, stop 39).
    prior_data: str = "source"
    # How a planner chooses among its candidates: "return" (the paper's: the lowest return energy)
    # or "critic" (the highest min(Q1, Q2)(s, a_0) of IQL trained on the target data with the `iql`
    # section, in the run's critic/: on Hopper-gravity-0.5 the return-ranked planners fall within
    # about 200 steps, where ranked by that critic the planner scored 29.4 (21.2 at evaluation seed 1)
    # against 12.2; the cpu preset ranks Hopper's planners so, CPU_PLANNER_RANK; docs/RESULTS.md, stops 43-44).
    planner_rank: str = "return"

    def __post_init__(self) -> None:
        check_fields(self, {"iql_reward_normalization": boolean, "planner_replan_every": integer(1, 1024),
                            "prior_data": one_of(*PRIOR_DATA_CHOICES), "planner_rank": one_of(*PLANNER_RANKS)})
        if self.planner_replan_every > self.cedge.prior.horizon:
            raise ValueError(f"PipelineConfig: planner_replan_every {self.planner_replan_every} exceeds the plan's "
                             f"horizon cedge.prior.horizon={self.cedge.prior.horizon}; a plan holds that many actions")

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["cedge"] = self.cedge.to_dict()  # its later fields at their defaults left out: records keep their hashes
        if d["prior_data"] == "source":  # likewise
            del d["prior_data"]
        if d["planner_rank"] == "return":  # likewise
            del d["planner_rank"]
        return d


# ------------------------------------------------------------------------------------------------
# presets and overrides


#: the cpu preset's synthetic filter per robot where its dev tasks chose another than the paper's
#: (keep_domain 0.1, keep_return 0.5): on Hopper-gravity-0.5 CEDGE-Policy scored 13.8 with the
#: paper's ratios (as IQL on the target data alone), 37.8 keeping every generated transition
#: (docs/RESULTS.md, stop 33); HalfCheetah's two dev tasks disagreed, so it keeps the paper's.
CPU_KEEP_RATIOS = {"Hopper": {"keep_domain": 1.0, "keep_return": 1.0}}
#: the cpu preset's synthetic rows per IQL batch per robot where its dev tasks chose another than the
#: paper's equal batches: HalfCheetah's two dev tasks both scored best at 16 (friction-0.1: 17.7 at
#: 256, 30.6 at 64, 33.7 at 16; gravity-0.5: 41.3, 40.5, 42.2; docs/RESULTS.md, stops 37-38), and
#: Hopper-gravity-0.5 scored 69.5 at 16 against 11.9 at 256 (stop 39). Walker2d and Ant were not
#: measured and keep the paper's.
CPU_SYNTHETIC_BATCH = {"HalfCheetah": 16, "Hopper": 16}
#: the cpu preset's prior for CEDGE-Planner (guided, and its unguided ablation) per robot where its
#: dev tasks chose another than the paper's source prior: on HalfCheetah's two dev tasks the planner
#: over a source + target prior scored 26.1 and 49.6 against 9.3 and 48.8 over the source prior, above
#: Diffuser (24.1, 47.7) and the unguided planner over the same prior (9.4, 48.9); docs/RESULTS.md,
#: stops 39-40. CEDGE-Policy keeps the source prior (42.7 / 32.7 over source + target against 42.2 /
#: 33.7). Hopper keeps the source prior: on Hopper-gravity-0.5 the planner over source + target scored
#: 10.6 against 12.2 (stop 42). Walker2d and Ant were not measured and keep the paper's.
CPU_PLANNER_PRIOR_DATA = {"HalfCheetah": "source+target"}
#: robots whose cpu-preset CEDGE-Planner guides by the paper's three energies alone, without the target
#: dynamics model and its pull (which CEDGE-Policy's generator keeps): on Hopper-gravity-0.5, from the
#: target data's states, the pull makes the planner's chosen first actions less like the behaviour
#: policy's (negative log-likelihood 2.26 -> 3.42, benchmarks/guidance_sweep.py --candidates 64), and
#: without it the planner scored 12.2 against 11.0 (episodes 174-194 steps against 164-182), with half
#: the energies' training time; both stay below the unguided planner's 24.0 (docs/RESULTS.md, stop 41).
CPU_PLANNER_WITHOUT_DYNAMICS = frozenset({"Hopper"})
#: the cpu preset's candidate ranking for CEDGE-Planner (guided, and its unguided ablation) per robot
#: where its dev task chose another than the paper's lowest return energy: on Hopper-gravity-0.5 every
#: return-ranked episode ended at 163-194 steps, where the source gait tips the hopper back, and ranking
#: by the min Q of IQL trained on the target data (planner_rank=critic) scored 29.4 against 12.2 over
#: full 1,000-step episodes (one of five ran 817 steps); over ten (evaluation seeds 0 and 1) 25.3, above
#: the unguided planner under either ranking (22.6 critic-ranked, 21.7 one candidate; inside one standard
#: error) and Diffuser (11.2; docs/RESULTS.md, stops 43-45).
#: HalfCheetah's dev tasks met their targets with the paper's ranking; Walker2d and Ant were not
#: measured and keep it.
CPU_PLANNER_RANK = {"Hopper": "critic"}


def preset_config(preset: str, task: str, seed: int = 0, device: str = "cpu") -> PipelineConfig:
    """The resolved config of a preset for a task's robot, for runs on ``device`` (bfloat16 where it
    is native there, float32 where it is emulated: :mod:`cedge_agent.precision`).

    paper: the paper's hyperparameters (meant for a GPU).
    cpu: about an hour per target on 2 CPU cores.
    quickstart: the README's main job; two methods on one target in <= 15 minutes on 2 cores.
    smoke: seconds per stage; for tests and wiring checks.
    """
    if preset not in PRESETS:
        raise ValueError(f"preset {preset!r} unknown; expected one of {', '.join(PRESETS)}")
    cedge_preset = {"paper": "paper", "cpu": "cpu", "quickstart": "cpu", "smoke": "smoke"}[preset]
    cedge = make_config(cedge_preset, robot=task, seed=seed, device=device)
    if preset == "paper":
        return PipelineConfig(
            cedge=cedge,
            reward=RewardConfig(seed=seed),
            synthetic=SyntheticConfig(seed=seed),
            iql=dataclasses.replace(IQLConfig(), seed=seed, compile=True),
            td3bc=TD3BCConfig(max_steps=500_000, seed=seed, compile=True),
            dara=DARAConfig(seed=seed),
            bosa=BOSAConfig(seed=seed),
            mobody=MOBODYConfig(seed=seed),
        )
    if preset == "cpu":
        return PipelineConfig(
            data=DataConfig(source_transitions=200_000),
            cedge=cedge,
            reward=RewardConfig(steps=5_000, log_every=500, checkpoint_every=2_500, seed=seed),
            # segments start at source + target states: unconditioned segments gather on the prior's
            # mode, and policies trained on them flipped (docs/RESULTS.md, stop 32)
            synthetic=SyntheticConfig(budget_transitions=200_000, first_stage="dynamics", start_states="source+target",
                                      synthetic_batch=CPU_SYNTHETIC_BATCH.get(cedge.robot, 0),
                                      **CPU_KEEP_RATIOS.get(cedge.robot, {}), seed=seed),
            iql=dataclasses.replace(IQLConfig(), max_steps=30_000, seed=seed, **_iql_intervals(30_000, 6)),
            td3bc=TD3BCConfig(max_steps=30_000, seed=seed, **_iql_intervals(30_000, 6)),
            dara=DARAConfig(steps=5_000, ckpt_every=1_000, seed=seed),
            # a tenth of ODRL's budget, its share of VAE pre-training kept (1/5)
            bosa=BOSAConfig(max_steps=50_000, vae_steps=10_000, matmul_dtype=preset_dtype(device), seed=seed,
                            **_iql_intervals(50_000, 5)),
            mobody=MOBODYConfig(max_steps=50_000, model_steps=10_000, rollout_starts=500, rollout_buffer=50_000,
                                seed=seed, **_iql_intervals(50_000, 5)),
            eval=EvalConfig(episodes=10, n_envs=5, planner_episodes=5),
        )
    if preset == "quickstart":
        # Sized to <= 15 minutes on 2 cores. Where bfloat16 is native (AMX): 1,500 prior and energy
        # steps, replanning every 2 steps. On an AVX2-only CPU, float32 steps cost ~2x (prior 0.36 s
        # per step at 1,024 segments on 2 threads; a planner decision 0.7 s beside the policy's
        # process): 1,000 steps each and replanning every 3 steps (measured there: 1,500 / every 2
        # took 18.5 minutes with the installs).
        native = preset_dtype(device) == "bfloat16"
        steps = 1_500 if native else 1_000
        cedge = dataclasses.replace(
            cedge,
            prior=dataclasses.replace(cedge.prior, steps=steps, log_every=50, ckpt_every=500),
            energy=dataclasses.replace(cedge.energy, steps=steps, log_every=50, ckpt_every=500),
            # float32: at 16 candidates the sampler is bound by per-op overhead, where bf16 casts cost more
            # eager: at this budget a compilation (~1 min) costs more than it saves
            guidance=dataclasses.replace(cedge.guidance, n_candidates=16, dtype="float32", compile=False),
        )
        # the paper's guidance: with 1,500 steps the dynamics model is too weak to pull (measured on a
        # fresh clone: planner 13.7 and policy 26.9 with it, 34.3 and 42.3 without, in 14.7 min vs 11.5)
        return _without_dynamics(PipelineConfig(
            data=DataConfig(source_transitions=100_000, target_transitions=5_000, target_finetune_steps=0),
            cedge=cedge,
            reward=RewardConfig(steps=2_000, log_every=500, checkpoint_every=1_000, seed=seed),
            synthetic=SyntheticConfig(budget_transitions=30_000, batch_segments=1024, unguided_segments=512,
                                      quality_transitions=500, seed=seed),
            iql=dataclasses.replace(IQLConfig(), max_steps=5_000, seed=seed, **_iql_intervals(5_000)),
            td3bc=TD3BCConfig(max_steps=5_000, seed=seed, **_iql_intervals(5_000)),
            dara=DARAConfig(steps=1_000, ckpt_every=500, seed=seed),
            bosa=BOSAConfig(max_steps=6_000, vae_steps=1_000, seed=seed, **_iql_intervals(6_000)),
            mobody=MOBODYConfig(max_steps=6_000, model_steps=1_000, rollout_starts=256, rollout_buffer=20_000,
                                seed=seed, **_iql_intervals(6_000)),
            eval=EvalConfig(episodes=2, n_envs=2, planner_episodes=1),
            planner_replan_every=2 if native else 3,
        ))
    # smoke
    return PipelineConfig(
        data=DataConfig(source_transitions=3_000, target_transitions=1_000, target_finetune_steps=0),
        cedge=cedge,
        reward=RewardConfig(steps=50, log_every=25, checkpoint_every=25, hidden_dim=32, seed=seed),
        synthetic=SyntheticConfig(budget_transitions=600, batch_segments=64, unguided_segments=32,
                                  quality_transitions=50, seed=seed),
        iql=dataclasses.replace(IQLConfig(), max_steps=60, hidden_dim=32, seed=seed, **_iql_intervals(60)),
        td3bc=TD3BCConfig(max_steps=60, hidden_dim=32, seed=seed, **_iql_intervals(60)),
        dara=DARAConfig(steps=50, hidden=32, log_every=10, ckpt_every=25, seed=seed),
        bosa=BOSAConfig(hidden_dim=32, vae_hidden=32, ensemble=2, batch_size=32, max_steps=60, vae_steps=20,
                        seed=seed, **_iql_intervals(60)),
        mobody=MOBODYConfig(hidden_dim=32, latent_dim=16, batch_size=32, max_steps=60, model_steps=20, rollout_every=10,
                            rollout_starts=16, rollout_buffer=500, seed=seed, **_iql_intervals(60)),
        eval=EvalConfig(episodes=1, n_envs=1, planner_episodes=1, max_episode_steps=25),
    )


def _iql_intervals(max_steps: int, evaluations: int = 0) -> dict:
    """Log and checkpoint intervals that fit a step budget, and ``evaluations`` evaluations of 3
    episodes during training (a learning curve; the pipeline's own evaluation comes at the end)."""
    return {"log_every": max(1, max_steps // 20), "checkpoint_every": max(1, max_steps // 4),
            "eval_every": max_steps // evaluations if evaluations else 0, "eval_episodes": 3}


def _coerce(value: str, annotation: Any, current: Any) -> Any:
    """Parse a command-line value for a config field of the given type."""
    if isinstance(current, bool):
        if value.lower() in ("1", "true", "yes"):
            return True
        if value.lower() in ("0", "false", "no"):
            return False
        raise ValueError(f"expected true/false, got {value!r}")
    if value.lower() in ("none", "null") and (current is None or type(None) in typing.get_args(annotation)):
        return None
    if isinstance(current, tuple):
        parsed = json.loads(value) if value.startswith("[") else [v for v in value.split(",") if v]
        kind = type(current[0]) if current else float
        return tuple(kind(v) for v in parsed)
    if isinstance(current, int):
        return int(float(value)) if float(value).is_integer() else int(value)
    if isinstance(current, float):
        return float(value)
    if current is None:
        try:
            return json.loads(value)
        except json.JSONDecodeError:
            return value
    return type(current)(value)


def load_config_file(path: str) -> dict:
    """A config file's content: JSON (e.g. the output of ``--print-config``) or TOML, as a nested
    dict of sections and fields."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"--config {path}: no such file")
    if path.endswith(".toml"):
        try:
            import tomllib
        except ImportError:  # Python 3.10
            import tomli as tomllib

        try:
            with open(path, "rb") as f:
                return tomllib.load(f)
        except tomllib.TOMLDecodeError as exc:
            raise ValueError(f"--config {path}: not valid TOML ({exc})") from None
    from cedge_agent.checkpoints import load_json

    data = load_json(path)
    if not isinstance(data, dict):
        raise ValueError(f"--config {path}: the file must hold an object of config sections")
    return data


def apply_config_dict(config: Any, values: dict, where: str, prefix: str = "") -> Any:
    """Overlay a nested dict of values on a config (any subset of its fields); an unknown field is
    refused with its dotted path, a bad value by the field's own check."""
    names = {f.name: f for f in dataclasses.fields(config)}
    changes = {}
    for key, value in values.items():
        path = f"{prefix}{key}"
        if key not in names:
            raise ValueError(f"{where}: unknown field {path!r}; {type(config).__name__} has {', '.join(names)}")
        current = getattr(config, key)
        if dataclasses.is_dataclass(current):
            if not isinstance(value, dict):
                raise ValueError(f"{where}: {path!r} is a section; give it a table/object of fields")
            changes[key] = apply_config_dict(current, value, where, f"{path}.")
        elif isinstance(current, tuple) and isinstance(value, list):
            changes[key] = tuple(value)
        elif isinstance(current, float) and isinstance(value, int) and not isinstance(value, bool):
            changes[key] = float(value)
        else:
            changes[key] = value
    try:
        return dataclasses.replace(config, **changes)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"{where}: {exc}") from None


def apply_overrides(config: Any, overrides: list[str]) -> Any:
    """Apply `section.field=value` strings (nested with dots), e.g. `cedge.prior.steps=2000`."""
    for item in overrides:
        if "=" not in item:
            raise ValueError(f"override {item!r} is not of the form section.field=value (e.g. cedge.prior.steps=2000)")
        path, value = item.split("=", 1)
        config = _replace_path(config, path.strip().split("."), value.strip(), path)
    return config


def _replace_path(obj: Any, parts: list[str], value: str, full: str) -> Any:
    names = {f.name: f for f in dataclasses.fields(obj)}
    head = parts[0]
    if head not in names:
        raise ValueError(f"override {full!r}: {type(obj).__name__} has no field {head!r}; fields: {', '.join(names)}")
    current = getattr(obj, head)
    if len(parts) == 1:
        if dataclasses.is_dataclass(current):
            raise ValueError(f"override {full!r} names a section; name one of its fields ({full}.<field>=...)")
        try:
            # the real type, not the annotation's string (configs use postponed annotations), so
            # "none" is accepted for an optional field that holds a value now
            new = _coerce(value, typing.get_type_hints(type(obj)).get(head, names[head].type), current)
        except (ValueError, TypeError) as exc:
            raise ValueError(f"override {full!r}: cannot use {value!r} for {head} (now {current!r}): {exc}") from None
        return _replace_checked(obj, head, new, full)
    if not dataclasses.is_dataclass(current):
        raise ValueError(f"override {full!r}: {head} is a value, not a section")
    return _replace_checked(obj, head, _replace_path(current, parts[1:], value, full), full)


def _replace_checked(obj: Any, name: str, value: Any, full: str) -> Any:
    """dataclasses.replace, its validation error prefixed with the override that caused it."""
    try:
        return dataclasses.replace(obj, **{name: value})
    except ValueError as exc:
        if str(exc).startswith("override "):
            raise
        raise ValueError(f"override {full!r}: {exc}") from None


# ------------------------------------------------------------------------------------------------
# the run


@dataclass(frozen=True)
class RunSpec:
    """What the user asked for on the command line."""

    task: str
    method: str
    data: str = "source+target"
    guidance: str = "all"
    preset: str = "cpu"
    seed: int = 0

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"method {self.method!r} unknown; expected one of {', '.join(METHODS)}")
        if self.guidance not in GUIDANCE_CHOICES:
            raise ValueError(f"guidance {self.guidance!r} unknown; expected one of {', '.join(GUIDANCE_CHOICES)}")
        if self.data not in DATA_CHOICES:
            raise ValueError(f"data {self.data!r} unknown; expected one of {', '.join(DATA_CHOICES)}")
        if self.preset not in PRESETS:
            raise ValueError(f"preset {self.preset!r} unknown; expected one of {', '.join(PRESETS)}")
        if self.data != "source+target" and self.method not in ("iql", "td3bc"):
            raise ValueError(f"--data {self.data}: only iql and td3bc take a choice of data; {self.method} trains on "
                             "what the method defines")

    @property
    def label(self) -> str:
        """The method's name in reports: the paper's method names and ablations."""
        if self.method in ("iql", "td3bc"):
            return f"{self.method}[{self.data}]"
        if self.method == "diffuser":
            return "diffuser"
        return self.method if self.guidance == "all" else f"{self.method}[{self.guidance}]"

    def default_run_dir(self, root: str = "runs", label: str | None = None) -> str:
        name = (label or self.label).replace("[", "-").replace("]", "").replace("+", "_")
        return os.path.join(root, self.task, f"{name}-{self.preset}-seed{self.seed}")


def uses_dynamics_model(spec: RunSpec, config: PipelineConfig) -> bool:
    """Whether the run's planner or synthetic data use the target dynamics model (pull, rollout or E4 filter)."""
    g = config.cedge.guidance
    pull = spec.method in ("cedge-planner", "cedge-policy", "diffuser") and (g.dynamics_pull > 0 or g.dynamics_rollout > 0)
    return pull or (spec.method == "cedge-policy" and config.synthetic.first_stage == "dynamics")


#: run-label marks of synthetic segments that start at real states (none for the paper's noise)
START_STATE_MARKS = {"noise": "", "target": "+target-starts", "source+target": "+data-starts"}
#: run-label marks of CEDGE-Policy's downstream datasets (none for the paper's synthetic + target)
DOWNSTREAM_MARKS = {"synthetic+target": "", "synthetic+source+target": "+source"}


def run_label(spec: RunSpec, config: PipelineConfig) -> str:
    """The spec's label, marked "+dyn" where the run uses the target dynamics model,
    "+target-starts" / "+data-starts" where its synthetic segments start at real states and "+source"
    where its IQL also trains on the source data, so reports never pool runs made with and without
    these additions to the paper's method; "+synN" where IQL's batches hold N synthetic rows rather than
    iql.batch_size; "+st-prior" where CEDGE's prior trains on source + target data."""
    policy = spec.method == "cedge-policy"
    starts = START_STATE_MARKS[config.synthetic.start_states] if policy else ""
    downstream = DOWNSTREAM_MARKS[config.synthetic.downstream] if policy else ""
    share = config.synthetic.synthetic_batch
    if policy and share not in (0, config.iql.batch_size):
        downstream += f"+syn{share}"
    prior = "+st-prior" if spec.method != "diffuser" and prior_trains_on_target(spec, config) else ""  # Diffuser's always does
    critic = "+critic" if spec.method in ("cedge-planner", "diffuser") and config.planner_rank == "critic" else ""
    return spec.label + ("+dyn" if uses_dynamics_model(spec, config) else "") + prior + critic + starts + downstream


def prior_trains_on_target(spec: RunSpec, config: PipelineConfig) -> bool:
    """Whether the run's prior trains on source + target data (Diffuser's always; CEDGE's by prior_data)."""
    return spec.method == "diffuser" or config.prior_data == "source+target"


def _without_dynamics(config: PipelineConfig) -> PipelineConfig:
    cedge = config.cedge
    cedge = dataclasses.replace(cedge, energy=dataclasses.replace(cedge.energy, dynamics=False),
                                guidance=dataclasses.replace(cedge.guidance, dynamics_pull=0.0, dynamics_rollout=0.0))
    return dataclasses.replace(config, cedge=cedge, synthetic=dataclasses.replace(config.synthetic, first_stage="domain"))


def resolve_config(spec: RunSpec, overrides: list[str] | None = None, config_file: str | None = None,
                   device: str = "cpu") -> PipelineConfig:
    """Preset (for ``device``; at the cpu preset CEDGE-Planner's prior and ranking per robot), then
    the method's guidance choice, then a config file's values, then the user's overrides."""
    config = preset_config(spec.preset, spec.task, spec.seed, device)
    if spec.preset == "cpu" and spec.method == "cedge-planner":
        config = dataclasses.replace(config, prior_data=CPU_PLANNER_PRIOR_DATA.get(config.cedge.robot, "source"),
                                     planner_rank=CPU_PLANNER_RANK.get(config.cedge.robot, "return"))
    g = config.cedge.guidance
    if spec.method == "diffuser":
        g = diffuser_guidance(config.cedge.robot, g)
        config = _without_dynamics(config)  # it guides by its value alone
    else:
        ablation = GuidanceConfig.ablation(spec.guidance)
        g = dataclasses.replace(g, use_domain=ablation.use_domain, use_return=ablation.use_return,
                                use_policy=ablation.use_policy)
    config = dataclasses.replace(config, cedge=dataclasses.replace(config.cedge, guidance=g))
    unguided = spec.guidance == "none" and spec.method != "diffuser"
    cpu_planner_alone = (spec.preset == "cpu" and spec.method == "cedge-planner"
                         and config.cedge.robot in CPU_PLANNER_WITHOUT_DYNAMICS)
    if unguided or cpu_planner_alone:  # no dynamics model, pull or E4 filter
        config = _without_dynamics(config)
    if config_file:
        config = apply_config_dict(config, load_config_file(config_file), f"--config {config_file}")
    config = apply_overrides(config, overrides or [])
    check_task_config(config, spec.task)
    return config


def check_task_config(config: PipelineConfig, task: str) -> None:
    """Fields that must agree with the task (the robot the CEDGE config was built for) and with each
    other (the dynamics pull and the E4 filter need the dynamics model), checked before any training."""
    from cedge_agent.config import robot_of

    needs = [f for f, on in (("cedge.guidance.dynamics_pull", config.cedge.guidance.dynamics_pull > 0),
                             ("cedge.guidance.dynamics_rollout", config.cedge.guidance.dynamics_rollout > 0),
                             ("synthetic.first_stage=dynamics", config.synthetic.first_stage == "dynamics")) if on]
    if needs and not config.cedge.energy.dynamics:
        raise ValueError(f"{' and '.join(needs)} need the target dynamics model, but cedge.energy.dynamics is false; "
                         "set cedge.energy.dynamics=true, or turn them off: cedge.guidance.dynamics_pull=0 "
                         "cedge.guidance.dynamics_rollout=0 synthetic.first_stage=domain")
    robot = robot_of(task)
    if config.cedge.robot != robot:
        raise ValueError(f"cedge.robot={config.cedge.robot!r} contradicts the task {task} (a {robot}); "
                         "leave cedge.robot to the preset")


def check_device(device: str) -> str:
    """`cpu`, `cuda` or `cuda:N`, checked against what this machine has."""
    if device == "cpu":
        return device
    if device.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ValueError(f"--device {device}: CUDA is not available on this machine (torch {torch.__version__}); use --device cpu")
        idx = int(device.split(":")[1]) if ":" in device else 0
        if idx >= torch.cuda.device_count():
            raise ValueError(f"--device {device}: only {torch.cuda.device_count()} CUDA device(s) here")
        return device
    raise ValueError(f"--device {device!r} unknown; use cpu or cuda[:N]")


def seed_everything(seed: int) -> None:
    np.random.seed(seed)
    torch.manual_seed(seed)


def _load_datasets(spec: RunSpec, config: PipelineConfig) -> tuple[Any, Any]:
    from odrl_envs import datasets

    from odrl_envs.datasets.hdf5io import content_sha256

    dc = config.data
    source = datasets.load(spec.task, kind="source", n_transitions=dc.source_transitions, seed=dc.seed,
                           path=dc.source_path)
    target = datasets.load(spec.task, kind="target", n_transitions=dc.target_transitions, seed=dc.seed,
                           finetune_steps=dc.target_finetune_steps, path=dc.target_path, quality=dc.target_quality)
    for ds, path in ((source, dc.source_path), (target, dc.target_path)):
        if not ds.metadata.get("content_sha256"):  # a D4RL/ODRL file: hash its arrays as read
            ds.metadata["content_sha256"] = content_sha256(dict(ds))
        if path is not None:
            ds.metadata["path"] = path
    return source, target


def _merge(a, b) -> dict[str, np.ndarray]:
    return {k: np.concatenate([np.asarray(a[k]), np.asarray(b[k])]) for k in ("observations", "actions", "rewards",
                                                                           "next_observations", "terminals", "timeouts")}


def prior_key(config: PipelineConfig, robot: str, data_hashes: list[str]) -> str:
    """What a prior is a function of: its config, the robot, the content of its training data, the seed."""
    return sha256_json(
        {"prior": dataclasses.asdict(config.cedge.prior), "robot": robot, "data": data_hashes, "seed": config.cedge.seed}
    )[:16]


class Pipeline:
    """Runs the stages of one method on one task into one run directory."""

    def __init__(self, spec: RunSpec, config: PipelineConfig, run_dir: str, prior_cache: str, device: str = "cpu",
                 progress: bool = True):
        from odrl_envs.tasks import resolve_task_id

        self.spec = dataclasses.replace(spec, task=resolve_task_id(spec.task))
        if self.spec.task.endswith("-source"):
            raise ValueError(f"--task {spec.task}: a run needs a target world (e.g. HalfCheetah-gravity-0.5), not a source world")
        check_task_config(config, self.spec.task)
        self.config = config
        self.device = check_device(device)
        from odrl_envs.atomic import check_writable_dir

        self.prior_cache = check_writable_dir(prior_cache, "the prior cache",
                                              "pass --prior-cache a writable directory (it holds locks and checkpoints)")
        self.progress = progress
        self.robot = self.spec.task.split("-")[0]
        spec_record = {**dataclasses.asdict(self.spec)}
        self.label = run_label(self.spec, config)
        self.run = Run(run_dir, spec_record, self.label, config.to_dict(),
                       identity=lambda cfg: run_identity(self.spec.method, cfg, full_defaults()))
        self._source = self._target = None
        self._prior = self._energies = None

    # -- helpers shared by stages
    def datasets(self):
        if self._source is None:
            self._source, self._target = _load_datasets(self.spec, self.config)
        return self._source, self._target

    def path(self, *parts: str) -> str:
        return os.path.join(self.run.dir, *parts)

    def prior(self):
        from cedge_agent.diffusion import TrajectoryPrior

        if self._prior is None:
            self._prior = TrajectoryPrior.load(self.cached_artifact("prior"), self.device)
        return self._prior

    def cached_artifact(self, stage: str) -> str:
        """Where a shared artifact of an earlier stage (the prior, the energies) is now: under this
        run's --prior-cache by its cache-relative path when it is there (a cache moved, or mounted at
        another path on another node), else where the stage recorded it."""
        from cedge_agent.energies import ENERGY_JSON

        outputs = self.run.outputs(stage)
        moved = os.path.join(self.prior_cache, outputs["cache_path"]) if outputs.get("cache_path") else None
        done_file = "prior.json" if stage == "prior" else ENERGY_JSON  # written last: the artifact is complete
        return moved if moved and os.path.isfile(os.path.join(moved, done_file)) else outputs["dir"]

    def energies(self):
        from cedge_agent.energies import EnergySet

        if self._energies is None:
            self._energies = EnergySet.load(self.cached_artifact("energies"), self.prior(), self.device)
        return self._energies

    # -- stages
    def stage_data(self) -> tuple[dict, bool]:
        source, target = self.datasets()
        out = {}
        for name, ds in (("source", source), ("target", target)):
            md = ds.metadata
            out[name] = {
                "n_transitions": int(ds["observations"].shape[0]),
                "file": md.get("path"),
                "content_sha256": md.get("content_sha256"),
                "return_mean": md.get("return_mean"),
                "normalized_score": md.get("normalized_score"),
            }
        return out, False

    def stage_prior(self) -> tuple[dict, bool]:
        source, target = self.datasets()
        with_target = prior_trains_on_target(self.spec, self.config)
        data = _merge(source, target) if with_target else source
        hashes = [source.metadata["content_sha256"]] + ([target.metadata["content_sha256"]] if with_target else [])
        key = prior_key(self.config, self.robot, hashes)
        cache_dir = os.path.join(self.prior_cache, f"{self.robot}-{'source_target' if with_target else 'source'}-{key}")
        artifact = os.path.join(cache_dir, "prior")
        os.makedirs(cache_dir, exist_ok=True)
        with _exclusive(os.path.join(cache_dir, ".lock")):  # one trainer per cached prior
            return self._prior_locked(data, cache_dir, artifact, key, hashes)

    def _prior_locked(self, data, cache_dir: str, artifact: str, key: str, hashes: list[str]) -> tuple[dict, bool]:
        from cedge_agent.diffusion import TrajectoryPrior, train_prior

        reused = os.path.exists(os.path.join(artifact, "prior.json"))  # written last, atomically
        if reused:
            prior = TrajectoryPrior.load(artifact, self.device)
            print(f"[prior] reusing {cache_dir} (same robot, data and config)")
        else:
            ckpt = os.path.join(cache_dir, "prior_ckpt.pt")
            if os.path.exists(ckpt):
                from cedge_agent.checkpoints import load_training_state

                step = int(load_training_state(ckpt)["step"])
                print(f"[prior] resuming from its checkpoint at step {step}/{self.config.cedge.prior.steps}")
            prior = train_prior(data, self.config.cedge, cache_dir, device=self.device, progress=self.progress)
        self._prior = prior
        return {"dir": artifact, "cache_path": os.path.relpath(artifact, self.prior_cache), "cache_key": key,
                "content_hash": prior.content_hash(), "data": hashes}, reused

    def stage_energies(self) -> tuple[dict, bool]:
        """Energies depend on the target, the prior and their own config, not on how they guide:
        every method and ablation on this target with this prior shares one cached set."""
        from cedge_agent.energies import ENERGY_JSON, EnergySet, train_energies

        source, target = self.datasets()
        prior = self.prior()
        # guidance settings do not change training: leave them out of what the energies record
        train_config = dataclasses.replace(self.config.cedge, guidance=GuidanceConfig())
        energy_key = dataclasses.asdict(train_config.energy)
        for name, default in ENERGY_LATER_DEFAULTS.items():  # at "as before": cached sets keep their keys
            if name != "return_base_channels" and energy_key[name] == default:  # that one was in the key from the start
                energy_key.pop(name)
        key = sha256_json({"energy": energy_key, "prior": prior.content_hash(),
                           "data": [source.metadata["content_sha256"], target.metadata["content_sha256"]],
                           "seed": train_config.seed, "task": self.spec.task})[:16]
        cache_dir = os.path.join(self.prior_cache, "energies", f"{self.spec.task}-{key}")
        artifact = os.path.join(cache_dir, "energies")
        os.makedirs(cache_dir, exist_ok=True)
        with _exclusive(os.path.join(cache_dir, ".lock")):
            reused = os.path.exists(os.path.join(artifact, ENERGY_JSON))  # written last, atomically
            if reused:
                es = EnergySet.load(artifact, prior, self.device)
                print(f"[energies] reusing {cache_dir} (same target, prior, data and config)")
            else:
                es = train_energies(source, target, prior, train_config, cache_dir, device=self.device,
                                    progress=self.progress, task=self.spec.task)
        self._energies = es
        return {"dir": artifact, "cache_path": os.path.relpath(artifact, self.prior_cache), "cache_key": key,
                "content_hash": es.content_hash()}, reused

    def stage_planner(self) -> tuple[dict, bool]:
        from cedge_agent.planner import CEDGEPlanner
        from odrl_envs import make

        env = make(self.spec.task)
        critic = self._target_critic() if self.config.planner_rank == "critic" else None
        planner = CEDGEPlanner(self.prior(), self.energies(), self.config.cedge.guidance, env.action_space,
                               seed=self.spec.seed, replan_every=self.config.planner_replan_every, critic=critic)
        env.close()
        planner.save(self.path("planner"))
        return {"agent": self.path("planner"), "kind": "planner"}, False

    def _target_critic(self):
        """IQL trained on the target data alone (as `--method iql --data target` trains it, in this
        run's critic/; resumable), whose critic ranks a planner's candidates."""
        from cedge_agent.iql import IQL, train_iql

        _, target = self.datasets()
        low, high = self._action_bounds()
        train_iql([target], self.path("critic"), self._iql_config(), action_low=low, action_high=high, task=self.spec.task,
                  device=self.device, progress=self.progress, dataset_names=["target"], export=False)
        return IQL.load(self.path("critic", "iql_final.pt"), self.device)

    def _iql_config(self):
        """The `iql` section, its rewards scaled by the real data's episode returns where asked for."""
        from cedge_agent.offline_rl import episode_return_scale

        if not self.config.iql_reward_normalization:
            return self.config.iql
        source, target = self.datasets()
        # from whole episodes of real data, never from synthetic segments
        return dataclasses.replace(self.config.iql, reward_scale=episode_return_scale(_merge(source, target)))

    def stage_reward(self) -> tuple[dict, bool]:
        from cedge_agent.rewards import train_reward_model

        source, target = self.datasets()
        model = train_reward_model([source, target], self.config.reward, self.path("reward"), device=self.device,
                                   progress=self.progress)
        return {"dir": self.path("reward"), "holdout_r2": float(model.metrics.get("holdout_r2", float("nan")))}, False

    def stage_synthetic(self) -> tuple[dict, bool]:
        from cedge_agent.rewards import RewardModel
        from cedge_agent.synthetic import generate_synthetic, sampler_fns

        source, target = self.datasets()
        reward_model = RewardModel.load(os.path.join(self.path("reward"), "reward_model.pt"), device=self.device)
        where = self.config.synthetic.start_states
        starts = (None if where == "noise" else np.asarray(target["observations"]) if where == "target"
                  else np.concatenate([np.asarray(source["observations"]), np.asarray(target["observations"])]))
        fns = sampler_fns(self.prior(), self.energies(), self.config.cedge.guidance,
                          first_stage=self.config.synthetic.first_stage, start_states=starts)
        out_path = self.path("synthetic", "synthetic.hdf5")
        os.makedirs(os.path.dirname(out_path), exist_ok=True)
        _, metadata = generate_synthetic(
            self.spec.task, fns.sample, fns.energy, reward_model.predict, self.config.synthetic, out_path=out_path,
            unguided_sample_fn=fns.unguided_sample, source_data=source,
            provenance={"prior_hash": self.prior().content_hash(), "energies_hash": self.energies().content_hash()},
            progress=self.progress,
        )
        self.run.record["synthetic_quality"] = metadata.get("quality")
        return {"path": out_path, "n_transitions": int(metadata.get("n_transitions", 0)),
                "quality": metadata.get("quality")}, False

    def stage_iql(self) -> tuple[dict, bool]:
        from cedge_agent.iql import train_iql
        from odrl_envs import datasets

        source, target = self.datasets()
        if self.spec.method == "cedge-policy":
            synthetic = datasets.read_dataset(self.run.outputs("synthetic")["path"], task=self.spec.task)
            names = self.config.synthetic.downstream.split("+")  # DOWNSTREAM's values name the datasets
            train_sets = [{"synthetic": synthetic, "source": source, "target": target}[n] for n in names]
            rows = self.config.synthetic.synthetic_batch or self.config.iql.batch_size
            batch_sizes = [rows if n == "synthetic" else self.config.iql.batch_size for n in names]
        elif self.spec.method == "dara":
            from cedge_agent.baselines.dara import augment_rewards, load_classifiers

            clf, dara_config = load_classifiers(self.path("dara"), self.device)
            train_sets, names = [augment_rewards(source, clf, dara_config), target], ["source (DARA)", "target"]
        else:
            train_sets, names = self._chosen_data()
        if self.spec.method != "cedge-policy":
            batch_sizes = [self.config.iql.batch_size] * len(train_sets)
        low, high = self._action_bounds()
        eval_env = self.spec.task if self.config.iql.eval_every > 0 else None  # periodic evaluation, if asked for
        train_iql(train_sets, self.path("iql"), self._iql_config(), batch_sizes=batch_sizes, action_low=low, action_high=high,
                  eval_env=eval_env, task=self.spec.task, device=self.device, progress=self.progress, dataset_names=names)
        return {"agent": self.path("iql", "policy.zip"), "kind": "sb3"}, False

    def _chosen_data(self) -> tuple[list, list[str]]:
        source, target = self.datasets()
        choice = {"source": ([source], ["source"]), "target": ([target], ["target"]),
                  "source+target": ([source, target], ["source", "target"])}
        return choice[self.spec.data]

    def _action_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        from odrl_envs import make

        env = make(self.spec.task)
        low, high = env.action_space.low, env.action_space.high
        env.close()
        return low, high

    def stage_td3bc(self) -> tuple[dict, bool]:
        from cedge_agent.baselines.td3bc import train_td3bc

        train_sets, names = self._chosen_data()
        low, high = self._action_bounds()
        config = self.config.td3bc
        train_td3bc(train_sets, self.path("td3bc"), config, action_low=low, action_high=high,
                    eval_env=self.spec.task if config.eval_every > 0 else None, task=self.spec.task, device=self.device,
                    progress=self.progress, dataset_names=names)
        return {"agent": self.path("td3bc", "policy.zip"), "kind": "sb3"}, False

    def stage_bosa(self) -> tuple[dict, bool]:
        from cedge_agent.baselines.bosa import train_bosa

        source, target = self.datasets()
        low, high = self._action_bounds()
        config = self.config.bosa
        train_bosa([source, target], self.path("bosa"), config, action_low=low, action_high=high,
                   eval_env=self.spec.task if config.eval_every > 0 else None, task=self.spec.task, device=self.device,
                   progress=self.progress, dataset_names=["source", "target"])
        return {"agent": self.path("bosa", "policy.zip"), "kind": "sb3"}, False

    def stage_mobody(self) -> tuple[dict, bool]:
        from cedge_agent.baselines.dara import augment_rewards, load_classifiers
        from cedge_agent.baselines.mobody import train_mobody

        source, target = self.datasets()
        clf, dara_config = load_classifiers(self.path("dara"), self.device)  # DARA-regularized source rewards
        low, high = self._action_bounds()
        config = self.config.mobody
        train_mobody([augment_rewards(source, clf, dara_config), target], self.path("mobody"), config,
                     action_low=low, action_high=high, eval_env=self.spec.task if config.eval_every > 0 else None,
                     task=self.spec.task, device=self.device, progress=self.progress,
                     dataset_names=["source (DARA)", "target"])
        return {"agent": self.path("mobody", "policy.zip"), "kind": "sb3"}, False

    def stage_dara(self) -> tuple[dict, bool]:
        from cedge_agent.baselines.dara import penalty_summary, train_classifiers

        source, target = self.datasets()
        clf = train_classifiers(source, target, self.config.dara, self.path("dara"), device=self.device,
                                progress=self.progress)
        return {"dir": self.path("dara"), **penalty_summary(clf, source, target)}, False

    def stage_evaluate(self) -> tuple[dict, bool]:
        from odrl_envs.evaluation import check_replaces_only_a_rerun, evaluate, evaluation_identity

        agent_stage = agent_stage_of(self.spec.method)
        out = self.run.outputs(agent_stage)
        ec = self.config.eval
        episodes = ec.planner_episodes if out["kind"] == "planner" else ec.episodes
        # RUN/eval may already hold an evaluate.py evaluation of this run (after --no-eval): keep it
        check_replaces_only_a_rerun(
            self.path("eval"), evaluation_identity(self.spec.task, [self.spec.seed], episodes, True, ec.max_episode_steps),
            fix=f"move {self.path('eval')} elsewhere to keep it and resume, or resume with --no-eval")
        agent = load_agent(out["agent"], device=self.device)
        env_kwargs = {"max_episode_steps": ec.max_episode_steps} if ec.max_episode_steps else None
        result = evaluate(agent, self.spec.task, episodes=episodes, seeds=[self.spec.seed], n_envs=ec.n_envs,
                          env_kwargs=env_kwargs)
        result.extra = {"label": self.label, "agent": out["agent"], "max_episode_steps": ec.max_episode_steps or 1000}
        json_path, csv_path = result.save(self.path("eval"))
        return {"results": json_path, "csv": csv_path, "mean_score": result.mean_score,
                "mean_return": float(np.mean(result.returns))}, False

    def stages(self) -> list[str]:
        return list(STAGES[self.spec.method])

    def execute(self, evaluate: bool = True, until: str | None = None) -> dict:
        """Run every stage that is not yet done (up to ``until``, one of UNTIL_CHOICES); returns the
        run record."""
        from cedge_agent.runs import exclusive_run

        seed_everything(self.spec.seed)
        with exclusive_run(self.run.dir, f"train.py {self.label} on {self.spec.task}"):
            for name in stages_until(self.spec.method, until):
                if name == "evaluate" and not evaluate:
                    continue
                self.run.stage(name, getattr(self, f"stage_{name}"))
        return self.run.record


# Each method's stages, in order.
STAGES: dict[str, tuple[str, ...]] = {
    "cedge-planner": ("data", "prior", "energies", "planner", "evaluate"),
    "diffuser": ("data", "prior", "energies", "planner", "evaluate"),
    "cedge-policy": ("data", "prior", "energies", "reward", "synthetic", "iql", "evaluate"),
    "iql": ("data", "iql", "evaluate"),
    "td3bc": ("data", "td3bc", "evaluate"),
    "dara": ("data", "dara", "iql", "evaluate"),
    "bosa": ("data", "bosa", "evaluate"),
    "mobody": ("data", "dara", "mobody", "evaluate"),
}
# The config sections each stage reads: a run's identity is the sections of its stages, so a setting
# of another method (or a section added for one) never makes an existing run "another run".
STAGE_SECTIONS: dict[str, tuple[str, ...]] = {
    "data": ("data",), "prior": ("cedge", "prior_data"), "energies": ("cedge",),
    "planner": ("cedge", "planner_replan_every", "planner_rank"),
    "reward": ("reward",), "synthetic": ("cedge", "synthetic"), "iql": ("iql", "iql_reward_normalization"),
    "td3bc": ("td3bc",), "dara": ("dara",), "bosa": ("bosa",), "mobody": ("mobody", "dara"), "evaluate": ("eval",),
}


#: what a planner that ranks by a critic reads beside its own sections (the critic's IQL)
CRITIC_SECTIONS = {"iql", "iql_reward_normalization"}


def full_defaults() -> dict:
    """Every field of a default PipelineConfig (to_dict leaves some out at their defaults)."""
    return dataclasses.asdict(PipelineConfig())


def run_identity(method: str, config: dict, defaults: dict | None = None) -> dict:
    """The sections of a config dict (`PipelineConfig.to_dict()`) that ``method``'s stages read.
    With ``defaults`` (a default config's dict), sections and fields missing from ``config``
    (written before they existed) take their defaults: the values the code that wrote it ran with."""
    sections = {s for stage in STAGES[method] for s in STAGE_SECTIONS[stage]}
    if "planner" in STAGES[method] and config.get("planner_rank") == "critic":
        sections |= CRITIC_SECTIONS  # its critic is IQL's: only then does the planner read that section
    sections = sorted(sections)
    if defaults is None:
        return {s: config.get(s) for s in sections}
    return {s: _with_defaults(config[s], defaults.get(s)) if s in config else defaults.get(s) for s in sections}


def _with_defaults(value: Any, default: Any) -> Any:
    """``value`` with the keys it lacks taken from ``default``, recursively through dicts."""
    if isinstance(value, dict) and isinstance(default, dict):
        out = {k: _with_defaults(v, default.get(k)) for k, v in value.items()}
        for k, d in default.items():
            out.setdefault(k, d)
        return out
    return value


# `--until`: the shared stages in their order, then "train" (every stage but the evaluation).
UNTIL_CHOICES = ("data", "prior", "energies", "train", "evaluate")
_RANK = {"data": 0, "prior": 1, "energies": 2, "evaluate": 4}  # every other stage: 3 ("train")


def stages_until(method: str, until: str | None = None) -> list[str]:
    """The method's stages that run when a run stops after ``until`` (None: all of them)."""
    if until is None:
        return list(STAGES[method])
    if until not in UNTIL_CHOICES:
        raise ValueError(f"--until {until!r}: choose one of {', '.join(UNTIL_CHOICES)}")
    limit = UNTIL_CHOICES.index(until)
    return [s for s in STAGES[method] if _RANK.get(s, 3) <= limit]


@contextlib.contextmanager
def _exclusive(lock_path: str):
    """An exclusive advisory lock: a second run of the same prior waits, then reuses it."""
    import fcntl

    with open(lock_path, "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def agent_stage_of(method: str) -> str:
    """The stage whose output is the method's agent."""
    return {"cedge-planner": "planner", "diffuser": "planner", "td3bc": "td3bc", "bosa": "bosa",
            "mobody": "mobody"}.get(method, "iql")


def agent_task(agent) -> str | None:
    """The target world an agent was trained for, where it records one (CEDGE planners with energies,
    policies exported by this project); None for a foreign SB3 zip or an unguided planner."""
    energies = getattr(agent, "energies", None)
    task = getattr(energies, "task", None) if energies is not None else getattr(agent, "odrl_task", None)
    return task or None


def check_agent_fits(agent, task: str, cross_task: bool = False) -> None:
    """Refuse to evaluate an agent in a world it was not trained for: its observation and action
    sizes must fit the task's (HalfCheetah and Walker2d both have 17 / 6, so sizes are not enough:
    the recorded task must match too, unless ``cross_task``)."""
    from odrl_envs import make
    from odrl_envs.tasks import resolve_task_id

    task = resolve_task_id(task)
    env = make(task)
    obs_shape, act_shape = env.observation_space.shape, env.action_space.shape
    env.close()
    a_obs = getattr(getattr(agent, "observation_space", None), "shape", None)
    a_act = getattr(getattr(agent, "action_space", None), "shape", None)
    if (a_obs is not None and tuple(a_obs) != tuple(obs_shape)) or (a_act is not None and tuple(a_act) != tuple(act_shape)):
        raise ValueError(f"the agent acts on observations {a_obs} / actions {a_act}, {task} has {obs_shape} / "
                         f"{act_shape}; evaluate it on a task of its robot")
    trained = agent_task(agent)
    if trained is not None and resolve_task_id(trained) != task and not cross_task:
        raise ValueError(f"the agent was trained for {trained}, not {task}; pass --cross-task to evaluate it there "
                         "anyway (results go to their own directory)")


def load_agent(path: str, device: str = "cpu", processes: int = 1):
    """A CEDGE planner directory or any SB3 model zip, ready for `predict()`; ``processes`` > 1 splits
    a planner's decisions over that many 1-thread processes (planners only)."""
    if os.path.isdir(path):
        from cedge_agent.planner import PLANNER_JSON, CEDGEPlanner

        if not os.path.exists(os.path.join(path, PLANNER_JSON)):
            raise ValueError(f"{path} is a directory but not a CEDGE planner (no {PLANNER_JSON}); pass a planner or a model zip")
        return CEDGEPlanner.load(path, device=device, processes=processes)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no model at {path}; pass a CEDGE planner directory or an SB3 model zip")
    if processes != 1:
        raise ValueError(f"--processes {processes} splits a CEDGE planner's decisions; {path} is a model zip "
                         "(its policy acts in one process): leave --processes at 1")
    from cedge_agent.sb3_zip import load_sb3_zip

    return load_sb3_zip(path, device)
