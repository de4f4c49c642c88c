"""One-line errors, never tracebacks, for the places a user's environment goes wrong; checked before
minutes of work are spent."""

from __future__ import annotations

import json
import os

import gymnasium
import pytest

import evaluate
import train
from odrl_envs import collect
from odrl_envs.evaluation import EvaluationResult

# Under /proc nothing can be created, even by root (CI runs as root, so chmod proves nothing).
UNWRITABLE = "/proc/cedge-not-writable"
TASK = "HalfCheetah-gravity-0.5"


def _smoke(*extra):
    return ["--task", TASK, "--method", "iql", "--preset", "smoke", *extra]


def test_run_directory_that_is_a_file_or_unwritable(tmp_path, capsys):
    a_file = tmp_path / "f"
    a_file.write_text("x")
    assert train.main(_smoke("--run-dir", str(a_file), "--prior-cache", str(tmp_path / "p"))) == 2
    assert "is a file" in capsys.readouterr().err
    assert train.main(_smoke("--run-dir", f"{UNWRITABLE}/run", "--prior-cache", str(tmp_path / "p"))) == 2
    assert "cannot be written" in capsys.readouterr().err
    assert train.main(_smoke("--run-dir", str(tmp_path / "r"), "--prior-cache", f"{UNWRITABLE}/priors")) == 2
    assert "the prior cache" in capsys.readouterr().err


def test_unwritable_data_directory_is_refused_before_collecting(tmp_path, monkeypatch):
    from odrl_envs import datasets

    monkeypatch.setenv("ODRL_DATA_DIR", UNWRITABLE)
    with pytest.raises(OSError, match="the data directory .* cannot be written"):
        datasets.load("HalfCheetah-gravity-0.5", kind="target", n_transitions=100, finetune_steps=0)


def test_damaged_run_record_and_results_file(tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    (run / "run.json").write_text("{not json")
    assert evaluate.main(["--run", str(run)]) == 2
    assert "run.json: not valid JSON" in capsys.readouterr().err
    (run / "run.json").write_text(json.dumps({"spec": {}}))
    assert evaluate.main(["--run", str(run)]) == 2
    assert "not a run record" in capsys.readouterr().err
    # a report over runs where one results file is damaged: the others are reported, that one named
    good = tmp_path / "runs" / "good"
    EvaluationResult(task=TASK, seeds=[0], episodes_per_seed=1, deterministic=True, returns=[[1.0]], lengths=[[1000]],
                     normalized_scores=[[5.0]], wall_time_s=1.0).save(str(good / "eval"))
    (good / "run.json").write_text(json.dumps({"label": "m", "spec": {"preset": "cpu"}, "stages": {}}))
    bad = tmp_path / "runs" / "bad" / "eval"
    bad.mkdir(parents=True)
    (bad / "results.json").write_text('{"task": ')
    assert evaluate.main(["report", str(tmp_path / "runs"), "--out", str(tmp_path / "rep")]) == 0
    captured = capsys.readouterr()
    assert f"skipping {bad / 'results.json'}" in captured.err and f"| {TASK} |" in captured.out


def test_evaluate_out_onto_a_file(tmp_path, capsys):
    target = tmp_path / "results.txt"
    target.write_text("keep me")
    assert evaluate.main(["--model", str(tmp_path / "none.zip"), "--task", TASK, "--out", str(target)]) == 2
    assert "is a file" in capsys.readouterr().err
    assert target.read_text() == "keep me"


@pytest.mark.parametrize("argv, words", [
    (["source", "--robot", "HalfCheetah", "--transitions", "0"], "--transitions"),
    (["source", "--robot", "HalfCheetah", "--seed", "-1"], "--seed"),
    (["source", "--robot", "HalfCheetah", "--n-envs", "0"], "--n-envs"),
    (["source", "--robot", "HalfCheetah", "--workers", "0"], "--workers"),
    (["target", "--task", TASK, "--finetune-steps", "-5"], "--finetune-steps"),
    (["behaviour", "--robot", "Hopper", "--threads", "0"], "--threads"),
])
def test_collect_refuses_bad_numbers(argv, words, capsys):
    with pytest.raises(SystemExit) as info:
        collect.main(argv)
    assert info.value.code == 2 and words in capsys.readouterr().err


def test_collect_refuses_bad_tasks_and_outputs_in_one_line(tmp_path, capsys):
    assert collect.main(["target", "--task", "HalfCheetah-gravity-0.7", "--transitions", "10"]) == 2
    assert "unknown task" in capsys.readouterr().err
    assert collect.main(["target", "--task", "HalfCheetah-source", "--transitions", "10"]) == 2
    assert "is a source world" in capsys.readouterr().err
    assert collect.main(["target", "--task", TASK, "--transitions", "10", "--out", str(tmp_path)]) == 2
    assert "is a directory" in capsys.readouterr().err
    existing = tmp_path / "d.hdf5"
    existing.write_text("x")
    assert collect.main(["target", "--task", TASK, "--transitions", "10", "--out", str(existing)]) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert collect.main(["source", "--robot", "Hopper", "--transitions", "10", "--out", f"{UNWRITABLE}/s.hdf5"]) == 2
    assert "cannot be written" in capsys.readouterr().err


def test_unwritable_xml_cache_falls_back_to_a_private_temporary_one(monkeypatch):
    monkeypatch.setenv("ODRL_ENVS_CACHE", UNWRITABLE)
    with pytest.warns(UserWarning, match="is not writable"):
        env = gymnasium.make("Hopper-kinematic-footjnt-hard")
    env.reset(seed=0)
    env.step(env.action_space.sample())
    assert not env.unwrapped.fullpath.startswith(UNWRITABLE) and os.path.exists(env.unwrapped.fullpath)
    env.close()


def test_evaluate_processes_applies_to_planners_only(tmp_path, capsys):
    model = tmp_path / "policy.zip"
    model.write_bytes(b"PK")  # refused for --processes before the file is read
    assert evaluate.main(["--model", str(model), "--task", TASK, "--processes", "2", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "--processes 2 splits a CEDGE planner's decisions" in err and "leave --processes at 1" in err
    assert not (tmp_path / "o").exists()
