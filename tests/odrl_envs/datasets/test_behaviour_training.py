"""Medium-policy training: checkpoints, resume after a kill, export, weights-only reload."""

import csv
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from odrl_envs.datasets.behaviour import behaviour_command, train_behaviour, warm_start_config
from odrl_envs.datasets.shipped import (
    D4RL_MEDIUM_SCORES,
    POLICY_DIR,
    BehaviourConfig,
    config_from_json,
    load_behaviour_policy,
)
from odrl_envs.evaluation import rollout_returns

CONFIG = dict(robot="Hopper", max_timesteps=600, eval_every=200, eval_episodes=1, learning_starts=100,
              buffer_size=10_000, band_low=0.0, stop_score=35.0)

SCRIPT = """
import sys, torch
torch.set_num_threads(1)
from odrl_envs.datasets.behaviour import train_behaviour
from odrl_envs.datasets.shipped import BehaviourConfig
train_behaviour(BehaviourConfig(**{config}), sys.argv[1], export_dir=sys.argv[2])
"""


def _log_steps(run_dir):
    with open(os.path.join(run_dir, "train_log.csv")) as f:
        return [int(float(r["timesteps"])) for r in csv.DictReader(f)]


def test_killed_training_resumes_from_its_checkpoint_and_exports(tmp_path):
    run_dir, export_dir = str(tmp_path / "run"), str(tmp_path / "export")
    proc = subprocess.Popen([sys.executable, "-c", SCRIPT.format(config=repr(CONFIG)), run_dir, export_dir],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 180
        while time.time() < deadline and not os.path.exists(os.path.join(run_dir, "checkpoint.pt")):
            assert proc.poll() is None, "training ended before its first checkpoint"
            time.sleep(0.1)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    finally:
        if proc.poll() is None:
            proc.kill()
    stopped_at = _log_steps(run_dir)
    assert stopped_at and stopped_at[-1] < 600
    torch.set_num_threads(1)
    record = train_behaviour(BehaviourConfig(**CONFIG), run_dir, export_dir=export_dir)
    steps = _log_steps(run_dir)
    # one row per evaluation, continuing where the killed run stopped (no restart from 0)
    assert steps == list(range(200, 601, 200))
    assert steps[: len(stopped_at)] == stopped_at
    with open(os.path.join(run_dir, "train_log.csv")) as f:  # the rewritten rows keep integer timesteps
        assert [line.split(",")[0] for line in f.read().splitlines()[1:]] == [str(s) for s in steps]
    with open(os.path.join(export_dir, "info.json")) as f:
        info = json.load(f)
    assert info == json.loads(json.dumps(record)) and info["timesteps"] in steps
    try:  # TensorBoard mirrors the evaluations (and SB3's SAC scalars), no duplicates after the resume
        from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    except ImportError:
        EventAccumulator = None
    if EventAccumulator is not None:
        acc = EventAccumulator(os.path.join(run_dir, "tb", "eval"))
        acc.Reload()
        assert [e.step for e in acc.Scalars("behaviour/eval_normalized_score")] == steps
        assert any(name.startswith("behaviour_sac") for name in os.listdir(os.path.join(run_dir, "tb")))
    model, _ = load_behaviour_policy("Hopper", policy_dir=export_dir)
    obs = np.zeros(11, np.float32)
    a, _ = model.predict(obs, deterministic=True)
    assert a.shape == (3,) and np.all(np.abs(a) <= 1)


def test_a_run_directory_of_another_config_is_refused(tmp_path):
    run_dir = str(tmp_path / "run")
    os.makedirs(run_dir)
    with open(os.path.join(run_dir, "config.json"), "w") as f:
        json.dump({**BehaviourConfig(**CONFIG).__dict__, "seed": 7, "net_arch": [256, 256]}, f)
    with pytest.raises(ValueError, match="another config"):
        train_behaviour(BehaviourConfig(**CONFIG), run_dir)


def test_data_matching_config_scores_sampled_actions_in_the_d4rl_band():
    config = BehaviourConfig.matching_d4rl("Walker2d", seed=3)
    assert config.eval_actions == "stochastic" and config.seed == 3 and config.eval_episodes == 30
    assert (config.band_low, config.stop_score, config.band_high) == pytest.approx((54.1, 62.1, 70.1))
    assert BehaviourConfig.matching_d4rl("Ant").stop_score == D4RL_MEDIUM_SCORES["Ant"] == 80.3
    assert BehaviourConfig.matching_d4rl("Ant", net_arch=[64, 64]) == BehaviourConfig.matching_d4rl(
        "Ant", net_arch=(64, 64))
    with pytest.raises(ValueError, match="eval_actions 'greedy'"):
        BehaviourConfig(robot="Hopper", eval_actions="greedy")


def test_a_config_record_from_before_a_new_field_loads_with_its_default():
    record = json.loads(json.dumps(BehaviourConfig(robot="Hopper", seed=2).__dict__))
    del record["eval_actions"]
    assert config_from_json(record) == BehaviourConfig(robot="Hopper", seed=2)
    with pytest.raises(ValueError, match="unknown fields \\['colour'\\]"):
        config_from_json({**record, "colour": "red"})


def test_a_sampled_action_training_records_evaluations_its_export_replays(tmp_path):
    # The recorded score is of sampled actions (what a dataset holds), seeded per episode:
    # the exported policy replays the recorded returns exactly, and differs from its mean action.
    config = BehaviourConfig(**{**CONFIG, "max_timesteps": 200, "eval_every": 200, "eval_episodes": 2,
                                "band_low": -100.0, "eval_actions": "stochastic"})
    torch.set_num_threads(1)
    record = train_behaviour(config, str(tmp_path / "run"), export_dir=str(tmp_path / "export"))
    model, info = load_behaviour_policy("Hopper", policy_dir=str(tmp_path / "export"))
    assert info["config"]["eval_actions"] == "stochastic" and info["command"].endswith("# not a CLI config: see config")
    sampled = rollout_returns(model, "Hopper-source", 2, seed=10_000, deterministic=False)
    np.testing.assert_allclose(sampled, record["eval_returns"], rtol=1e-6)
    torch.manual_seed(0)
    expected_next = torch.rand(3)
    torch.manual_seed(0)
    rollout_returns(model, "Hopper-source", 1, seed=10_000, deterministic=False)
    assert torch.equal(torch.rand(3), expected_next)  # the caller's generator is untouched
    mean_action = rollout_returns(model, "Hopper-source", 2, seed=10_000)
    assert not np.allclose(mean_action, sampled)


def test_the_recorded_command_names_the_cli_selection_that_trains_the_config():
    base = "python -m odrl_envs.collect behaviour --robot Walker2d --seed 1"
    assert behaviour_command(BehaviourConfig(robot="Walker2d", seed=1)) == base
    assert behaviour_command(BehaviourConfig.matching_d4rl("Walker2d", seed=1)) == base + " --select data"
    assert behaviour_command(BehaviourConfig.matching_d4rl("Walker2d", seed=1, max_timesteps=500_000)) == (
        base + " --max-timesteps 500000 --select data")
    assert behaviour_command(BehaviourConfig.matching_d4rl("Walker2d", seed=1, eval_episodes=10)) == (
        base + " --eval-episodes 10 --select data")
    assert behaviour_command(BehaviourConfig.matching_target_medium("HalfCheetah-gravity-2.0", seed=1, eval_every=2_000)) == (
        "python -m odrl_envs.collect behaviour --task HalfCheetah-gravity-2.0 --seed 1 --eval-every 2000 --select data")
    from odrl_envs import collect

    parsed = collect.build_parser().parse_args(["behaviour", "--task", "HalfCheetah-gravity-2.0", "--select", "data",
                                                "--eval-every", "2000"])
    assert parsed.eval_every == 2000
    for flag in ("--eval-episodes", "--eval-every"):
        with pytest.raises(ValueError, match="--eval-episodes and --eval-every set the evaluations of --select data"):
            collect._behaviour(collect.build_parser().parse_args(["behaviour", "--robot", "Hopper", flag, "300"]))
    with pytest.raises(SystemExit):  # below the CLI's floor of 100 steps
        collect.build_parser().parse_args(["behaviour", "--robot", "Hopper", "--select", "data", "--eval-every", "5"])


def test_a_warm_start_begins_from_the_given_weights_and_refuses_other_ones(tmp_path):
    # learning rate 0: the actor cannot move, so the run's first evaluation must be the shipped
    # Hopper policy's own recorded mean-action episode (same seed), and the export its weights.
    shipped = os.path.join(POLICY_DIR, "Hopper")
    with open(os.path.join(shipped, "info.json")) as f:
        shipped_info = json.load(f)
    config = warm_start_config(BehaviourConfig(**{**CONFIG, "max_timesteps": 200, "eval_every": 200,
                                                   "learning_rate": 0.0, "band_high": 100.0}), shipped)
    assert config.init_timesteps == shipped_info["timesteps"] and len(config.init_sha256) == 64
    assert behaviour_command(config) == (
        "python -m odrl_envs.collect behaviour --robot Hopper --seed 0 --max-timesteps 200 --init-from POLICY_DIR"
        "  # not a CLI config: see config")
    warm_cli = warm_start_config(BehaviourConfig.matching_d4rl("Hopper"), shipped)
    assert behaviour_command(warm_cli) == (
        "python -m odrl_envs.collect behaviour --robot Hopper --seed 0 --init-from POLICY_DIR --select data  # POLICY_DIR: "
        f"the policy with sha256 {warm_cli.init_sha256} ({shipped_info['timesteps']} steps)")
    with pytest.raises(ValueError, match="pass their policy directory"):
        train_behaviour(config, str(tmp_path / "no_init"))
    with pytest.raises(ValueError, match="not the policy this run starts from"):
        train_behaviour(config, str(tmp_path / "wrong_init"), init_dir=os.path.join(POLICY_DIR, "Walker2d"))
    with pytest.raises(ValueError, match="a policy of 'Walker2d', not 'Hopper'"):
        warm_start_config(config, os.path.join(POLICY_DIR, "Walker2d"))
    torch.set_num_threads(1)
    record = train_behaviour(config, str(tmp_path / "run"), export_dir=str(tmp_path / "export"), init_dir=shipped)
    # the warm start's own weights are evaluated first; in the band, they stop the run at once
    assert record["timesteps"] == 0 and record["total_timesteps"] == shipped_info["timesteps"]
    # (against the shipped policy's own first episode here: exact replay of the recorded one holds on
    # its instruction set only, tests/odrl_envs/datasets/test_shipped_policies.py)
    shipped_model, _ = load_behaviour_policy("Hopper")
    first = rollout_returns(shipped_model, shipped_info["env_id"], episodes=1, seed=10_000 + config.seed,
                            deterministic=config.eval_actions == "deterministic")[0]
    assert record["eval_returns"][0] == pytest.approx(first, rel=1e-9)
    assert record["warm_start"] == shipped_info  # the chain of policies travels with the export


def test_a_target_medium_config_trains_in_the_target_world_to_a_third_of_its_expert_return():
    config = BehaviourConfig.matching_target_medium("halfcheetah-friction-0.1", seed=2)
    # ODRL's spelling resolves; the robot comes from the task; the band is 100/3 +- the source tolerance
    assert (config.world, config.robot, config.env_id, config.seed) == (
        "HalfCheetah-friction-0.1", "HalfCheetah", "HalfCheetah-friction-0.1", 2)
    assert config.eval_actions == "stochastic" and config.eval_episodes == 30
    assert (config.band_low, config.stop_score, config.band_high) == pytest.approx((100 / 3 - 8, 100 / 3, 100 / 3 + 8))
    assert BehaviourConfig(robot="Hopper").env_id == "Hopper-source"
    with pytest.raises(ValueError, match="not a target task of Hopper"):
        BehaviourConfig(robot="Hopper", world="Walker2d-gravity-0.5")
    with pytest.raises(ValueError, match="not a target task of Hopper"):
        BehaviourConfig(robot="Hopper", world="Hopper-source")
    assert behaviour_command(config) == (
        "python -m odrl_envs.collect behaviour --task HalfCheetah-friction-0.1 --seed 2 --select data")
    assert behaviour_command(BehaviourConfig(**{**config.__dict__, "batch_size": 64})).endswith("# not a CLI config: see config")
    # evaluations closer than the CLI allows are not a CLI config either
    assert behaviour_command(BehaviourConfig(**{**config.__dict__, "eval_every": 5})).endswith("# not a CLI config: see config")
    # a record written before target worlds existed is a source policy
    record = json.loads(json.dumps(BehaviourConfig(robot="Hopper").__dict__))
    del record["world"]
    assert config_from_json(record).env_id == "Hopper-source"


def test_a_target_expert_config_trains_toward_the_expert_return_and_says_so_when_it_falls_short(tmp_path):
    from odrl_envs import collect
    from odrl_envs.datasets.shipped import default_export_dir

    config = BehaviourConfig.matching_target_expert("Hopper-gravity-0.5", seed=3)
    assert (config.band_low, config.stop_score, config.band_high) == (92.0, 100.0, 108.0)
    assert (config.world, config.eval_actions, config.eval_episodes, config.seed) == ("Hopper-gravity-0.5", "stochastic", 30, 3)
    assert [c.target_quality for c in (config, BehaviourConfig.matching_target_medium("Hopper-gravity-0.5"),
                                       BehaviourConfig.matching_d4rl("Hopper"))] == ["expert", "medium", None]
    assert behaviour_command(config) == "python -m odrl_envs.collect behaviour --task Hopper-gravity-0.5 --seed 3 --select expert"
    # its own place: a medium target-world policy of the same task ships in targets/
    assert default_export_dir(config) == os.path.join(POLICY_DIR, "experts", "Hopper-gravity-0.5")
    parsed = collect.build_parser().parse_args(["behaviour", "--task", "Hopper-gravity-0.5", "--select", "expert", "--seed", "3"])
    assert BehaviourConfig.matching_target_expert(parsed.task, seed=parsed.seed, max_timesteps=parsed.max_timesteps) == config
    # a few hundred steps are no expert: the run ends naming the band it missed and its log
    short = BehaviourConfig.matching_target_expert("Hopper-gravity-0.5", max_timesteps=200, eval_every=200, eval_episodes=1,
                                                   learning_starts=100)
    torch.set_num_threads(1)
    with pytest.raises(RuntimeError, match=r"Hopper-gravity-0.5: no evaluation reached the expert band \[92.0, 108.0\]"):
        train_behaviour(short, str(tmp_path / "run"), export_dir=str(tmp_path / "export"))
    assert not os.path.exists(tmp_path / "export")


@pytest.mark.parametrize("argv, message", [
    (["behaviour", "--robot", "Hopper", "--task", "Hopper-gravity-0.5", "--select", "data"], "not both"),
    (["behaviour"], "name either --robot"),
    (["behaviour", "--task", "Hopper-gravity-0.5"], "selected by its data's score; add --select data"),
    (["behaviour", "--robot", "Hopper", "--select", "expert"], "name its world with --task T"),
])
def test_the_behaviour_cli_refuses_an_unclear_world(argv, message):
    from odrl_envs import collect

    with pytest.raises(ValueError, match=message):
        collect._behaviour(collect.build_parser().parse_args(argv))


def test_a_target_world_policy_is_scored_there_and_its_data_carry_its_quality(tmp_path):
    # Trained (briefly) in Hopper-gravity-0.5: the recorded sampled-action returns replay in that
    # world, not in the source world, and target data collected with it as it is (no fine-tuning)
    # name it and its band's quality.
    from odrl_envs.datasets.collection import collect_target

    config = BehaviourConfig(**{**CONFIG, "max_timesteps": 200, "eval_every": 200, "eval_episodes": 2,
                                "band_low": -100.0, "band_high": 100.0, "eval_actions": "stochastic",
                                "world": "Hopper-gravity-0.5"})
    torch.set_num_threads(1)
    export = str(tmp_path / "export")
    record = train_behaviour(config, str(tmp_path / "run"), export_dir=export)
    assert record["env_id"] == "Hopper-gravity-0.5" and record["command"].startswith(
        "python -m odrl_envs.collect behaviour --task Hopper-gravity-0.5")
    model, info = load_behaviour_policy("Hopper", policy_dir=export)
    there = rollout_returns(model, "Hopper-gravity-0.5", 2, seed=10_000, deterministic=False)
    np.testing.assert_allclose(there, record["eval_returns"], rtol=1e-6)
    assert not np.allclose(rollout_returns(model, "Hopper-source", 2, seed=10_000, deterministic=False), there)
    data = collect_target("Hopper-gravity-0.5", 1_000, finetune_steps=0, policy_dir=export, progress=False)
    meta = data.metadata
    assert meta["quality"] == "medium" and meta["finetune_steps"] == 0
    assert meta["behaviour_policy"]["env_id"] == "Hopper-gravity-0.5"
    assert meta["behaviour_policy"]["eval_normalized_score"] == record["eval_normalized_score"]
    # the same policy collected as expert data from the CLI (`--policy-dir --finetune-steps 0`): the
    # same episodes, labelled with the quality asked for and its band
    from odrl_envs import collect
    from odrl_envs.datasets import read_dataset

    out = tmp_path / "expert.hdf5"
    assert collect.main(["target", "--task", "Hopper-gravity-0.5", "--quality", "expert", "--transitions", "1000",
                         "--policy-dir", export, "--finetune-steps", "0", "--out", str(out)]) == 0
    expert = read_dataset(str(out))
    np.testing.assert_array_equal(expert["actions"], data["actions"])
    assert expert.metadata["quality"] == "expert" and expert.metadata["behaviour_policy"]["env_id"] == "Hopper-gravity-0.5"
    assert expert.metadata["quality_detail"]["odrl_expert_band"] == [92.0, 108.0]
