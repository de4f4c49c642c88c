"""Behaviour policies: SB3 SAC trained in a source world until it reaches D4RL-medium level, or in
a target world until it reaches ODRL's medium target quality (a third of the way from the
target's random to its expert reference return) or its expert quality (near that expert return).

Training is resumable: every evaluation writes a checkpoint (network and optimizer weights,
entropy coefficient, counters) and the replay buffer, each to a temporary name that is then
renamed. A resumed run restarts the episode that was in progress when it stopped; everything
else continues exactly.

A finished policy is exported as weights only (safetensors: actor, critic, critic target and
the entropy coefficient) with a JSON record of how it was made and the CSV training log. It is
loaded back into an SB3 `SAC` without unpickling anything.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import json
import os
import time
from dataclasses import dataclass

import gymnasium
import numpy as np
import torch
from safetensors.torch import load_file, save_file
from tqdm.auto import tqdm

import odrl_envs  # noqa: F401  (registers the worlds)
from odrl_envs.atomic import atomic_write, atomic_write_json
from odrl_envs.envs import ROBOTS
from odrl_envs.evaluation import rollout_returns
from odrl_envs.scores import normalized_score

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
            from odrl_envs.tasks import resolve_task_id

            world = resolve_task_id(self.world)
            if world.split("-")[0] != self.robot or world.endswith("-source"):
                raise ValueError(f"world {self.world!r} is not a target task of {self.robot} (e.g. {self.robot}-gravity-0.5); "
                                 "leave it out to train in the source world")
            object.__setattr__(self, "world", world)
        if not self.band_low <= self.stop_score <= self.band_high:
            raise ValueError("stop_score must lie in [band_low, band_high]")
        if self.eval_actions not in EVAL_ACTIONS:
            raise ValueError(f"eval_actions {self.eval_actions!r} is not one of {', '.join(EVAL_ACTIONS)}")

    @classmethod
    def matching_d4rl(cls, robot: str, **overrides) -> "BehaviourConfig":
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
    def matching_target_medium(cls, task: str, **overrides) -> "BehaviourConfig":
        """A config whose policy, trained in the target world `task`, collects ODRL-medium target
        data: evaluations score DATA_EVAL_EPISODES episodes of sampled actions there, normalized
        with the task's own reference returns, and stop at TARGET_MEDIUM_SCORE (+- the same
        tolerance as the source policies')."""
        return cls._matching_target(task, "medium", **overrides)

    @classmethod
    def matching_target_expert(cls, task: str, **overrides) -> "BehaviourConfig":
        """As :meth:`matching_target_medium`, for ODRL's expert target quality: training stops at the
        first evaluation in [TARGET_EXPERT_SCORE, band top] (band: +- the same tolerance)."""
        return cls._matching_target(task, "expert", **overrides)

    @classmethod
    def _matching_target(cls, task: str, quality: str, **overrides) -> "BehaviourConfig":
        from odrl_envs.tasks import resolve_task_id

        task = resolve_task_id(task)
        low, high = target_quality_band(quality)
        fields = {"eval_actions": "stochastic", "eval_episodes": DATA_EVAL_EPISODES, "eval_every": DATA_EVAL_EVERY,
                  "stop_score": TARGET_QUALITY_SCORES[quality], "band_low": low, "band_high": high, "world": task}
        return cls(robot=task.split("-")[0], **{**fields, **overrides})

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
# 10-episode mean picked a policy scoring 61 whose data score 41 (200,000 transitions).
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


def _build_sac(config: BehaviourConfig, env):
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


class _ProgressCallback:
    """tqdm bar over environment steps, built lazily for SB3's callback protocol."""

    def __init__(self, bar):
        from stable_baselines3.common.callbacks import BaseCallback

        class _Cb(BaseCallback):
            def _on_step(inner) -> bool:
                bar.update(1)
                return True

        self.callback = _Cb()


# --------------------------------------------------------------------------------------------
# checkpoints


