"""The preset registry: each preset is a TOML file in ``cedge_agent/presets/``, and nothing else
decides what a preset is.

A run's config is the dataclass defaults overlaid, in order, with:

1. ``base.toml``'s top-level sections, then its ``[robot.<Robot>]`` section;
2. the preset file's top-level sections, then its ``[robot.<Robot>]`` section;
3. the ablation ``--guidance`` names (``base.toml``'s ``[guidance.<name>]``);
4. ``base.toml``'s ``[method.<method>]``, then ``[method.<method>.robot.<Robot>]``;
5. the preset file's own method sections, in the same order;
6. where the device emulates bfloat16 (:mod:`cedge_agent.runtime.precision`): every ``bfloat16``
   the layers above asked for becomes ``float32``, then the preset's ``[no-native-bfloat16]``;
7. the run's seed, in every section that has one (not ``data``: the datasets are the benchmark's).

``--config`` and ``--set`` apply on top (:func:`resolve_config`). ``description`` is the preset's
one-line purpose (``train.py --help``).
"""

from __future__ import annotations

import dataclasses
import functools
import os
import sys
from dataclasses import dataclass
from typing import Any

from cedge_agent.config import CEDGEConfig, GuidanceConfig
from cedge_agent.experiments.configs import (
    DATA_CHOICES,
    GUIDANCE_CHOICES,
    METHODS,
    PipelineConfig,
    apply_config_dict,
    apply_overrides,
    load_config_file,
)
from cedge_agent.runtime.precision import native_bfloat16
from odrl_envs.tasks import robot_of

if sys.version_info >= (3, 11):
    import tomllib
else:  # Python 3.10
    import tomli as tomllib

PRESET_DIR = os.path.join(os.path.dirname(os.path.dirname(__file__)), "presets")
BASE = "base"
#: a preset file's tables that are layers or metadata, not config sections
LAYER_KEYS = ("description", "robot", "method", "guidance", "no-native-bfloat16")


def _read(name: str) -> dict:
    path = os.path.join(PRESET_DIR, f"{name}.toml")
    with open(path, "rb") as f:
        try:
            return tomllib.load(f)
        except tomllib.TOMLDecodeError as exc:
            raise ValueError(f"preset file {path}: not valid TOML ({exc})") from None


#: every preset, by file name (base.toml is the layer they share, not a preset)
PRESETS: tuple[str, ...] = tuple(sorted(f[:-5] for f in os.listdir(PRESET_DIR) if f.endswith(".toml") and f[:-5] != BASE))


@functools.cache
def preset_file(name: str) -> dict:
    """The parsed TOML of a preset (or of ``base``)."""
    if name != BASE and name not in PRESETS:
        raise ValueError(f"preset {name!r} unknown; expected one of {', '.join(PRESETS)}")
    return _read(name)


def preset_description(name: str) -> str:
    return preset_file(name).get("description", "")


def _sections(table: dict) -> dict:
    return {k: v for k, v in table.items() if k not in LAYER_KEYS}


def _method_layers(file: dict, method: str | None, robot: str) -> list[dict]:
    m = file.get("method", {}).get(method, {}) if method else {}
    return [_sections(m), m.get("robot", {}).get(robot, {})]


def preset_layers(preset: str, robot: str, method: str | None = None, guidance: str = "all",
                  native_bf16: bool = True) -> list[tuple[str, dict]]:
    """(where, values) of every layer of a preset for a robot and method, in the order they apply
    (the module docstring), the bfloat16 rule aside."""
    base, own = preset_file(BASE), preset_file(preset)
    if guidance not in base.get("guidance", {}):
        raise ValueError(f"guidance {guidance!r} unknown; expected one of {', '.join(GUIDANCE_CHOICES)}")
    layers = [(f"{BASE}.toml", _sections(base)), (f"{BASE}.toml [robot.{robot}]", base.get("robot", {}).get(robot, {})),
              (f"{preset}.toml", _sections(own)), (f"{preset}.toml [robot.{robot}]", own.get("robot", {}).get(robot, {})),
              (f"{BASE}.toml [guidance.{guidance}]", base["guidance"][guidance])]
    for name, file in ((BASE, base), (preset, own)):
        for where, values in zip(("", f".robot.{robot}"), _method_layers(file, method, robot)):
            layers.append((f"{name}.toml [method.{method}{where}]", values))
    if not native_bf16:
        layers.append((f"{preset}.toml [no-native-bfloat16]", own.get("no-native-bfloat16", {})))
    return [(where, values) for where, values in layers if values]


