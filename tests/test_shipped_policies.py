"""The medium behaviour policies shipped inside the package: complete, intact, medium, reproducible."""

from __future__ import annotations

import csv
import json
import os

import numpy as np
import pytest

from odrl_envs.datasets import behaviour as B
from odrl_envs.envs import ROBOTS
from odrl_envs.evaluation import deterministic_returns
from odrl_envs.scores import normalized_score


def _info(robot: str) -> dict:
    with open(os.path.join(B.POLICY_DIR, robot, B.INFO_FILE), encoding="utf-8") as f:
        return json.load(f)


def test_every_robot_ships_a_policy():
    assert B.shipped_robots() == list(ROBOTS)


@pytest.mark.parametrize("robot", ROBOTS)
def test_shipped_policy_record_matches_weights_and_log(robot):
    info = _info(robot)
    weights = os.path.join(B.POLICY_DIR, robot, B.WEIGHTS_FILE)
    assert info["sha256"] == B.file_sha256(weights)
    assert info["command"] == f"python -m odrl_envs.collect behaviour --robot {robot} --seed 0"
    band = info["config"]["band_low"], info["config"]["band_high"]
    assert band[0] <= info["eval_normalized_score"] <= band[1]
    mean = float(np.mean(info["eval_returns"]))
    assert info["eval_normalized_score"] == pytest.approx(float(normalized_score(info["env_id"], mean)))
    with open(os.path.join(B.POLICY_DIR, robot, B.LOG_FILE), newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    row = next(r for r in rows if int(float(r["timesteps"])) == info["timesteps"])
    assert float(row["eval_return_mean"]) == pytest.approx(mean)
    assert float(row["eval_normalized_score"]) == pytest.approx(info["eval_normalized_score"])


@pytest.mark.parametrize("robot", ROBOTS)
def test_shipped_policy_reproduces_its_first_recorded_evaluation(robot):
    # Same seed as the training-time evaluation (10_000 + seed): the loaded weights must act
    # exactly as the evaluated ones did.
    info = _info(robot)
    model, _ = B.load_behaviour_policy(robot)
    returns = deterministic_returns(model, info["env_id"], episodes=1, seed=10_000 + info["config"]["seed"])
    assert returns[0] == pytest.approx(info["eval_returns"][0], rel=1e-4)