def _save_checkpoint(run_dir: str, model, state: dict) -> None:
    rb = model.replay_buffer
    n = rb.buffer_size if rb.full else rb.pos
    arrays = {
        "observations": rb.observations[:n],
        "next_observations": rb.next_observations[:n],
        "actions": rb.actions[:n],
        "rewards": rb.rewards[:n],
        "dones": rb.dones[:n],
        "timeouts": rb.timeouts[:n],
        "pos": np.asarray(rb.pos),
        "full": np.asarray(rb.full),
        "timesteps": np.asarray(model.num_timesteps),
    }

    def write_replay(tmp):
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)

    atomic_write(os.path.join(run_dir, "replay.npz"), write_replay)
    ckpt = {
        "tensors": policy_tensors(model),
        "actor_optimizer": model.actor.optimizer.state_dict(),
        "critic_optimizer": model.critic.optimizer.state_dict(),
        "ent_coef_optimizer": model.ent_coef_optimizer.state_dict(),
        "num_timesteps": model.num_timesteps,
        "n_updates": model._n_updates,
        "state": state,
    }
    atomic_write(os.path.join(run_dir, "checkpoint.pt"), lambda tmp: torch.save(ckpt, tmp))


def _load_checkpoint(run_dir: str, model) -> dict | None:
    path = os.path.join(run_dir, "checkpoint.pt")
    if not os.path.exists(path):
        return None
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    load_policy_tensors(model, ckpt["tensors"])
    model.actor.optimizer.load_state_dict(ckpt["actor_optimizer"])
    model.critic.optimizer.load_state_dict(ckpt["critic_optimizer"])
    model.ent_coef_optimizer.load_state_dict(ckpt["ent_coef_optimizer"])
    model.num_timesteps = int(ckpt["num_timesteps"])
    model._n_updates = int(ckpt["n_updates"])
    with np.load(os.path.join(run_dir, "replay.npz"), allow_pickle=False) as replay:
        if int(replay["timesteps"]) != model.num_timesteps:
            raise RuntimeError(
                f"{run_dir}: replay buffer ({int(replay['timesteps'])} steps) does not match the "
                f"checkpoint ({model.num_timesteps} steps); delete the run directory to start over"
            )
        rb = model.replay_buffer
        n = len(replay["observations"])
        for key in ("observations", "next_observations", "actions", "rewards", "dones", "timeouts"):
            getattr(rb, key)[:n] = replay[key]
        rb.pos = int(replay["pos"])
        rb.full = bool(replay["full"])
    return dict(ckpt["state"])


def _read_log(run_dir: str) -> list[dict]:
    path = os.path.join(run_dir, LOG_FILE)
    if not os.path.exists(path):
        return []
    with open(path, newline="", encoding="utf-8") as f:
        # timesteps stay integers: a resumed run rewrites the whole log from these rows
        return [{k: int(float(v)) if k == "timesteps" else float(v) for k, v in row.items()}
                for row in csv.DictReader(f)]


def _write_log(path: str, rows: list[dict]) -> None:
    def write(tmp):
        with open(tmp, "w", newline="", encoding="utf-8") as f:
            w = csv.DictWriter(f, fieldnames=LOG_FIELDS)
            w.writeheader()
            for row in rows:
                w.writerow({k: row[k] for k in LOG_FIELDS})

    atomic_write(path, write)


# --------------------------------------------------------------------------------------------
# training and export


def warm_start_config(config: BehaviourConfig, init_dir: str) -> BehaviourConfig:
    """`config` starting from the policy in `init_dir` (a policy directory: weights and info.json)."""
    with open(os.path.join(init_dir, INFO_FILE), encoding="utf-8") as f:
        info = json.load(f)
    if info.get("robot") != config.robot:
        raise ValueError(f"{init_dir} holds a policy of {info.get('robot')!r}, not {config.robot!r}")
    steps = int(info.get("total_timesteps", info["timesteps"]))
    return dataclasses.replace(config, init_sha256=file_sha256(os.path.join(init_dir, WEIGHTS_FILE)), init_timesteps=steps)


