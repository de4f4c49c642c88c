"""Crafted run directories and run records, as a careless user or a hostile neighbour on a shared
machine would leave them: symlinked or hard-linked locks, outputs that leave the run, a symlinked
eval/, concurrent evaluations, an unwritable --out, Ctrl-C, a full disk, and the modes of what a
run writes under a umask.

The agent, its episodes and the training stages are stand-ins (the files and locks around them are
what is tried here), so every case runs in a fraction of a second.
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import threading

import pytest
import torch

import evaluate as evaluate_cli
import train as train_cli
from cedge_agent import checkpoints
from cedge_agent.experiments import runs
from cedge_agent.experiments.pipeline import Pipeline
from odrl_envs import atomic
from odrl_envs.datasets import write_dataset
from odrl_envs.evaluation import EvaluationResult

TASK = "HalfCheetah-gravity-0.5"
UNWRITABLE = "/proc/cedge-not-writable"  # nothing can be created under /proc, even by root


# --------------------------------------------------------------------------------------------
# builders


def make_run(root, name="run", agent="iql/policy.zip"):
    """A run directory whose record says its IQL agent is trained, at ``agent``."""
    run = root / name
    (run / "iql").mkdir(parents=True)
    (run / "iql" / "policy.zip").write_bytes(b"PK stand-in")
    record = {"spec": {"task": TASK, "method": "iql", "data": "source+target", "guidance": "all", "preset": "smoke",
                       "seed": 0},
              "label": "iql", "config": {}, "config_sha256": "0" * 64,
              "stages": {"data": {"status": "done", "outputs": {}},
                         "iql": {"status": "done", "outputs": {"agent": agent, "kind": "sb3"}}}}
    (run / "run.json").write_text(json.dumps(record))
    return run


def result_of(task, seeds, episodes):
    return EvaluationResult(task=task, seeds=list(seeds), episodes_per_seed=episodes, deterministic=True,
                            returns=[[1.0] * episodes for _ in seeds], lengths=[[1000] * episodes for _ in seeds],
                            normalized_scores=[[5.0] * episodes for _ in seeds], wall_time_s=0.1)


class StandIn:
    closed = False

    def close(self):
        self.closed = True


@pytest.fixture
def stand_in_agent(monkeypatch):
    """evaluate.py with a stand-in agent and episodes; ``calls`` records every agent loaded."""
    calls = {"loaded": [], "episodes": None}

    def load_agent(path, device="cpu", processes=1):
        calls["loaded"].append(path)
        return StandIn()

    def episodes(agent, task, episodes, seeds, **kw):
        if calls["episodes"] is not None:
            calls["episodes"]()
        return result_of(task, seeds, episodes)

    monkeypatch.setattr(evaluate_cli, "load_agent", load_agent)
    monkeypatch.setattr(evaluate_cli, "check_agent_fits", lambda *a, **k: None)
    monkeypatch.setattr(evaluate_cli, "evaluate", episodes)
    return calls


@pytest.fixture
def stand_in_stages(monkeypatch):
    """train.py --method iql whose stages are stand-ins writing what the real ones write, where they do."""
    ran = []

    def data(self):
        ran.append("data")
        return {}, False

    def iql(self):
        ran.append("iql")
        atomic.atomic_write_bytes(self.path("iql", "policy.zip"), b"PK stand-in")
        return {"agent": self.path("iql", "policy.zip"), "kind": "sb3"}, False

    def evaluation(self):
        ran.append("evaluate")
        json_path, csv_path = result_of(self.spec.task, [0], 1).save(self.path("eval"))
        return {"results": json_path, "csv": csv_path, "mean_score": 5.0, "mean_return": 1.0}, False

    monkeypatch.setattr(Pipeline, "stage_data", data)
    monkeypatch.setattr(Pipeline, "stage_iql", iql)
    monkeypatch.setattr(Pipeline, "stage_evaluate", evaluation)
    return ran


def train_argv(run_dir, prior_cache):
    return ["--task", TASK, "--method", "iql", "--preset", "smoke", "--run-dir", str(run_dir),
            "--prior-cache", str(prior_cache)]


def eval_argv(run, out=None):
    return ["--run", str(run), "--episodes", "1", "--seeds", "0", *(["--out", str(out)] if out else [])]


# --------------------------------------------------------------------------------------------
# the lock file


def test_a_symlinked_lock_is_refused_and_the_file_it_points_to_kept(tmp_path):
    run = make_run(tmp_path)
    victim = tmp_path / "thesis.tex"
    victim.write_text("years of work")
    (run / ".lock").symlink_to(victim)
    with pytest.raises(OSError, match=r"lock file .*\.lock is a symbolic link .*remove the link"):
        with runs.exclusive_run(str(run)):
            pass
    with pytest.raises(OSError, match="is a symbolic link"):
        with runs.shared_run(str(run)):
            pass
    assert victim.read_text() == "years of work"


def test_train_refuses_a_symlinked_lock_before_any_stage(tmp_path, stand_in_stages, capsys):
    run = tmp_path / "run"
    run.mkdir()
    victim = tmp_path / "notes.txt"
    victim.write_text("keep")
    (run / ".lock").symlink_to(victim)
    assert train_cli.main(train_argv(run, tmp_path / "priors")) == 2
    err = capsys.readouterr().err
    assert "is a symbolic link" in err and err.count("\n") == 1
    assert victim.read_text() == "keep" and stand_in_stages == []


def test_a_lock_hard_linked_to_another_file_is_refused_and_that_file_kept(tmp_path):
    run = make_run(tmp_path)
    victim = tmp_path / "results.csv"
    victim.write_text("a,b\n1,2\n")
    os.link(victim, run / ".lock")
    with pytest.raises(OSError, match="hard links"):
        with runs.exclusive_run(str(run)):
            pass
    assert victim.read_text() == "a,b\n1,2\n"


@pytest.mark.parametrize("kind", ["fifo", "directory"])
def test_a_lock_that_is_not_a_regular_file_is_refused_at_once(tmp_path, kind):
    run = make_run(tmp_path)
    if kind == "fifo":
        os.mkfifo(run / ".lock")
    else:
        (run / ".lock").mkdir()
    with pytest.raises(OSError, match=r"lock file .*\.lock is not a regular file.*remove it"):
        with runs.exclusive_run(str(run)):
            pass


def test_the_lock_race_names_the_holder_or_hands_the_lock_over(tmp_path):
    run = make_run(tmp_path)
    # a writer between taking the lock and writing its note: the refusal still names it
    fd = os.open(run / ".lock", os.O_RDWR | os.O_CREAT)
    fcntl.flock(fd, fcntl.LOCK_EX)
    timer = threading.Timer(0.2, lambda: os.pwrite(fd, b"train.py iql on X (pid 4242)", 0))
    timer.start()
    with pytest.raises(runs.RunBusyError, match=r"in use by train\.py iql on X \(pid 4242\)"):
        with runs.exclusive_run(str(run)):
            pass
    timer.join()
    os.ftruncate(fd, 0)
    # a writer that lets go just as a second one comes: the second gets the run, not a vague refusal
    timer = threading.Timer(0.2, lambda: fcntl.flock(fd, fcntl.LOCK_UN))
    timer.start()
    with runs.exclusive_run(str(run), "the second"):
        assert (run / ".lock").read_text() == f"the second (pid {os.getpid()})"
    timer.join()
    os.close(fd)
    assert (run / ".lock").read_text() == ""


# --------------------------------------------------------------------------------------------
# paths that leave the run


@pytest.mark.parametrize("agent", ["../elsewhere/policy.zip", "/etc/passwd", "iql/../../policy.zip", "/", ".."])
def test_record_outputs_that_leave_the_run_are_refused(tmp_path, agent):
    run = make_run(tmp_path)
    with pytest.raises(ValueError, match=rf"output 'agent' = {agent!r}.* leads outside the run directory") as info:
        runs.absolute_outputs(str(run), {"agent": agent})
    assert "fresh --run-dir" in str(info.value)
    # the run's own files, and the shared caches a record names by their cache path, still resolve
    assert runs.absolute_outputs(str(run), {"agent": "iql/policy.zip"})["agent"] == str(run / "iql" / "policy.zip")
    shared = {"dir": str(tmp_path / "priors" / "HalfCheetah-x" / "prior"), "cache_path": "HalfCheetah-x/prior"}
    assert runs.absolute_outputs(str(run), shared)["dir"] == shared["dir"]
    assert runs.absolute_outputs(str(run), {"agent": agent}, outside_ok=True)["agent"]


def test_evaluate_refuses_an_agent_outside_the_run_before_loading_it(tmp_path, stand_in_agent, capsys):
    outside = tmp_path / "planted.zip"
    outside.write_bytes(b"PK")
    for agent in ("../planted.zip", str(outside)):
        run = make_run(tmp_path, name=f"run{len(agent)}", agent=agent)
        assert evaluate_cli.main(eval_argv(run, tmp_path / "out")) == 2
        err = capsys.readouterr().err
        assert "output 'agent'" in err and "leads outside the run directory" in err and err.count("\n") == 1
    assert stand_in_agent["loaded"] == []


def test_an_output_through_a_symlinked_folder_out_of_the_run_is_refused(tmp_path, stand_in_agent, capsys):
    run = make_run(tmp_path)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / "policy.zip").write_bytes(b"PK")
    (run / "iql" / "policy.zip").unlink()
    (run / "iql").rmdir()
    (run / "iql").symlink_to(elsewhere, target_is_directory=True)
    assert evaluate_cli.main(eval_argv(run, tmp_path / "out")) == 2
    assert f"leads outside the run directory (to {elsewhere / 'policy.zip'})" in capsys.readouterr().err
    assert stand_in_agent["loaded"] == []


def test_evaluate_refuses_a_symlinked_eval_folder_before_the_agent_loads(tmp_path, stand_in_agent, capsys):
    run = make_run(tmp_path)
    elsewhere = tmp_path / "someone-elses"
    elsewhere.mkdir()
    (run / "eval").symlink_to(elsewhere, target_is_directory=True)
    assert evaluate_cli.main(eval_argv(run)) == 2
    err = capsys.readouterr().err
    assert f"{run / 'eval'} is a symbolic link" in err and err.count("\n") == 1
    assert list(elsewhere.iterdir()) == [] and stand_in_agent["loaded"] == []


def test_train_refuses_a_symlinked_eval_folder_before_any_stage(tmp_path, stand_in_stages, capsys):
    run = tmp_path / "run"
    run.mkdir()
    elsewhere = tmp_path / "someone-elses"
    elsewhere.mkdir()
    (run / "eval").symlink_to(elsewhere, target_is_directory=True)
    assert train_cli.main(train_argv(run, tmp_path / "priors")) == 2
    err = capsys.readouterr().err
    assert f"{run / 'eval'} is a symbolic link" in err and "inside the run directory" in err
    assert list(elsewhere.iterdir()) == [] and stand_in_stages == []
    (run / "eval").unlink()  # the link gone, the same command trains
    assert train_cli.main(train_argv(run, tmp_path / "priors")) == 0
    assert stand_in_stages == ["data", "iql", "evaluate"] and (run / "eval" / "results.json").is_file()


def test_a_link_planted_inside_a_held_run_is_refused_at_the_write(tmp_path):
    run = make_run(tmp_path)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / "run.json").write_text("theirs")
    with runs.exclusive_run(str(run)):
        (run / "planner").symlink_to(elsewhere, target_is_directory=True)  # made while the run is held
        with pytest.raises(OSError, match=r"planner is a symbolic link .* inside"):
            atomic.atomic_write_text(str(run / "planner" / "planner.json"), "{}")
        (run / "run.json").unlink()
        (run / "run.json").symlink_to(elsewhere / "run.json")
        with pytest.raises(OSError, match=r"run\.json is a symbolic link .*remove the link"):
            atomic.atomic_write_text(str(run / "run.json"), "{}")
    assert sorted(p.name for p in elsewhere.iterdir()) == ["run.json"]
    assert (elsewhere / "run.json").read_text() == "theirs"
    assert not [p for p in run.rglob("*.tmp")]


# --------------------------------------------------------------------------------------------
# evaluations beside each other and beside train.py


def test_read_only_evaluations_into_their_own_out_share_the_run(tmp_path, stand_in_agent, capsys):
    run = make_run(tmp_path)
    together = threading.Barrier(3, timeout=10)
    stand_in_agent["episodes"] = together.wait  # all three are evaluating at once, or none finishes
    codes = {}

    def one(i):
        codes[i] = evaluate_cli.main(eval_argv(run, tmp_path / f"out{i}"))

    threads = [threading.Thread(target=one, args=(i,)) for i in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    assert codes == {0: 0, 1: 0, 2: 0}, capsys.readouterr().err
    assert all((tmp_path / f"out{i}" / "results.json").is_file() for i in range(3))
    assert not (run / "eval").exists()  # none wrote into the run
    stand_in_agent["episodes"] = None
    with runs.exclusive_run(str(run), "train.py iql on X"):  # a writer still shuts readers out, naming itself
        assert evaluate_cli.main(eval_argv(run, tmp_path / "out3")) == 2
        assert "in use by train.py iql on X" in capsys.readouterr().err
    with runs.exclusive_run(str(run)):  # and every reader let go
        pass


def test_a_writer_is_refused_while_evaluations_read_and_told_so(tmp_path, stand_in_agent, capsys):
    run = make_run(tmp_path)
    fd = os.open(run / ".lock", os.O_RDWR | os.O_CREAT)
    fcntl.flock(fd, fcntl.LOCK_SH)  # an evaluation into its own --out, in another process
    try:
        with pytest.raises(runs.RunBusyError, match="in use by evaluate.py reading it"):
            with runs.exclusive_run(str(run)):
                pass
        assert evaluate_cli.main(eval_argv(run, tmp_path / "mine")) == 0  # a second reader is welcome
        assert evaluate_cli.main(eval_argv(run)) == 2  # results into the run make it a writer
        assert "in use by evaluate.py reading it" in capsys.readouterr().err
    finally:
        os.close(fd)


# --------------------------------------------------------------------------------------------
# evaluate.py: refused before the agent loads


def test_an_unwritable_out_is_refused_before_the_agent_loads(tmp_path, stand_in_agent, capsys):
    run = make_run(tmp_path)
    model = run / "iql" / "policy.zip"
    for argv in (["--model", str(model), "--task", TASK, "--out", f"{UNWRITABLE}/out"],
                 eval_argv(run, f"{UNWRITABLE}/out")):
        assert evaluate_cli.main(argv) == 2
        err = capsys.readouterr().err
        assert f"--out {UNWRITABLE}/out cannot be written" in err and err.count("\n") == 1
    a_file = tmp_path / "a-file"
    a_file.write_text("x")
    assert evaluate_cli.main(["--model", str(model), "--task", TASK, "--out", str(a_file / "out")]) == 2
    assert "is a file, not a directory" in capsys.readouterr().err
    assert stand_in_agent["loaded"] == [] and not (tmp_path / "out").exists()


def test_results_of_another_evaluation_are_refused_before_the_agent_loads(tmp_path, stand_in_agent, capsys):
    run = make_run(tmp_path)
    result_of(TASK, [0, 1, 2], 10).save(str(tmp_path / "out"))
    assert evaluate_cli.main(eval_argv(run, tmp_path / "out")) == 2
    assert "holds another evaluation" in capsys.readouterr().err
    assert stand_in_agent["loaded"] == []


# --------------------------------------------------------------------------------------------
# Ctrl-C and a full disk: one line, a known exit code, nothing half-written


def test_ctrl_c_ends_train_with_one_line_and_code_130(tmp_path, monkeypatch, capsys):
    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(train_cli, "run_one", interrupted)
    try:
        code = train_cli.main(train_argv(tmp_path / "run", tmp_path / "priors"))
    except KeyboardInterrupt:
        code = "a KeyboardInterrupt traceback"
    assert code == 130
    err = capsys.readouterr().err
    assert err.startswith("train.py: interrupted") and err.count("\n") == 1


def test_ctrl_c_ends_evaluate_with_code_130_leaving_no_results_and_the_run_free(tmp_path, stand_in_agent, capsys):
    run = make_run(tmp_path)

    def interrupted():
        raise KeyboardInterrupt

    stand_in_agent["episodes"] = interrupted
    try:
        code = evaluate_cli.main(eval_argv(run))
    except KeyboardInterrupt:
        code = "a KeyboardInterrupt traceback"
    assert code == 130
    err = capsys.readouterr().err
    assert err.startswith("evaluate.py: interrupted") and err.count("\n") == 1
    assert not (run / "eval" / "results.json").exists() and not list(run.rglob("*.tmp"))
    with runs.exclusive_run(str(run)):
        pass


def _full_disk(monkeypatch):
    """The filesystem as a full disk shows it: no block free."""
    real = os.statvfs

    class Full:
        def __init__(self, st):
            self.f_frsize, self.f_bsize = st.f_frsize, st.f_bsize
            self.f_bavail = self.f_bfree = 0

    monkeypatch.setattr(os, "statvfs", lambda p: Full(real(p)))


def _torch_save_on_a_full_disk(obj, f, *a, **k):
    """torch.save as it fails on a full disk: ENOSPC from a Python file, its own error from a path."""
    if isinstance(f, (str, os.PathLike)):
        with open(f, "wb") as out:
            out.write(b"PK\x03\x04 half a checkpoint")
        raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 576 vs 534")
    f.write(b"PK\x03\x04 half a checkpoint")
    raise OSError(errno.ENOSPC, "No space left on device")


def test_a_full_disk_inside_torch_save_ends_train_with_one_line_and_the_old_checkpoint_kept(tmp_path, monkeypatch,
                                                                                           capsys):
    ckpt = tmp_path / "run" / "iql_ckpt.pt"
    ckpt.parent.mkdir()
    checkpoints.save_training_state(str(ckpt), {"step": 100})
    before = ckpt.read_bytes()

    def one(*a, **k):
        checkpoints.save_training_state(str(ckpt), {"step": 200, "w": torch.zeros(3)})

    monkeypatch.setattr(train_cli, "run_one", one)
    monkeypatch.setattr(torch, "save", _torch_save_on_a_full_disk)
    _full_disk(monkeypatch)
    assert train_cli.main(train_argv(tmp_path / "run", tmp_path / "priors")) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"train.py: error: no space left on device: {ckpt}") and err.count("\n") == 1
    assert "inline_container" not in err
    assert ckpt.read_bytes() == before and sorted(p.name for p in ckpt.parent.iterdir()) == ["iql_ckpt.pt"]


@pytest.mark.parametrize("writer", ["torch.save to a path", "safetensors", "a Python file"])
def test_every_atomic_writer_reports_a_full_disk_naming_the_file(tmp_path, monkeypatch, writer):
    from safetensors import SafetensorError

    path = tmp_path / "artifact"
    path.write_text("the complete previous one")

    def write(tmp):
        if writer == "torch.save to a path":
            _torch_save_on_a_full_disk({}, tmp)
        elif writer == "safetensors":
            raise SafetensorError("Error while serializing: I/O error: No space left on device (os error 28)")
        else:
            with open(tmp, "wb") as f:
                f.write(b"half")
                raise OSError(errno.ENOSPC, "No space left on device")

    _full_disk(monkeypatch)
    with pytest.raises(OSError, match=rf"^no space left on device: {path} ") as info:
        atomic.atomic_write(str(path), write)
    assert info.value.errno == errno.ENOSPC
    assert path.read_text() == "the complete previous one" and [p.name for p in tmp_path.iterdir()] == ["artifact"]
    monkeypatch.undo()  # with space free, a writer's own error is its own, not a full disk
    with pytest.raises(RuntimeError, match="unrelated"):
        atomic.atomic_write(str(path), lambda tmp: (_ for _ in ()).throw(RuntimeError("unrelated")))


def test_a_full_disk_while_evaluate_writes_its_results_is_one_line_naming_the_file(tmp_path, stand_in_agent,
                                                                                   monkeypatch, capsys):
    run = make_run(tmp_path)

    def no_space(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", no_space)  # where a delayed allocation on a full disk fails
    assert evaluate_cli.main(eval_argv(run, tmp_path / "out")) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"evaluate.py: error: no space left on device: {tmp_path / 'out' / 'results.json'}")
    assert err.count("\n") == 1 and not list((tmp_path / "out").iterdir())


# --------------------------------------------------------------------------------------------
# modes: every artifact as open() would make it under the umask, shared caches readable


@pytest.mark.parametrize("umask", [0o022, 0o027], ids=["umask022", "umask027"])
def test_every_artifact_gets_the_mode_the_umask_gives(tmp_path, umask):
    from helpers import rollout_dataset

    mask = os.umask(umask)
    try:
        checkpoints.save_tensors(str(tmp_path / "prior.safetensors"), {"w": torch.ones(3)})
        checkpoints.save_tensors(str(tmp_path / "energies.safetensors"), {"w": torch.ones(2, 2)})
        checkpoints.save_json(str(tmp_path / "prior.json"), {"a": 1})
        checkpoints.save_training_state(str(tmp_path / "prior_ckpt.pt"), {"step": 1, "w": torch.ones(2)})

        def recreate_private(tmp):  # as safetensors' save_file does: a new file, 0600
            os.remove(tmp)
            with open(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600), "w") as f:
                f.write("x")

        atomic.atomic_write(str(tmp_path / "recreated.bin"), recreate_private)
        atomic.atomic_write(str(tmp_path / "chmodded.bin"), lambda tmp: os.chmod(tmp, 0o600))
        write_dataset(str(tmp_path / "target.hdf5"), rollout_dataset("HalfCheetah-source", n_episodes=1, ep_len=5),
                      {"task": "HalfCheetah-source", "kind": "source"})
        result_of(TASK, [0], 1).save(str(tmp_path))
        run = runs.Run(str(tmp_path / "run"), {"task": TASK}, "iql", {"x": 1})
        with runs.exclusive_run(run.dir):
            pass
    finally:
        os.umask(mask)
    files = [p for p in tmp_path.rglob("*") if p.is_file()]
    modes = {str(p.relative_to(tmp_path)): oct(p.stat().st_mode & 0o777) for p in files}
    assert modes == {name: oct(0o666 & ~umask) for name in modes}
    assert {"prior.safetensors", "energies.safetensors", "prior_ckpt.pt", "target.hdf5", "results.csv",
            "run/run.json", "run/config.json", "run/.lock"} <= set(modes)
    assert oct((tmp_path / "run").stat().st_mode & 0o777) == oct(0o777 & ~umask)


def test_a_cached_artifact_outside_the_prior_cache_and_the_run_is_refused(tmp_path):
    from cedge_agent.experiments.pipeline import Pipeline
    from cedge_agent.experiments.presets import RunSpec, resolve_config

    spec = RunSpec(task="HalfCheetah-gravity-0.5", method="cedge-planner", preset="smoke")
    pipe = Pipeline(spec, resolve_config(spec), str(tmp_path / "run"), str(tmp_path / "cache"), progress=False)
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    (outside / "prior.json").write_text("{}")
    pipe.run.record["stages"]["prior"] = {"status": "done", "outputs": {"dir": str(outside),
                                                                        "cache_path": "../elsewhere"}}
    with pytest.raises(ValueError, match="outside the prior cache"):
        pipe.cached_artifact("prior")
