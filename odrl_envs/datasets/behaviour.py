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
import json
import os
import time

import gymnasium
import numpy as np
import torch
from safetensors.torch import load_file, save_file
from tqdm.auto import tqdm

import odrl_envs  # noqa: F401  (registers the worlds)
from odrl_envs.atomic import atomic_write, atomic_write_json
from odrl_envs.datasets.collection import collect_source, prefill_replay
from odrl_envs.datasets.shipped import (
    D4RL_MEDIUM_SCORES,
    DATA_EVAL_EPISODES,
    DATA_EVAL_EVERY,
    INFO_FILE,
    INIT_INFO_FILE,
    LOG_FIELDS,
    LOG_FILE,
    MIN_EVAL_EVERY,
    WEIGHTS_FILE,
    BehaviourConfig,
    build_sac,
    config_from_json,
    default_export_dir,
    file_sha256,
    load_behaviour_policy,
    load_policy_tensors,
    policy_tensors,
)
from odrl_envs.evaluation import rollout_returns
from odrl_envs.scores import normalized_score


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
    model = build_sac(config, env)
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


# How a policy's data score is measured: the source data at D4RL's size (1,000,000 transitions, the
# size its medium-v2 figures are of and the default preset's; the store's 16 envs, seed 0). Smaller
# collections score low (the episode each env leaves unfinished, more often a long one, is not
# averaged) and are too noisy for an 8-point band.
DATA_SCORE_TRANSITIONS = 1_000_000
DATA_SCORE_ENVS = 16


def data_score(robot: str, policy_dir: str | None = None, transitions: int = DATA_SCORE_TRANSITIONS,
               n_envs: int = DATA_SCORE_ENVS) -> float:
    """The D4RL-normalized score of the source data a policy collects (sampled actions, seed 0)."""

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