def _warm_start(config: BehaviourConfig, model, env_id: str, init_dir: str | None, run_dir: str) -> None:
    """Load the warm-start weights (checked against the config's sha256) and fill the replay
    buffer with `learning_starts` steps of that policy's own sampled actions instead of SB3's
    uniform-random warm-up, which would throw away what the policy knows."""
    from odrl_envs.datasets.collection import prefill_replay

    if init_dir is None:
        raise ValueError(f"config starts from weights {config.init_sha256[:12]}...; pass their policy directory (--init-from)")
    weights = os.path.join(init_dir, WEIGHTS_FILE)
    if file_sha256(weights) != config.init_sha256:
        raise ValueError(f"{weights} is not the policy this run starts from (sha256 {config.init_sha256[:12]}...)")
    load_policy_tensors(model, load_file(weights))
    prefill_replay(model, env_id, config.learning_starts, seed=config.seed)
    model.learning_starts = 0
    with open(os.path.join(init_dir, INFO_FILE), encoding="utf-8") as f:  # the chain of policies, for the export
        atomic_write_json(os.path.join(run_dir, INIT_INFO_FILE), json.load(f))


def train_behaviour(config: BehaviourConfig, run_dir: str, export_dir: str | None = None,
                    init_dir: str | None = None) -> dict:
    """Train (or resume) SAC in `config.env_id` (`{robot}-source`, or a target world) until its
    evaluation score is medium (`config.eval_actions`: of its mean actions, or of its sampled
    actions as in its data).

    Returns the export record. The exported policy goes to `export_dir`
    (default: `default_export_dir(config)`, inside the package).
    """
    torch.set_flush_denormal(True)  # weight decay leaves many weights denormal; on CPU they cost ~10x per matmul
    os.makedirs(run_dir, exist_ok=True)
    config_path = os.path.join(run_dir, "config.json")
    config_json = dataclasses.asdict(config)
    if os.path.exists(config_path):
        with open(config_path, encoding="utf-8") as f:
            stored = json.load(f)
        if config_from_json(stored) != config:
            raise ValueError(
                f"{run_dir} holds a run with another config ({config_path}); "
                "pass the same options or another --run-dir"
            )
    else:
        atomic_write_json(config_path, config_json)

    env_id = config.env_id
    env = gymnasium.make(env_id)
    model = _build_sac(config, env)
    state = _load_checkpoint(run_dir, model)
    if state is None:
        state = {"wall_time_s": 0.0, "candidate": None, "done": False}
        if config.init_sha256 is not None:
            _warm_start(config, model, env_id, init_dir, run_dir)
    elif config.init_sha256 is not None:
        model.learning_starts = 0  # its buffer was filled by the warm start's own policy
    log = _read_log(run_dir)
    if state["done"]:
        return export_policy(config, run_dir, export_dir)
    if model.num_timesteps:
        print(f"resuming {config.robot} behaviour training at {model.num_timesteps} steps")

    writer = None
    try:  # TensorBoard when installed (the optional extra): SB3's own SAC scalars, and the evaluations
        from torch.utils.tensorboard import SummaryWriter

        model.tensorboard_log = os.path.join(run_dir, "tb")
        writer = SummaryWriter(os.path.join(run_dir, "tb", "eval"), purge_step=model.num_timesteps + 1 if model.num_timesteps else None)
    except ImportError:
        pass
    started = time.time() - state["wall_time_s"]
    bar = tqdm(total=config.max_timesteps, initial=model.num_timesteps, desc=f"SAC {config.robot}", unit="step")
    progress = _ProgressCallback(bar)
    evaluate_first = config.init_sha256 is not None and not log  # a warm start's own weights are candidate 0
    while model.num_timesteps < config.max_timesteps:
        if not evaluate_first:
            chunk = min(config.eval_every, config.max_timesteps - model.num_timesteps)
            model.learn(chunk, callback=progress.callback, reset_num_timesteps=False, tb_log_name="behaviour_sac")
        evaluate_first = False
        returns = rollout_returns(model, env_id, config.eval_episodes, seed=10_000 + config.seed,
                                  deterministic=config.eval_actions == "deterministic")
        score = float(normalized_score(env_id, returns.mean()))
        if writer is not None:
            writer.add_scalar("behaviour/eval_normalized_score", score, model.num_timesteps)
            writer.flush()
        state["wall_time_s"] = time.time() - started
        log.append(
            {
                "timesteps": model.num_timesteps,
                "eval_return_mean": float(returns.mean()),
                "eval_return_std": float(returns.std()),
                "eval_normalized_score": score,
                "wall_time_s": state["wall_time_s"],
            }
        )
        bar.set_postfix(score=f"{score:.1f}")
        in_band = config.band_low <= score <= config.band_high
        if in_band and (state["candidate"] is None or score > state["candidate"]["score"]):
            state["candidate"] = {"timesteps": model.num_timesteps, "score": score, "returns": returns.tolist()}
            save_file(policy_tensors(model), os.path.join(run_dir, "candidate.safetensors"))
        stop = (config.stop_score <= score <= config.band_high) or (
            score > config.band_high and state["candidate"] is not None
        )
        state["done"] = bool(stop)
        _write_log(os.path.join(run_dir, LOG_FILE), log)
        _save_checkpoint(run_dir, model, state)
        if stop:
            break
    bar.close()
    env.close()
    if writer is not None:
        writer.close()
    if state["candidate"] is None:
        raise RuntimeError(
            f"{config.env_id}: no evaluation reached the {config.target_quality or 'medium'} band "
            f"[{config.band_low}, {config.band_high}] within {config.max_timesteps} steps; see {run_dir}/{LOG_FILE}"
        )
    state["done"] = True
    return export_policy(config, run_dir, export_dir)


