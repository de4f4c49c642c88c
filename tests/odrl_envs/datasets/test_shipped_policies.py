"""The medium behaviour policies shipped inside the package: complete, intact, medium, reproducible."""

from __future__ import annotations

import csv
import hashlib
import json
import os

import numpy as np
import pytest
import torch
from helpers import REPO

from odrl_envs.datasets import behaviour as B
from odrl_envs.datasets import shipped as S
from odrl_envs.envs import ROBOTS
from odrl_envs.evaluation import rollout_returns
from odrl_envs.scores import normalized_score


def _info(robot: str) -> dict:
    with open(os.path.join(S.POLICY_DIR, robot, S.INFO_FILE), encoding="utf-8") as f:
        return json.load(f)


def test_every_robot_ships_a_policy():
    assert S.shipped_robots() == list(ROBOTS)


@pytest.mark.parametrize("robot", ROBOTS)
def test_shipped_policy_record_matches_weights_and_log(robot):
    info = _info(robot)
    weights = os.path.join(S.POLICY_DIR, robot, S.WEIGHTS_FILE)
    assert info["sha256"] == S.file_sha256(weights)
    assert info["command"] == B.behaviour_command(S.config_from_json(info["config"]))
    assert info["command"].startswith(f"python -m odrl_envs.collect behaviour --robot {robot} --seed 0")
    band = info["config"]["band_low"], info["config"]["band_high"]
    assert band[0] <= info["eval_normalized_score"] <= band[1]
    mean = float(np.mean(info["eval_returns"]))
    assert info["eval_normalized_score"] == pytest.approx(float(normalized_score(info["env_id"], mean)))
    with open(os.path.join(S.POLICY_DIR, robot, S.LOG_FILE), newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    row = next(r for r in rows if int(float(r["timesteps"])) == info["timesteps"])
    assert float(row["eval_return_mean"]) == pytest.approx(mean)
    assert float(row["eval_normalized_score"]) == pytest.approx(info["eval_normalized_score"])


# The shipped policies' evaluations were recorded on an Intel AVX-512 CPU (AMX). A MuJoCo episode is
# chaotic: where torch's kernels round the policy's matmuls differently, after a few hundred steps
# it is another episode. That is a property of the kernels torch picks, which follow the CPU's
# vendor as well as its instruction set: an AVX2-only AMD EPYC and an AVX-512 AMD EPYC measured the
# same episodes (HalfCheetah 4,658.6 against the recorded 4,692.6, Walker2d 2,174.0 against 4,523.7).
# Each family of rounding is told apart by a fingerprint (a policy's deterministic actions on 32
# fixed observations, one at a time as in an episode, hashed), and held to its own recorded returns.
ISA = torch.backends.cpu.get_cpu_capability()


def _cpu_vendor() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            return next((line.split(":", 1)[1].strip() for line in f if line.startswith("vendor_id")), "")
    except OSError:
        return ""


def _fingerprint(model) -> str:
    obs = np.random.default_rng(0).standard_normal((32, model.observation_space.shape[0])).astype(np.float32)
    actions = np.stack([model.predict(o, deterministic=True)[0] for o in obs])
    return hashlib.sha256(np.ascontiguousarray(actions).tobytes()).hexdigest()[:16]


# AMD EPYC (AVX2 and AVX-512): fingerprint, first evaluation episode's return (seed 10,000)
AMD_REPLAYS = {"HalfCheetah": ("0915acd6899903d4", 4658.633724056135), "Hopper": ("8f66b02f9c5873aa", 1156.37750080599),
               "Walker2d": ("499adc7b4f47bd28", 2173.9596114679607), "Ant": ("c4e0785e0c5609ff", 4226.984004304688)}
AMD_HALFCHEETAH_EVAL_MEAN = 4711.836054867572  # its 5 recorded evaluation seeds' mean return there
RECORDED = _cpu_vendor() == "GenuineIntel" and ISA == "AVX512"
# Hopper's policy (selected by its data) was trained and recorded on the AVX-512 AMD EPYC: its
# recording is its AMD replay, and no Intel recording exists.
RECORDED_ON_AMD = {"Hopper"}


def _family(robot: str, model) -> str:
    """'recorded' (the recording's kernels), 'amd' (the AMD family above) or 'other'."""
    if _fingerprint(model) == AMD_REPLAYS[robot][0]:
        return "amd"
    return "recorded" if RECORDED and robot not in RECORDED_ON_AMD else "other"


def test_policies_recorded_on_amd_replay_their_recording_there():
    for robot in RECORDED_ON_AMD:
        assert AMD_REPLAYS[robot][1] == _info(robot)["eval_returns"][0]


@pytest.mark.parametrize("robot", ROBOTS)
def test_shipped_policy_reproduces_its_first_recorded_evaluation(robot):
    # Same seed as the training-time evaluation (10_000 + seed): the loaded weights must act
    # exactly as the evaluated ones did (on the instruction set they were recorded on; on another,
    # exactly as themselves: the same episode twice).
    # Sampled-action evaluations are seeded per episode too, so they replay as well.
    info = _info(robot)
    model, _ = S.load_behaviour_policy(robot)
    config = S.config_from_json(info["config"])

    def first_episode() -> float:
        return float(rollout_returns(model, info["env_id"], episodes=1, seed=10_000 + config.seed,
                                     deterministic=config.eval_actions == "deterministic")[0])

    ret = first_episode()
    family = _family(robot, model)
    if family == "recorded":
        assert ret == pytest.approx(info["eval_returns"][0], rel=1e-4)
    elif family == "amd":
        assert ret == pytest.approx(AMD_REPLAYS[robot][1], rel=1e-9)
    else:
        assert first_episode() == ret


@pytest.mark.slow  # 1,000,000 transitions per robot: 1-3 minutes each on a 2-core AVX2 CPU (`pytest -m slow`)
@pytest.mark.parametrize("robot", ROBOTS)
def test_shipped_policy_source_data_score_like_d4rl_medium(robot):
    # The data themselves (sampled actions, complete episodes), not a deterministic evaluation,
    # must lie within the tolerance of D4RL's medium-v2 dataset of the robot.
    # At D4RL's size, as its figures are (B.DATA_SCORE_TRANSITIONS): smaller samples are too noisy
    # for the band (on an AMD EPYC 50,000 transitions scored Walker2d's data 70.3, 1,000,000 62.0).
    score = B.data_score(robot)
    assert abs(score - S.D4RL_MEDIUM_SCORES[robot]) <= S.D4RL_MEDIUM_TOLERANCE, (robot, score)


def test_the_cli_scores_policies_on_the_data_the_band_is_checked_on():
    from odrl_envs import collect
    from odrl_envs.datasets.collection import DEFAULT_SOURCE_ENVS

    assert collect.build_parser().parse_args(["policies"]).transitions == B.DATA_SCORE_TRANSITIONS == 1_000_000
    assert B.DATA_SCORE_ENVS == DEFAULT_SOURCE_ENVS  # the store's source files: the data the results are made on


def test_policy_table_row_remeasures_the_recorded_mean_action_score():
    # HalfCheetah's policy was selected by its mean-action score over these very seeds: the table
    # command must measure the same episodes again (with the recording's kernels; with the AMD
    # family's, their mean there; elsewhere the mean of those seeds' episodes here), and format them
    # as the README shows.
    info = _info("HalfCheetah")
    row = B.policy_table_row("HalfCheetah", data_transitions=2_000)
    assert row["selected_by"] == "deterministic" and row["timesteps"] == info["timesteps"]
    model, _ = S.load_behaviour_policy("HalfCheetah")
    family = _family("HalfCheetah", model)
    if family == "recorded":
        expected = float(np.mean(info["eval_returns"]))
    elif family == "amd":
        expected = AMD_HALFCHEETAH_EVAL_MEAN
    else:
        expected = float(rollout_returns(model, info["env_id"], 5, seed=10_000 + S.config_from_json(info["config"]).seed).mean())
    assert row["deterministic_return"] == pytest.approx(expected, rel=1e-9)
    assert row["deterministic_score"] == pytest.approx(float(normalized_score(info["env_id"], expected)), rel=1e-9)
    table = B.format_policy_table([row]).splitlines()
    assert len(table) == 3 and table[2].startswith(f"| HalfCheetah | {info['timesteps']:,} | deterministic |")


def _shipped_tasks(quality: str) -> list[str]:
    folder = os.path.join(S.POLICY_DIR, S.TARGET_POLICY_FOLDERS[quality])
    return sorted(os.listdir(folder)) if os.path.isdir(folder) else []


TARGET_POLICIES = [(quality, task) for quality in S.TARGET_POLICY_FOLDERS for task in _shipped_tasks(quality)]


def test_target_world_policies_ship_for_the_tasks_whose_fine_tuned_data_miss_the_medium_band():
    # HalfCheetah-friction-0.1's 15,000-step fine-tune scores 8.5 and Hopper-gravity-0.5's 16.8,
    # below the band [25.3, 41.3], HalfCheetah-gravity-2.0's 45.4 and HalfCheetah-gravity-0.5's 49.6
    # above it (2,000 steps from the source policy: 37.8; 120,000 from scratch: 39.6); the store's
    # other tasks keep the fine-tune
    assert _shipped_tasks("medium") == ["HalfCheetah-friction-0.1", "HalfCheetah-gravity-0.5", "HalfCheetah-gravity-2.0",
                                        "Hopper-gravity-0.5"]
    # one expert: Hopper-kinematic-footjnt-easy, where the source policy's data score 80 (8,000
    # transitions) and a short target-world SAC reaches the expert band
    assert _shipped_tasks("expert") == ["Hopper-kinematic-footjnt-easy"]


@pytest.mark.parametrize("quality, task", TARGET_POLICIES)
def test_shipped_target_world_policy_record_matches_weights_world_and_band(quality, task):
    path = S.shipped_target_policy(task, quality)
    assert path == os.path.join(S.POLICY_DIR, S.TARGET_POLICY_FOLDERS[quality], task)
    with open(os.path.join(path, S.INFO_FILE), encoding="utf-8") as f:
        info = json.load(f)
    config = S.config_from_json(info["config"])
    assert info["env_id"] == config.world == task and info["sha256"] == S.file_sha256(os.path.join(path, S.WEIGHTS_FILE))
    assert config.target_quality == quality and [config.band_low, config.band_high] == S.target_quality_band(quality)
    # the CLI's target config of that quality (at its own evaluation interval and step cap, both CLI
    # flags), trained from scratch or warm-started from the robot's shipped source policy
    matching = {"medium": S.BehaviourConfig.matching_target_medium, "expert": S.BehaviourConfig.matching_target_expert}
    cli = matching[quality](task, eval_every=config.eval_every, max_timesteps=config.max_timesteps)
    if config.init_sha256 is None:
        assert config == cli and info.get("warm_start") is None
    else:
        assert config == B.warm_start_config(cli, os.path.join(S.POLICY_DIR, config.robot))
        assert info["warm_start"]["sha256"] == config.init_sha256
    assert info["command"] == B.behaviour_command(config)
    assert config.band_low <= info["eval_normalized_score"] <= config.band_high
    assert info["eval_normalized_score"] == pytest.approx(float(normalized_score(task, float(np.mean(info["eval_returns"])))))
    assert len(info["eval_returns"]) == config.eval_episodes == 30


def test_every_shipped_policy_file_is_installed_with_the_package():
    # setup.cfg's package_data globs (setuptools: `*` stays inside one folder) must take every file
    # under policies/, or an installed copy lacks the policies the store collects with
    import configparser
    import glob

    cfg = configparser.ConfigParser()
    cfg.read(os.path.join(REPO, "setup.cfg"))
    root = os.path.dirname(S.POLICY_DIR)
    globbed = {os.path.relpath(f, root) for pattern in cfg["options.package_data"]["odrl_envs.datasets"].split(",")
               for f in glob.glob(os.path.join(root, pattern.strip()))}
    on_disk = {os.path.relpath(os.path.join(d, f), root) for d, _, files in os.walk(S.POLICY_DIR) for f in files}
    assert on_disk and on_disk == globbed
