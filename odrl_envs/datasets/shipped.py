"""The behaviour policies that ship with the package, and how a SAC policy is defined and loaded.

Each policy is weights only (safetensors: actor, critic, critic target and the entropy
coefficient) beside a JSON record of its `BehaviourConfig` and a CSV training log; it loads back
into an SB3 `SAC` without unpickling anything. Medium source-world policies live in
`policies/{Robot}`, target-world ones in `policies/targets/{task}` and `policies/experts/{task}`.
Training them is :mod:`odrl_envs.datasets.behaviour`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from dataclasses import dataclass

import gymnasium
import torch
from safetensors.torch import load_file

import odrl_envs  # noqa: F401  (registers the worlds)
from odrl_envs.envs import ROBOTS
from odrl_envs.tasks import resolve_task_id, robot_of

POLICY_DIR = os.path.join(os.path.dirname(__file__), "policies")
WEIGHTS_FILE = "policy.safetensors"
INFO_FILE = "info.json"
LOG_FILE = "train_log.csv"
INIT_INFO_FILE = "init_info.json"
LOG_FIELDS = ("timesteps", "eval_return_mean", "eval_return_std", "eval_normalized_score", "wall_time_s")


@dataclass(frozen=True)
class BehaviourConfig:
    """How a medium behaviour policy is trained (SB3 SAC defaults unless stated)."""

    robot: str
    seed: int = 0
    max_timesteps: int = 1_000_000
    eval_every: int = 5_000
    eval_episodes: int = 5
    # Stop at the first evaluation whose normalized score (D4RL reference of the source) lies
    # in [stop_score, band_high]; band_low..band_high is what counts as "medium".
    stop_score: float = 40.0
    band_low: float = 35.0
    band_high: float = 65.0
    learning_starts: int = 5_000
    batch_size: int = 256
    learning_rate: float = 3e-4
    buffer_size: int = 1_000_000
    gamma: float = 0.99
    tau: float = 0.005
    net_arch: tuple[int, ...] = (256, 256)
    # "deterministic" scores the policy's mean action; "stochastic" scores its sampled actions,
    # which is what a source dataset holds (see `matching_d4rl`).
    eval_actions: str = "deterministic"
    # A warm start: the sha256 of the policy weights training starts from (see `train_behaviour`'s
    # init_dir) and how many SAC steps made them; None trains from scratch.
    init_sha256: str | None = None
    init_timesteps: int = 0
    # The world SAC trains and is scored in: None is the robot's source world; a target task id
    # trains a target-world policy (scored with that task's ODRL reference returns).
    world: str | None = None

    def __post_init__(self):
        object.__setattr__(self, "net_arch", tuple(self.net_arch))  # a list and its JSON record compare equal
        if self.robot not in ROBOTS:
            raise ValueError(f"robot {self.robot!r} is not one of {', '.join(ROBOTS)}")
        if self.world is not None:
            world = resolve_task_id(self.world)
            if robot_of(world) != self.robot or world.endswith("-source"):
                raise ValueError(f"world {self.world!r} is not a target task of {self.robot} (e.g. {self.robot}-gravity-0.5); "
                                 "leave it out to train in the source world")
            object.__setattr__(self, "world", world)
        if not self.band_low <= self.stop_score <= self.band_high:
            raise ValueError("stop_score must lie in [band_low, band_high]")
        if self.eval_actions not in EVAL_ACTIONS:
            raise ValueError(f"eval_actions {self.eval_actions!r} is not one of {', '.join(EVAL_ACTIONS)}")

    @classmethod
    def matching_d4rl(cls, robot: str, **overrides) -> BehaviourConfig:
        """A config whose policy's *data* score like D4RL's medium-v2 dataset of `robot`.

        Evaluations score DATA_EVAL_EPISODES episodes of sampled actions (the data), the band is the dataset's
        score +- D4RL_MEDIUM_TOLERANCE, and training stops at the first evaluation in
        [dataset's score, band top], or at one above the band once an in-band evaluation exists;
        the best in-band evaluation is the one exported.
        """
        if robot not in D4RL_MEDIUM_SCORES:
            raise ValueError(f"robot {robot!r} is not one of {', '.join(D4RL_MEDIUM_SCORES)}")
        ref = D4RL_MEDIUM_SCORES[robot]
        fields = {"eval_actions": "stochastic", "eval_episodes": DATA_EVAL_EPISODES, "eval_every": DATA_EVAL_EVERY, "stop_score": ref,
                  "band_low": ref - D4RL_MEDIUM_TOLERANCE, "band_high": ref + D4RL_MEDIUM_TOLERANCE}
        return cls(robot=robot, **{**fields, **overrides})

    @classmethod
    def matching_target_medium(cls, task: str, **overrides) -> BehaviourConfig:
        """A config whose policy, trained in the target world `task`, collects ODRL-medium target
        data: evaluations score DATA_EVAL_EPISODES episodes of sampled actions there, normalized
        with the task's own reference returns, and stop at TARGET_MEDIUM_SCORE (+- the same
        tolerance as the source policies')."""
        return cls._matching_target(task, "medium", **overrides)

    @classmethod
    def matching_target_expert(cls, task: str, **overrides) -> BehaviourConfig:
        """As :meth:`matching_target_medium`, for ODRL's expert target quality: training stops at the
        first evaluation in [TARGET_EXPERT_SCORE, band top] (band: +- the same tolerance)."""
        return cls._matching_target(task, "expert", **overrides)

    @classmethod
    def _matching_target(cls, task: str, quality: str, **overrides) -> BehaviourConfig:
        task = resolve_task_id(task)
        low, high = target_quality_band(quality)
        fields = {"eval_actions": "stochastic", "eval_episodes": DATA_EVAL_EPISODES, "eval_every": DATA_EVAL_EVERY,
                  "stop_score": TARGET_QUALITY_SCORES[quality], "band_low": low, "band_high": high, "world": task}
        return cls(robot=robot_of(task), **{**fields, **overrides})

    @property
    def target_quality(self) -> str | None:
        """ODRL's target quality a target-world config trains toward ("medium" or "expert"); None
        for a source-world policy."""
        if self.world is None:
            return None
        return "expert" if self.stop_score >= TARGET_EXPERT_SCORE else "medium"

    @property
    def env_id(self) -> str:
        """The gymnasium id of the world this policy trains and is scored in."""
        return self.world or source_env_id(self.robot)


EVAL_ACTIONS = ("deterministic", "stochastic")
# D4RL-normalized scores of D4RL's medium-v2 datasets (the data, as commonly reported), and how far
# a dataset of ours may lie from them to count as the same quality.
D4RL_MEDIUM_SCORES = {"HalfCheetah": 40.7, "Hopper": 44.3, "Walker2d": 62.1, "Ant": 80.3}
D4RL_MEDIUM_TOLERANCE = 8.0
# Episodes per sampled-action evaluation: Walker2d's returns spread so widely (falls) that a
# 10-episode mean misjudges the score of the data a policy collects.
DATA_EVAL_EPISODES = 30
# SAC steps between those evaluations (the CLI's --eval-every changes it, down to MIN_EVAL_EVERY).
DATA_EVAL_EVERY = 10_000
MIN_EVAL_EVERY = 100
# ODRL's medium target data come from a policy at about a third of the target's expert return; on
# the normalized scale (0 random, 100 expert) that is 33.3.
TARGET_MEDIUM_SCORE = 100.0 / 3.0
# ODRL's expert target data come from a policy near the task's expert reference return: normalized
# 100, held to the same +- tolerance as the medium bands.
TARGET_EXPERT_SCORE = 100.0
TARGET_QUALITY_SCORES = {"medium": TARGET_MEDIUM_SCORE, "expert": TARGET_EXPERT_SCORE}


def target_quality_band(quality: str) -> list[float]:
    """[low, high]: the normalized scores of ODRL's `quality` ("medium" or "expert") target data,
    its score +- the tolerance of the source policies."""
    score = TARGET_QUALITY_SCORES[quality]
    return [score - D4RL_MEDIUM_TOLERANCE, score + D4RL_MEDIUM_TOLERANCE]


def config_from_json(stored: dict) -> BehaviourConfig:
    """A config from its JSON record; fields added since the record was written take their defaults."""
    known = {f.name for f in dataclasses.fields(BehaviourConfig)}
    unknown = sorted(set(stored) - known)
    if unknown:
        raise ValueError(f"behaviour config record has unknown fields {unknown}; was it written by a newer version?")
    return BehaviourConfig(**stored)  # __post_init__ turns the JSON list net_arch back into a tuple


def source_env_id(robot: str) -> str:
    return f"{robot}-source"


def build_sac(config: BehaviourConfig, env):
    from stable_baselines3 import SAC

    return SAC(
        "MlpPolicy",
        env,
        learning_rate=config.learning_rate,
        buffer_size=config.buffer_size,
        learning_starts=config.learning_starts,
        batch_size=config.batch_size,
        gamma=config.gamma,
        tau=config.tau,
        policy_kwargs={"net_arch": list(config.net_arch)},
        seed=config.seed,
        device="cpu",
        verbose=0,
    )


def policy_tensors(model) -> dict[str, torch.Tensor]:
    """The weights that define a SAC agent (no optimizer state)."""
    tensors = {f"policy.{k}": v.detach().cpu().contiguous() for k, v in model.policy.state_dict().items()}
    tensors["log_ent_coef"] = model.log_ent_coef.detach().cpu().reshape(1).contiguous()
    return tensors


def load_policy_tensors(model, tensors: dict[str, torch.Tensor]) -> None:
    policy_state = {k[len("policy."):]: v for k, v in tensors.items() if k.startswith("policy.")}
    model.policy.load_state_dict(policy_state)
    with torch.no_grad():
        model.log_ent_coef.copy_(tensors["log_ent_coef"].reshape(model.log_ent_coef.shape))


def default_export_dir(config: BehaviourConfig) -> str:
    """Where a finished policy goes by default: the package's `policies/{robot}` for a source
    policy, `policies/targets/{task}` for a target-world medium one, `policies/experts/{task}` for
    an expert one."""
    if config.world is not None:
        return os.path.join(POLICY_DIR, TARGET_POLICY_FOLDERS[config.target_quality], config.world)
    return os.path.join(POLICY_DIR, config.robot)


# where the package keeps its target-world policies of each ODRL quality
TARGET_POLICY_FOLDERS = {"medium": "targets", "expert": "experts"}


def shipped_target_policy(task: str, quality: str = "medium") -> str | None:
    """The directory of `task`'s shipped target-world policy of ODRL's `quality` (medium:
    `policies/targets/{task}`, expert: `policies/experts/{task}`), or None where none ships (and
    for random data, which no policy collects). A medium one ships for a task whose fine-tuned
    source policy misses ODRL's medium band there, an expert one where a target-world SAC reached
    the expert band; the data store collects that task's data of that quality with it."""
    if quality not in TARGET_POLICY_FOLDERS:
        return None
    path = os.path.join(POLICY_DIR, TARGET_POLICY_FOLDERS[quality], task)
    return path if os.path.exists(os.path.join(path, WEIGHTS_FILE)) else None


def file_sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def shipped_robots() -> list[str]:
    """Robots whose medium policy ships with the package."""
    return [r for r in ROBOTS if os.path.exists(os.path.join(POLICY_DIR, r, WEIGHTS_FILE))]


def load_behaviour_policy(robot: str, env=None, policy_dir: str | None = None):
    """The shipped medium SAC of `robot` as an SB3 `SAC` (weights-only load, no pickle).

    `env` (default: the source world) is the env the returned model will act in or be
    fine-tuned on; its spaces must match the source world's.
    Returns (model, info) where info is the policy's JSON record.
    """
    policy_dir = policy_dir or os.path.join(POLICY_DIR, robot)
    weights = os.path.join(policy_dir, WEIGHTS_FILE)
    if not os.path.exists(weights):
        raise FileNotFoundError(
            f"no medium behaviour policy for {robot!r} at {weights}; shipped: "
            f"{', '.join(shipped_robots()) or 'none'}. Train one with "
            f"`python -m odrl_envs.collect behaviour --robot {robot}`"
        )
    with open(os.path.join(policy_dir, INFO_FILE), encoding="utf-8") as f:
        info = json.load(f)
    config = config_from_json(info["config"])
    env = env if env is not None else gymnasium.make(source_env_id(robot))
    model = build_sac(config, env)
    load_policy_tensors(model, load_file(weights))
    return model, info