def export_policy(config: BehaviourConfig, run_dir: str, export_dir: str | None = None) -> dict:
    """Copy the best in-band policy of a finished run into the package layout."""
    import stable_baselines3

    ckpt = torch.load(os.path.join(run_dir, "checkpoint.pt"), map_location="cpu", weights_only=True)
    candidate = ckpt["state"]["candidate"]
    export_dir = export_dir or default_export_dir(config)
    os.makedirs(export_dir, exist_ok=True)
    tensors = load_file(os.path.join(run_dir, "candidate.safetensors"))
    weights_path = os.path.join(export_dir, WEIGHTS_FILE)
    atomic_write(weights_path, lambda tmp: save_file(tensors, tmp))
    log = _read_log(run_dir)
    _write_log(os.path.join(export_dir, LOG_FILE), log)
    record = {
        "robot": config.robot,
        "env_id": config.env_id,
        "algorithm": "SAC",
        "stable_baselines3_version": stable_baselines3.__version__,
        "config": dataclasses.asdict(config),
        "timesteps": candidate["timesteps"],
        "total_timesteps": config.init_timesteps + candidate["timesteps"],
        "eval_returns": candidate["returns"],
        "eval_normalized_score": candidate["score"],
        "wall_time_s": log[-1]["wall_time_s"] if log else None,
        "sha256": file_sha256(weights_path),
        "command": behaviour_command(config),
    }
    init_info = os.path.join(run_dir, INIT_INFO_FILE)
    if os.path.exists(init_info):
        with open(init_info, encoding="utf-8") as f:
            record["warm_start"] = json.load(f)  # the policy this one was trained from, with its own record
    atomic_write_json(os.path.join(export_dir, INFO_FILE), record)
    return record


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


