"""train.py --source-data / --target-data: the user's own D4RL and ODRL files, validated against the
task, recorded with their content hash; a file of another robot is refused; a missing store dataset
is built once when two processes need it."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import h5py
import numpy as np
import pytest
from helpers import rollout_dataset

import train
from odrl_envs.datasets import odrl_filename


def _write_layout(path, data, with_next=True, with_timeouts=True):
    with h5py.File(path, "w") as f:
        for k in ("observations", "actions", "rewards", "terminals"):
            f[k] = data[k]
        if with_next:
            f["next_observations"] = data["next_observations"]
        if with_timeouts:
            f["timeouts"] = data["timeouts"]


def test_train_py_on_a_d4rl_file_and_an_odrl_file(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("ODRL_DATA_DIR", str(tmp_path / "store"))
    src = rollout_dataset("HalfCheetah-source", n_episodes=4, ep_len=50, seed=0)
    trg = rollout_dataset("HalfCheetah-gravity-0.5", n_episodes=3, ep_len=50, seed=1)
    d4rl = tmp_path / "halfcheetah-medium-v2.hdf5"
    odrl = tmp_path / odrl_filename("HalfCheetah-gravity-0.5", "medium")
    _write_layout(d4rl, src)
    _write_layout(odrl, trg, with_next=False, with_timeouts=False)
    run = tmp_path / "run"
    argv = ["--task", "HalfCheetah-gravity-0.5", "--method", "iql", "--preset", "smoke", "--run-dir", str(run),
            "--prior-cache", str(tmp_path / "priors"), "--source-data", str(d4rl), "--target-data", str(odrl)]
    assert train.main(argv) == 0
    record = json.load(open(run / "run.json"))
    data = record["stages"]["data"]["outputs"]
    assert data["source"]["file"] == str(d4rl) and data["source"]["n_transitions"] == 200
    assert data["target"]["file"] == str(odrl) and len(data["target"]["content_sha256"]) == 64
    assert record["config"]["data"]["source_path"] == str(d4rl)
    assert not (tmp_path / "store").exists() or not any((tmp_path / "store").rglob("*.hdf5"))  # nothing built
    # a D4RL file of another robot (same 17 / 6 sizes as Walker2d would not be enough: Hopper is 11 / 3)
    hopper = tmp_path / "hopper-medium-v2.hdf5"
    _write_layout(hopper, rollout_dataset("Hopper-source", n_episodes=2, ep_len=20, seed=0))
    argv2 = [a if a != str(d4rl) else str(hopper) for a in argv]
    argv2[argv2.index("--run-dir") + 1] = str(tmp_path / "run2")
    assert train.main(argv2) == 2
    assert "a D4RL file of Hopper (by its name), not of HalfCheetah-source" in capsys.readouterr().err


def test_two_processes_needing_one_missing_dataset_build_it_once(tmp_path):
    script = (
        "import sys\n"
        "from odrl_envs import datasets\n"
        "ds = datasets.load('Hopper-gravity-0.5', kind='target', n_transitions=200, finetune_steps=0, progress=False)\n"
        "print(ds.metadata['content_sha256'])\n"
    )
    env = {**os.environ, "ODRL_DATA_DIR": str(tmp_path)}
    procs = [subprocess.Popen([sys.executable, "-c", script], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True) for _ in range(2)]
    outs = [p.communicate(timeout=300) for p in procs]
    assert all(p.returncode == 0 for p in procs), [o[1][-500:] for o in outs]
    assert outs[0][0].strip() == outs[1][0].strip()
    assert sum("building the target dataset" in err for _, err in outs) == 1
    assert len(list(tmp_path.rglob("*.hdf5"))) == 1


def test_target_qualities_random_medium_expert_on_small_budgets(tmp_path, monkeypatch, capsys):
    from odrl_envs import collect, datasets

    monkeypatch.setenv("ODRL_DATA_DIR", str(tmp_path))
    scores = {}
    for quality, ft in (("random", None), ("medium", 0), ("expert", 300)):
        ds = datasets.load("Hopper-gravity-0.5", kind="target", n_transitions=300, finetune_steps=ft, quality=quality,
                           progress=False)
        assert ds.metadata["quality"] == quality
        scores[quality] = ds.metadata["normalized_score"]
        if quality == "expert":  # 300 steps are no expert: the data say so, and the store tells how to get there
            detail = ds.metadata["quality_detail"]
            assert detail["odrl_expert_band"] == [92.0, 108.0] and "odrl_medium_band" not in detail
            assert detail["in_odrl_expert_band"] is False and detail["normalized_score"] < 92.0
            err = capsys.readouterr().err
            assert f"expert data of Hopper-gravity-0.5 score {detail['normalized_score']:.1f} (after 300 SAC steps" in err
            assert "collect behaviour --task Hopper-gravity-0.5 --select expert" in err
    assert scores["random"] < scores["medium"]  # uniform actions fall at once
    files = sorted(p.name for p in (tmp_path / "target").glob("*.hdf5"))
    assert files == ["Hopper-gravity-0.5_expert_n300_ft300_seed0.hdf5", "Hopper-gravity-0.5_n300_ft0_seed0.hdf5",
                     "Hopper-gravity-0.5_random_n300_ft0_seed0.hdf5"]
    # the CLI and train.py name the same files
    out = tmp_path / "cli.hdf5"
    assert collect.main(["target", "--task", "Hopper-gravity-0.5", "--quality", "random", "--transitions", "300",
                         "--out", str(out)]) == 0
    np.testing.assert_array_equal(datasets.read_dataset(str(out))["actions"],
                                  datasets.load("Hopper-gravity-0.5", kind="target", n_transitions=300,
                                                quality="random")["actions"])
    capsys.readouterr()
    assert train.main(["--task", "Hopper-gravity-0.5", "--method", "iql", "--preset", "smoke", "--target-quality",
                       "random", "--print-config"]) == 0
    assert json.loads(capsys.readouterr().out)["data"]["target_quality"] == "random"


# Walker2d and Ant in the slow suite (14-22 s each on a 2-core AVX2 CPU); Hopper: the test above
@pytest.mark.parametrize("task", ["HalfCheetah-gravity-0.5", pytest.param("Walker2d-friction-2.0", marks=pytest.mark.slow),
                                  pytest.param("Ant-friction-0.5", marks=pytest.mark.slow)])
def test_every_robot_collects_all_three_target_qualities(task, tmp_path, monkeypatch):
    # The three qualities on one task of each other robot (Hopper: the test above), recorded in the
    # metadata with how they were made; uniform actions score below the medium policy (in a mild
    # shift: on Ant-morph-halflegs-easy the unadapted source policy does worse than uniform actions).
    from odrl_envs import datasets

    monkeypatch.setenv("ODRL_DATA_DIR", str(tmp_path))
    scores = {}
    for quality, ft in (("random", None), ("medium", 0), ("expert", 300)):
        ds = datasets.load(task, kind="target", n_transitions=300, finetune_steps=ft, quality=quality, progress=False)
        assert ds.metadata["quality"] == quality and ds.metadata["task"] == task
        assert len(ds["rewards"]) == 300
        scores[quality] = ds.metadata["normalized_score"]
    assert scores["random"] < scores["medium"], scores


def test_target_quality_note_names_what_the_data_miss_and_nothing_when_they_meet_it():
    from odrl_envs.datasets.collection import _target_band
    from odrl_envs.datasets.store import target_quality_note

    def meta(quality, score, world, policy_score=40.0):
        return {"task": "Hopper-gravity-0.5", "quality": quality,
                "behaviour_policy": {"env_id": world, "eval_normalized_score": policy_score},
                "quality_detail": {"finetune_steps": 300_000, "normalized_score": score, **_target_band(quality, score)}}

    for score in (92.0, 100.0, 108.0):
        assert target_quality_note(meta("expert", score, "Hopper-source")) is None
    for score in (91.9, 108.1):
        note = target_quality_note(meta("expert", score, "Hopper-source"))
        assert note.startswith(f"these expert data of Hopper-gravity-0.5 score {score:.1f} (after 300,000 SAC steps")
        assert "outside ODRL's expert band [92.0, 108.0]" in note
        # the store's default expert data come from the policy that command ships: no flags needed
        assert note.endswith("then `python -m odrl_envs.collect target --task Hopper-gravity-0.5 --quality expert` "
                             "collects with it")
    # an expert policy trained there (held to the band on its 30 episodes) is not judged by a few
    # episodes of its data; a target-world policy recorded outside the band is
    assert target_quality_note(meta("expert", 85.0, "Hopper-gravity-0.5", policy_score=96.2)) is None
    assert "outside ODRL's expert band" in target_quality_note(meta("expert", 85.0, "Hopper-gravity-0.5", policy_score=36.0))
    # medium: a fine-tuned source policy is told when its data leave [25.3, 41.3]; a policy trained
    # in the target world (held to the band when it was made) and random data are not
    assert target_quality_note(meta("medium", 30.0, "Hopper-source")) is None
    assert "outside ODRL's medium band [25.3, 41.3]" in target_quality_note(meta("medium", 41.4, "Hopper-source"))
    assert target_quality_note(meta("medium", 50.0, "Hopper-gravity-0.5")) is None
    assert target_quality_note({"task": "Hopper-gravity-0.5", "quality": "random", "normalized_score": 0.5}) is None