def _float32_for_bfloat16(config: Any) -> Any:
    """The config with every bfloat16 field set to float32 (for hardware that emulates bfloat16)."""
    changes = {}
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if dataclasses.is_dataclass(value):
            new = _float32_for_bfloat16(value)
            if new is not value:
                changes[f.name] = new
        elif value == "bfloat16":
            changes[f.name] = "float32"
    return dataclasses.replace(config, **changes) if changes else config


def _with_seed(config: PipelineConfig, seed: int) -> PipelineConfig:
    changes = {}
    for f in dataclasses.fields(config):
        section = getattr(config, f.name)
        if f.name != "data" and dataclasses.is_dataclass(section) and "seed" in {g.name for g in dataclasses.fields(section)}:
            changes[f.name] = dataclasses.replace(section, seed=seed)
    return dataclasses.replace(config, **changes)


def preset_config(preset: str, task: str, seed: int = 0, device: str = "cpu", method: str | None = None,
                  guidance: str = "all") -> PipelineConfig:
    """The resolved config of a preset for a task's robot (or a robot name) and a method (None: the
    layers every method shares), for runs on ``device``."""
    robot = robot_of(task)
    native = native_bfloat16(device)
    config = PipelineConfig(cedge=CEDGEConfig(robot=robot, preset=preset))
    for where, values in preset_layers(preset, robot, method, guidance, native_bf16=True):
        config = apply_config_dict(config, values, f"preset {preset} ({where})")
    if not native:
        config = _float32_for_bfloat16(config)
        config = apply_config_dict(config, preset_file(preset).get("no-native-bfloat16", {}),
                                   f"preset {preset} ([no-native-bfloat16])")
    return _with_seed(config, seed)


def make_config(preset: str = "paper", robot: str = "HalfCheetah", seed: int = 0, device: str = "cpu",
                **overrides: Any) -> CEDGEConfig:
    """The CEDGE section (prior, energies, guidance) of a preset for a robot or task id.
    ``overrides`` replace its top-level fields (``prior=``, ``energy=``, ``guidance=``)."""
    cfg = preset_config(preset, robot, seed, device).cedge
    return dataclasses.replace(cfg, **overrides) if overrides else cfg


def ablation(name: str, base: GuidanceConfig | None = None) -> GuidanceConfig:
    """The guidance of the paper's ablation ``name`` (none / domain / return / policy / all) over ``base``:
    which energies guide, from ``base.toml``."""
    table = preset_file(BASE)["guidance"]
    if name not in table:
        raise ValueError(f"ablation {name!r} unknown; expected one of {', '.join(sorted(table))}")
    values = table[name].get("cedge", {}).get("guidance", {})
    flags = {k: v for k, v in values.items() if k.startswith("use_")}
    return dataclasses.replace(base or GuidanceConfig(), **flags)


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


def resolve_config(spec: RunSpec, overrides: list[str] | None = None, config_file: str | None = None,
                   device: str = "cpu") -> PipelineConfig:
    """The preset's layers for the spec's robot, method and ablation (:func:`preset_config`), then a
    config file's values, then the user's ``section.field=value`` overrides; checked against the task."""
    config = preset_config(spec.preset, spec.task, spec.seed, device, spec.method, spec.guidance)
    if config_file:
        config = apply_config_dict(config, load_config_file(config_file), f"--config {config_file}")
    config = apply_overrides(config, overrides or [])
    check_task_config(config, spec.task)
    return config


def check_task_config(config: PipelineConfig, task: str) -> None:
    """Fields that must agree with the task (the robot the CEDGE config was built for) and with each
    other (the dynamics pull and the E4 filter need the dynamics model), checked before any training."""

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
