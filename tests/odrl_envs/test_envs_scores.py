"""Reference table and normalized scores."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
from helpers import TEST_DATA

import odrl_envs
from odrl_envs.scores import normalized_score, reference_scores
from odrl_envs.tasks import UnknownTaskError

SPEC_PATH = os.path.join(TEST_DATA, "odrl_mujoco_spec.json")
D4RL = {
    "HalfCheetah": (-280.178953, 12135.0),
    "Hopper": (-20.272305, 3234.3),
    "Walker2d": (1.629008, 4592.3),
    "Ant": (-325.6, 3879.7),
}


def test_table_equals_odrl_for_all_80_targets():
    with open(SPEC_PATH, encoding="utf-8") as f:
        odrl = json.load(f)["reference_scores"]
    assert len(odrl) == 80
    table = reference_scores()
    for odrl_id, ref in odrl.items():
        lo, hi = table[odrl_envs.resolve_task_id(odrl_id)]
        assert (lo, hi) == (ref["min"], ref["max"]), odrl_id


def test_sources_use_d4rl_references():
    for robot, (lo, hi) in D4RL.items():
        assert reference_scores()[f"{robot}-source"] == (lo, hi)
        assert normalized_score(f"{robot}-source", hi) == pytest.approx(100.0)


def test_every_catalogued_task_has_a_score():
    assert set(reference_scores()) == set(odrl_envs.task_ids())


def test_normalized_score_closed_form_and_shapes():
    lo, hi = -280.178953, 9509.15  # halfcheetah-gravity-0.5
    assert normalized_score("halfcheetah-gravity-0.5", lo) == pytest.approx(0.0, abs=1e-12)
    assert normalized_score("HalfCheetah-gravity-0.5", hi) == pytest.approx(100.0)
    j = np.array([[lo, hi], [0.5 * (lo + hi), 0.0]])
    s = normalized_score("HalfCheetah-gravity-0.5", j)
    assert s.shape == (2, 2)
    np.testing.assert_allclose(s, 100 * (j - lo) / (hi - lo))
    assert isinstance(normalized_score("ant-friction-0.5", 100.0), float)


def test_unknown_task_lists_close_ids():
    with pytest.raises(UnknownTaskError, match="hopper-kinematic-legjnt|Hopper-kinematic-legjnt"):
        normalized_score("hopper-kinematic-legjoint-easy", 1.0)