def behaviour_command(config: BehaviourConfig) -> str:
    """The `collect behaviour` command line that trains `config` (the CLI's selections)."""
    where = f"--task {config.world}" if config.world is not None else f"--robot {config.robot}"
    cmd = f"python -m odrl_envs.collect behaviour {where} --seed {config.seed}"
    if config.max_timesteps != BehaviourConfig.max_timesteps:
        cmd += f" --max-timesteps {config.max_timesteps}"
    note = ""
    if config.init_sha256 is not None:
        cmd += " --init-from POLICY_DIR"
        note = f"  # POLICY_DIR: the policy with sha256 {config.init_sha256} ({config.init_timesteps} steps)"
        config = dataclasses.replace(config, init_sha256=None, init_timesteps=0)
    if config.eval_actions == "stochastic" and config.eval_episodes != DATA_EVAL_EPISODES:
        cmd += f" --eval-episodes {config.eval_episodes}"
        config = dataclasses.replace(config, eval_episodes=DATA_EVAL_EPISODES)
    if config.eval_actions == "stochastic" and config.eval_every != DATA_EVAL_EVERY and config.eval_every >= MIN_EVAL_EVERY:
        cmd += f" --eval-every {config.eval_every}"
        config = dataclasses.replace(config, eval_every=DATA_EVAL_EVERY)
    if config.world is not None:
        if config == BehaviourConfig.matching_target_medium(config.world, seed=config.seed, max_timesteps=config.max_timesteps):
            return cmd + " --select data" + note
        if config == BehaviourConfig.matching_target_expert(config.world, seed=config.seed, max_timesteps=config.max_timesteps):
            return cmd + " --select expert" + note
        return cmd + "  # not a CLI config: see config"
    if config == BehaviourConfig.matching_d4rl(config.robot, seed=config.seed, max_timesteps=config.max_timesteps):
        return cmd + " --select data" + note
    if config == BehaviourConfig(robot=config.robot, seed=config.seed, max_timesteps=config.max_timesteps):
        return cmd + note
    return cmd + "  # not a CLI config: see config"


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
    model = _build_sac(config, env)
    load_policy_tensors(model, load_file(weights))
    return model, info


# How a policy's data score is measured: the source data at D4RL's size (1,000,000 transitions, the
# size its medium-v2 figures are of and the default preset's; the store's 16 envs, seed 0). A
# collection's score averages its complete episodes, and the one each env leaves unfinished at the
# budget is more often a long (good) one: with 16 envs and 20,000 transitions (1,250 steps per env)
# Walker2d's data scored 46.6 where 200,000 scored 63.3. Smaller collections are too noisy for an
# 8-point band: Walker2d's and Ant's episode scores have a standard deviation of ~35 points, so on an
# AMD EPYC 50,000 (4 envs) / 200,000 / 1,000,000 transitions scored Walker2d's data 70.3 / 61.1 / 62.0
# and Ant's 88.7 / 89.1 / 87.2.
DATA_SCORE_TRANSITIONS = 1_000_000
DATA_SCORE_ENVS = 16


def data_score(robot: str, policy_dir: str | None = None, transitions: int = DATA_SCORE_TRANSITIONS,
               n_envs: int = DATA_SCORE_ENVS) -> float:
    """The D4RL-normalized score of the source data a policy collects (sampled actions, seed 0)."""
    from odrl_envs.datasets.collection import collect_source

    data = collect_source(robot, transitions, seed=0, n_envs=n_envs, policy_dir=policy_dir, progress=False)
    return float(data.metadata["normalized_score"])


def policy_table_row(robot: str, policy_dir: str | None = None, data_transitions: int = DATA_SCORE_TRANSITIONS) -> dict:
    """What a shipped policy is worth, measured now: its mean-action score (5 episodes, the
    training evaluation's seeds) and the score of the source data it collects (`data_score`),
    beside D4RL's medium-v2 dataset score."""
    model, info = load_behaviour_policy(robot, policy_dir=policy_dir)
    config = config_from_json(info["config"])
    returns = rollout_returns(model, info["env_id"], 5, seed=10_000 + config.seed)
    n_envs = min(DATA_SCORE_ENVS, max(1, data_transitions // 1_000))
    return {
        "robot": robot,
        "timesteps": info.get("total_timesteps", info["timesteps"]),
        "selected_by": "data" if config.eval_actions == "stochastic" else "deterministic",
        "deterministic_return": float(returns.mean()),
        "deterministic_score": float(normalized_score(info["env_id"], returns.mean())),
        "data_score": data_score(robot, policy_dir, data_transitions, n_envs),
        "d4rl_medium_score": D4RL_MEDIUM_SCORES[robot],
    }


def format_policy_table(rows: list[dict]) -> str:
    """The README's markdown table of behaviour policies."""
    lines = ["| robot | SAC steps | selected by | deterministic return | normalized | source data, normalized "
             "| D4RL medium-v2 data |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['robot']} | {r['timesteps']:,} | {r['selected_by']} | {r['deterministic_return']:,.0f} "
                     f"| {r['deterministic_score']:.1f} | {r['data_score']:.1f} | {r['d4rl_medium_score']:.1f} |")
    return "\n".join(lines)
