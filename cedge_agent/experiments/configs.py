"""Every setting of a run as frozen dataclasses, and the ways a user changes them: a config file
(JSON or TOML, any subset of fields) and ``section.field=value`` overrides."""

from __future__ import annotations

import dataclasses
import json
import os
import typing
from dataclasses import dataclass, field
from typing import Any

from cedge_agent.checkpoints import load_json
from cedge_agent.config import CEDGEConfig
from cedge_agent.learners.bosa import BOSAConfig
from cedge_agent.learners.dara import DARAConfig
from cedge_agent.learners.iql import IQLConfig
from cedge_agent.learners.mobody import MOBODYConfig
from cedge_agent.learners.td3bc import TD3BCConfig
from cedge_agent.models.rewards import RewardConfig
from cedge_agent.sampling.synthetic import SyntheticConfig
from cedge_agent.validation import SEED, boolean, check_fields, integer, one_of, optional

METHODS = ("cedge-planner", "cedge-policy", "diffuser", "iql", "td3bc", "dara", "bosa", "mobody")
GUIDANCE_CHOICES = ("all", "none", "domain", "return", "policy")
DATA_CHOICES = ("source", "target", "source+target")
PRIOR_DATA_CHOICES = ("source", "source+target")  # PipelineConfig.prior_data
PLANNER_RANKS = ("return", "critic")  # PipelineConfig.planner_rank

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
    # always trains on both; it lets a planner reach targets guidance alone misses, docs/design.md).
    prior_data: str = "source"
    # How a planner chooses among its candidates: "return" (the paper's: the lowest return energy)
    # or "critic" (the highest min(Q1, Q2)(s, a_0) of IQL trained on the target data with the `iql`
    # section, in the run's critic/; the cpu preset ranks Hopper's planners so, CPU_PLANNER_RANK:
    # there return-ranked planners fall early, see docs/design.md).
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
        if isinstance(value, str) and value.lower() in ("none", "null") and _admits_none(config, key):
            value = None  # TOML has no null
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


def _admits_none(config: Any, name: str) -> bool:
    return type(None) in typing.get_args(typing.get_type_hints(type(config)).get(name))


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
