"""End-to-end runs of train.py / evaluate.py at the smoke preset."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
from helpers import REPO

sys.path.insert(0, REPO)

import evaluate as evaluate_cli  # noqa: E402
import train as train_cli  # noqa: E402

TASK = "HalfCheetah-gravity-0.5"


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    """A data store and a runs directory shared by this module's runs (data are built once)."""
    root = tmp_path_factory.mktemp("pipeline")
    old_env = os.environ.get("ODRL_DATA_DIR")
    old_threads = torch.get_num_threads()
    os.environ["ODRL_DATA_DIR"] = str(root / "data")
    torch.set_num_threads(1)
    yield root
    torch.set_num_threads(old_threads)
    if old_env is None:
        os.environ.pop("ODRL_DATA_DIR", None)
    else:
        os.environ["ODRL_DATA_DIR"] = old_env


def _train(workspace, method, *extra, task=TASK, run_name=None):
    run_dir = workspace / "runs" / task / (run_name or method)
    argv = ["--task", task, "--method", method, "--preset", "smoke", "--run-dir", str(run_dir),
            "--prior-cache", str(workspace / "runs" / "priors"), *extra]
    assert train_cli.main(argv) == 0
    with open(run_dir / "run.json") as f:
        return run_dir, json.load(f)


@pytest.mark.parametrize("method", ["cedge-planner", "cedge-policy", "diffuser", "iql"])
def test_every_method_trains_every_stage_and_evaluates(workspace, method):
    run_dir, record = _train(workspace, method)
    expected = {
        "cedge-planner": ["data", "prior", "energies", "planner", "evaluate"],
        "diffuser": ["data", "prior", "energies", "planner", "evaluate"],
        "cedge-policy": ["data", "prior", "energies", "reward", "synthetic", "iql", "evaluate"],
        "iql": ["data", "iql", "evaluate"],
    }[method]
    assert list(record["stages"]) == expected
    assert all(s["status"] == "done" for s in record["stages"].values())
    with open(run_dir / "eval" / "results.json") as f:
        results = json.load(f)
    assert results["task"] == TASK
    scores = [s for seed in results["normalized_scores"] for s in seed]
    assert scores and all(math.isfinite(s) for s in scores)
    assert (run_dir / "config.json").exists()
    if method == "cedge-policy":
        quality = record["synthetic_quality"]
        assert all(math.isfinite(v) for v in quality.values() if isinstance(v, float))
    if method == "diffuser":
        # Diffuser's prior is trained on source + target: a different cache entry than CEDGE's.
        assert "source_target" in record["stages"]["prior"]["outputs"]["dir"]


@pytest.mark.parametrize("start_states", ["target", "source+target"])
def test_synthetic_segments_start_at_the_chosen_datas_states(workspace, start_states):
    from cedge_agent.experiments.pipeline import _load_datasets
    from cedge_agent.experiments.presets import RunSpec, resolve_config
    from odrl_envs.datasets.hdf5io import read_dataset

    run_dir, record = _train(workspace, "cedge-policy", "--no-eval", "--set", f"synthetic.start_states={start_states}",
                             run_name=f"policy-start-{start_states.replace('+', '_')}")
    syn = read_dataset(str(run_dir / record["stages"]["synthetic"]["outputs"]["path"]))  # relative to the run
    h = syn.metadata["stats"]["horizon"]
    firsts = np.asarray(syn["observations"])[:: h - 1]  # HalfCheetah never terminates: H - 1 transitions per segment
    spec = RunSpec(task=TASK, method="cedge-policy", preset="smoke")
    source, target = _load_datasets(spec, resolve_config(spec))

    def nearest(pool):
        return np.abs(firsts[:, None] - np.asarray(pool["observations"])[None]).max(-1).min(1)

    in_target, in_source = nearest(target) < 1e-4, nearest(source) < 1e-4
    assert (in_target | in_source).all()
    if start_states == "target":
        assert in_target.all()
    else:  # the smoke preset's source data outnumber its target data 3 to 1
        assert in_source.any() and in_target.any()  # both pools drawn from (deterministic: seed 0)


def test_downstream_with_source_trains_iql_on_synthetic_source_and_target(workspace):
    from cedge_agent.experiments.pipeline import _load_datasets
    from cedge_agent.experiments.presets import RunSpec, resolve_config
    from cedge_agent.learners.offline_rl import dataset_fingerprint
    from odrl_envs.datasets.hdf5io import read_dataset

    run_dir, record = _train(workspace, "cedge-policy", "--no-eval", "--set", "synthetic.downstream=synthetic+source+target",
                             run_name="policy-downstream-source")
    syn = read_dataset(str(run_dir / record["stages"]["synthetic"]["outputs"]["path"]))
    spec = RunSpec(task=TASK, method="cedge-policy", preset="smoke")
    source, target = _load_datasets(spec, resolve_config(spec))
    with open(run_dir / "iql" / "config.json") as f:
        meta = json.load(f)
    assert meta["dataset_names"] == ["synthetic", "source", "target"]
    assert meta["dataset_sizes"] == [len(d["observations"]) for d in (syn, source, target)]
    assert meta["data_sha256"] == dataset_fingerprint([syn, source, target])
    assert meta["batch_sizes"] == [resolve_config(spec).iql.batch_size] * 3
    assert record["label"].endswith("+source")


def test_a_smaller_synthetic_batch_reaches_iql_and_marks_the_label(workspace):
    from cedge_agent.experiments.presets import RunSpec, resolve_config, run_label

    spec = RunSpec(task=TASK, method="cedge-policy", preset="smoke")
    rows = resolve_config(spec).iql.batch_size // 4
    run_dir, record = _train(workspace, "cedge-policy", "--no-eval", "--set", f"synthetic.synthetic_batch={rows}",
                             run_name="policy-synthetic-batch")
    with open(run_dir / "iql" / "config.json") as f:
        meta = json.load(f)
    assert meta["dataset_names"] == ["synthetic", "target"]
    assert meta["batch_sizes"] == [rows, resolve_config(spec).iql.batch_size]
    assert record["label"].endswith(f"+syn{rows}")
    # the default and an explicit iql.batch_size are the paper's equal batches: no mark
    assert run_label(spec, resolve_config(spec, [f"synthetic.synthetic_batch={rows * 4}"])) == run_label(spec, resolve_config(spec))
    with pytest.raises(ValueError, match="synthetic_batch"):
        resolve_config(spec, ["synthetic.synthetic_batch=-1"])


def test_a_source_target_prior_for_cedge_is_diffusers_cache_entry_and_marks_the_label(workspace):
    from cedge_agent.experiments.pipeline import run_identity
    from cedge_agent.experiments.presets import RunSpec, resolve_config, run_label

    _, diffuser = _train(workspace, "diffuser", "--no-eval", run_name="diffuser-for-prior")
    _, planner = _train(workspace, "cedge-planner", "--no-eval", "--set", "prior_data=source+target",
                        run_name="planner-st-prior")
    # the same prior config on the same two datasets: one cached prior, trained once
    assert planner["stages"]["prior"]["outputs"]["dir"] == diffuser["stages"]["prior"]["outputs"]["dir"]
    assert "source_target" in planner["stages"]["prior"]["outputs"]["dir"]
    assert planner["stages"]["prior"]["reused"] is True
    assert planner["label"] == "cedge-planner+st-prior"
    spec = RunSpec(task=TASK, method="cedge-planner", preset="smoke")
    default = resolve_config(spec)
    assert default.prior_data == "source" and "prior_data" not in default.to_dict()  # old records keep their hashes
    st = resolve_config(spec, ["prior_data=source+target"])
    assert run_identity("cedge-planner", st.to_dict()) != run_identity("cedge-planner", default.to_dict())
    assert run_label(RunSpec(task=TASK, method="diffuser", preset="smoke"), st) == "diffuser"  # always on both
    with pytest.raises(ValueError, match="prior_data must be one of 'source', 'source\\+target'"):
        resolve_config(spec, ["prior_data=target"])


def test_a_planner_ranked_by_a_target_critic_trains_iql_on_the_target_data_and_marks_the_label(workspace, capsys):
    from cedge_agent.experiments.pipeline import load_agent, run_identity
    from cedge_agent.experiments.presets import RunSpec, resolve_config
    from cedge_agent.learners.iql import IQL

    run_dir, record = _train(workspace, "cedge-planner", "--no-eval", "--set", "planner_rank=critic",
                             "iql.max_steps=40", run_name="planner-critic")
    assert record["label"] == "cedge-planner+critic"
    trained = IQL.load(str(run_dir / "critic" / "iql_final.pt"))
    assert trained.step == 40 and not (run_dir / "critic" / "policy.zip").exists()
    agent = load_agent(str(run_dir / "planner"))
    torch.testing.assert_close(agent.critic.q.weights[0], trained.q.weights[0])
    assert agent.predict(np.zeros(17, np.float32), deterministic=True)[0].shape == (6,)
    # the critic's IQL settings are the run's only where it ranks by the critic
    spec = RunSpec(task=TASK, method="cedge-planner", preset="smoke")
    default, critic = resolve_config(spec), resolve_config(spec, ["planner_rank=critic"])
    assert "planner_rank" not in default.to_dict()  # old records keep their hashes
    assert "iql" in run_identity("cedge-planner", critic.to_dict()) and "iql" not in run_identity("cedge-planner", default.to_dict())
    argv = ["--task", TASK, "--method", "cedge-planner", "--preset", "smoke", "--run-dir", str(run_dir),
            "--prior-cache", str(workspace / "runs" / "priors"), "--no-eval", "--set", "planner_rank=critic"]
    assert train_cli.main([*argv, "iql.max_steps=41"]) == 2
    with pytest.raises(ValueError, match="planner_rank must be one of 'return', 'critic'"):
        resolve_config(spec, ["planner_rank=q"])


def test_the_cpu_preset_gives_halfcheetah_and_hopper_16_synthetic_rows_and_walker2d_the_papers_equal_batches():
    from cedge_agent.experiments.presets import RunSpec, resolve_config, run_label

    cheetah = RunSpec(task="HalfCheetah-gravity-2.0", method="cedge-policy", preset="cpu")
    cfg = resolve_config(cheetah)
    assert cfg.synthetic.synthetic_batch == 16 and cfg.iql.batch_size == 256
    assert run_label(cheetah, cfg) == "cedge-policy+dyn+data-starts+syn16"
    assert cheetah.default_run_dir("runs", run_label(cheetah, cfg)).endswith("cedge-policy_dyn_data-starts_syn16-cpu-seed0")
    # the paper's equal batches stay one override away, and unmarked
    paper_share = resolve_config(cheetah, ["synthetic.synthetic_batch=0"])
    assert run_label(cheetah, paper_share) == "cedge-policy+dyn+data-starts"
    hopper = RunSpec(task="Hopper-gravity-0.5", method="cedge-policy", preset="cpu")
    assert resolve_config(hopper).synthetic.synthetic_batch == 16
    assert run_label(hopper, resolve_config(hopper)) == "cedge-policy+dyn+data-starts+syn16"
    walker = RunSpec(task="Walker2d-gravity-0.5", method="cedge-policy", preset="cpu")  # not measured
    assert resolve_config(walker).synthetic.synthetic_batch == 0
    # other presets keep the paper's
    assert resolve_config(RunSpec(task="HalfCheetah-gravity-2.0", method="cedge-policy", preset="quickstart")).synthetic.synthetic_batch == 0


def test_quickstart_runs_the_policy_beside_the_planner_on_shared_energies(workspace, capsys):
    runs, cache = workspace / "qs-runs", workspace / "qs-priors"
    argv = ["--quickstart", "--preset", "smoke", "--threads", "2", "--runs-root", str(runs), "--prior-cache", str(cache)]
    assert train_cli.main(argv) == 0
    out = capsys.readouterr().out
    planner_dir, policy_dir = (runs / TASK / f"{m}-smoke-seed0" for m in ("cedge-planner", "cedge-policy"))
    assert f"its output: {policy_dir}.log" in out
    records = []
    for d in (planner_dir, policy_dir):
        with open(d / "run.json") as f:
            records.append(json.load(f))
        assert all(s["status"] == "done" for s in records[-1]["stages"].values())
        assert f"{records[-1]['label']:<16} {TASK}: normalized score" in out
    assert records[1]["stages"]["prior"]["reused"] is True  # trained once, before the second process started
    energies = [r["stages"]["energies"] for r in records]
    assert sorted(e["reused"] for e in energies) == [False, True]  # one process trained them, the other waited
    assert energies[0]["outputs"]["dir"] == energies[1]["outputs"]["dir"]
    assert "[synthetic] done" in (policy_dir.parent / f"{policy_dir.name}.log").read_text()


def test_rerun_skips_completed_stages(workspace, capsys):
    run_dir, first = _train(workspace, "iql", run_name="iql-rerun")
    capsys.readouterr()
    _, second = _train(workspace, "iql", run_name="iql-rerun")
    out = capsys.readouterr().out
    assert out.count("done earlier, skipped") == len(first["stages"])
    assert second["stages"] == first["stages"]


def test_second_target_of_the_same_robot_reuses_the_prior(workspace):
    _, first = _train(workspace, "cedge-planner", "--no-eval", run_name="planner-a")
    _, second = _train(workspace, "cedge-planner", "--no-eval", task="HalfCheetah-friction-0.5", run_name="planner-b")
    p1, p2 = first["stages"]["prior"], second["stages"]["prior"]
    assert p2["reused"] is True
    assert p2["outputs"]["dir"] == p1["outputs"]["dir"]
    assert p2["outputs"]["content_hash"] == p1["outputs"]["content_hash"]
    # the energies are per target: trained anew, against the same prior
    assert second["stages"]["energies"]["reused"] is False
    # ... and shared by every method on that target
    _, third = _train(workspace, "cedge-policy", "--no-eval", task="HalfCheetah-friction-0.5", run_name="policy-b")
    assert third["stages"]["energies"]["reused"] is True
    assert third["stages"]["energies"]["outputs"]["dir"] == second["stages"]["energies"]["outputs"]["dir"]


def test_killed_run_resumes_the_interrupted_stage(workspace, tmp_path):
    sets = ["cedge.prior.steps=600", "cedge.prior.ckpt_every=10", "cedge.prior.log_every=10"]
    args = [sys.executable, os.path.join(REPO, "train.py"), "--task", TASK, "--method", "cedge-planner",
            "--preset", "smoke", "--threads", "1", "--no-eval", "--run-dir", str(tmp_path / "run"),
            "--prior-cache", str(tmp_path / "priors"), "--set", *sets]
    env = {**os.environ, "ODRL_DATA_DIR": os.environ["ODRL_DATA_DIR"]}
    proc = subprocess.Popen(args, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 240
        ckpts = []
        while time.time() < deadline and proc.poll() is None:
            ckpts = [os.path.join(r, f) for r, _, fs in os.walk(tmp_path / "priors") for f in fs if f == "prior_ckpt.pt"]
            if ckpts:
                time.sleep(0.5)
                break
            time.sleep(0.1)
        assert ckpts, "the prior never wrote a checkpoint"
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    finally:
        if proc.poll() is None:
            proc.kill()
    with open(tmp_path / "run" / "run.json") as f:
        assert json.load(f)["stages"]["prior"]["status"] == "running"
    rerun = subprocess.run(args, env=env, capture_output=True, text=True, timeout=600)
    assert rerun.returncode == 0, rerun.stderr[-2000:]
    assert "[prior] resuming from its checkpoint at step" in rerun.stdout
    step = int(rerun.stdout.split("[prior] resuming from its checkpoint at step")[1].split("/")[0])
    assert 0 < step < 600
    with open(tmp_path / "run" / "run.json") as f:
        record = json.load(f)
    assert all(s["status"] == "done" for s in record["stages"].values())


def test_evaluate_cli_and_report(workspace, capsys):
    run_dir = workspace / "runs" / TASK / "iql"
    if not (run_dir / "run.json").exists():
        _train(workspace, "iql")
    out_dir = workspace / "reeval"
    assert evaluate_cli.main(["--run", str(run_dir), "--episodes", "1", "--seeds", "0", "1", "--n-envs", "1",
                              "--out", str(out_dir)]) == 0
    with open(out_dir / "results.json") as f:
        results = json.load(f)
    assert results["seeds"] == [0, 1] and len(results["returns"]) == 2
    assert evaluate_cli.main(["report", str(workspace / "runs"), "--out", str(workspace / "report")]) == 0
    md = open(workspace / "report" / "report.md").read()
    assert f"| {TASK} |" in md and "iql[source+target] (smoke)" in md
    assert (workspace / "report" / "report.png").stat().st_size > 1000


def test_bad_input_fails_clearly_and_overwrites_nothing(workspace, capsys):
    assert train_cli.main(["--task", "HalfCheetah-gravity-0.7", "--method", "iql", "--preset", "smoke"]) == 2
    assert "HalfCheetah-gravity-0.5" in capsys.readouterr().err  # names close valid ids
    run_dir = workspace / "runs" / TASK / "iql-guarded"
    _train(workspace, "iql", run_name="iql-guarded")
    before = (run_dir / "run.json").read_bytes()
    code = train_cli.main(["--task", TASK, "--method", "iql", "--preset", "smoke", "--run-dir", str(run_dir),
                           "--set", "iql.max_steps=61"])
    assert code == 2 and "holds another run" in capsys.readouterr().err
    assert (run_dir / "run.json").read_bytes() == before
    if not torch.cuda.is_available():
        code = train_cli.main(["--task", TASK, "--method", "iql", "--preset", "smoke", "--device", "cuda",
                               "--run-dir", str(workspace / "cuda-run")])
        assert code == 2 and "CUDA is not available" in capsys.readouterr().err
        assert not (workspace / "cuda-run").exists()
    with pytest.raises(SystemExit):
        train_cli.main(["--task", TASK, "--method", "nope"])
    code = train_cli.main(["--task", TASK, "--method", "iql", "--preset", "smoke", "--set", "iql.nonexistent=1",
                           "--run-dir", str(workspace / "bad-override")])
    assert code == 2 and "has no field 'nonexistent'" in capsys.readouterr().err


def test_diffuser_guides_by_a_return_to_go_value_in_diffusers_form():
    from cedge_agent.experiments.presets import RunSpec, resolve_config

    for task, scale, stop in (("HalfCheetah-gravity-0.5", 0.001, 4), ("Hopper-gravity-0.5", 0.1, 2)):
        config = resolve_config(RunSpec(task=task, method="diffuser", preset="cpu"))
        g = config.cedge.guidance
        assert (g.use_domain, g.use_return, g.use_policy) == (False, True, False)
        assert (g.form, g.guidance_scale, g.stop_grad_steps, g.guidance_clip, g.temperature) == ("mean", scale, stop, None, 1.0)
        assert config.cedge.energy.return_target == "rtg"
    cedge = resolve_config(RunSpec(task="HalfCheetah-gravity-0.5", method="cedge-planner", preset="cpu")).cedge.guidance
    assert cedge.use_domain and cedge.use_return and cedge.use_policy


def test_a_busy_run_directory_refuses_a_second_writer(workspace, capsys):
    from cedge_agent.experiments.runs import exclusive_run

    run_dir, record = _train(workspace, "iql", run_name="iql-busy")
    before = (run_dir / "run.json").read_bytes()
    with exclusive_run(str(run_dir), "a test holding it"):
        argv = ["--task", TASK, "--method", "iql", "--preset", "smoke", "--run-dir", str(run_dir),
                "--prior-cache", str(workspace / "runs" / "priors")]
        assert train_cli.main(argv) == 2
        assert "in use by a test holding it" in capsys.readouterr().err
        assert evaluate_cli.main(["--run", str(run_dir), "--episodes", "1", "--seeds", "0", "--n-envs", "1"]) == 2
        assert "in use by" in capsys.readouterr().err
    assert (run_dir / "run.json").read_bytes() == before
    assert train_cli.main(argv) == 0  # free again


def test_cross_task_evaluation_never_overwrites_the_runs_own_results(workspace, capsys):
    run_dir = workspace / "runs" / TASK / "iql"
    if not (run_dir / "run.json").exists():
        _train(workspace, "iql")
    own = (run_dir / "eval" / "results.json").read_bytes()
    other = "HalfCheetah-friction-0.5"
    assert evaluate_cli.main(["--run", str(run_dir), "--task", other, "--episodes", "1", "--seeds", "0"]) == 2
    assert "--cross-task" in capsys.readouterr().err
    # a Walker2d world has HalfCheetah's 17 / 6 sizes: the recorded task refuses it all the same
    zip_path = run_dir / "iql" / "policy.zip"
    assert evaluate_cli.main(["--model", str(zip_path), "--task", "Walker2d-gravity-0.5", "--episodes", "1",
                              "--seeds", "0"]) == 2
    assert "trained for HalfCheetah-gravity-0.5" in capsys.readouterr().err
    assert evaluate_cli.main(["--run", str(run_dir), "--task", other, "--cross-task", "--episodes", "1",
                              "--seeds", "0", "--n-envs", "1"]) == 0
    assert (run_dir / "eval" / "results.json").read_bytes() == own
    with open(run_dir / f"eval-{other}" / "results.json") as f:
        assert json.load(f)["task"] == other
    from cedge_agent.experiments.report import find_results

    tasks = {r["task"] for r in find_results(str(run_dir))}
    assert tasks == {TASK, other}  # each result filed under the task it was measured on


def test_train_py_keeps_an_evaluate_py_evaluation_in_the_runs_eval_and_evaluate_py_reruns_its_own(workspace, capsys):
    run_dir, _ = _train(workspace, "iql", "--no-eval", run_name="iql-eval-kept")
    cut = ["--episodes", "1", "--n-envs", "1", "--max-episode-steps", "25", "--out", str(run_dir / "eval")]
    assert evaluate_cli.main(["--run", str(run_dir), "--seeds", "5", *cut]) == 0  # the smoke preset's cut, seed 5
    kept = (run_dir / "eval" / "results.json").read_bytes()
    argv = ["--task", TASK, "--method", "iql", "--preset", "smoke", "--run-dir", str(run_dir),
            "--prior-cache", str(workspace / "runs" / "priors")]
    assert train_cli.main(argv) == 2  # resumed with its evaluate stage: seed 0 would replace seed 5's episodes
    err = capsys.readouterr().err
    assert "holds another evaluation" in err and "seeds [5]" in err and "--no-eval" in err
    assert (run_dir / "eval" / "results.json").read_bytes() == kept
    (run_dir / "eval").rename(run_dir / "eval_seed5")  # as the error says: moved away, then resumed
    assert train_cli.main(argv) == 0
    own = json.loads((run_dir / "eval" / "results.json").read_bytes())
    assert own["seeds"] == [0] and own["extra"]["max_episode_steps"] == 25
    assert json.loads((run_dir / "eval_seed5" / "results.json").read_bytes())["seeds"] == [5]
    assert evaluate_cli.main(["--run", str(run_dir), "--seeds", "0", *cut]) == 0  # the stage's own evaluation: a rerun


def test_a_moved_run_reads_its_own_artifacts(workspace, tmp_path):
    import shutil

    src = workspace / "runs" / TASK / "iql-moved"
    _train(workspace, "iql", run_name="iql-moved")
    dst = tmp_path / "elsewhere"
    shutil.move(str(src), str(dst))
    with open(dst / "run.json") as f:
        outputs = json.load(f)["stages"]["iql"]["outputs"]
    assert outputs["agent"] == os.path.join("iql", "policy.zip")  # relative to the run
    # a one-episode evaluation in place of the run's own (--overwrite), written into the moved run
    assert evaluate_cli.main(["--run", str(dst), "--episodes", "1", "--seeds", "0", "--n-envs", "1", "--overwrite"]) == 0
    with open(dst / "eval" / "results.json") as f:
        assert json.load(f)["episodes_per_seed"] == 1


def test_a_run_is_identified_by_the_config_sections_its_stages_read(tmp_path):
    """A setting of another method, a section added later, or a field added later at its default do
    not make an existing run "another run"; a setting the run's stages read still does."""
    from cedge_agent.experiments.configs import PipelineConfig
    from cedge_agent.experiments.pipeline import run_identity

    run = tmp_path / "iql"
    base = ["--task", "Hopper-gravity-0.5", "--method", "iql", "--preset", "smoke", "--run-dir", str(run),
            "--prior-cache", str(tmp_path / "p"), "--no-eval", "--set", "iql.max_steps=30"]
    assert train_cli.main(base) == 0
    record = json.loads((run / "run.json").read_text())
    # written by an older version: without the mobody section and without data.target_quality
    del record["config"]["mobody"], record["config"]["data"]["target_quality"]
    record["config_sha256"] = "0" * 64
    (run / "run.json").write_text(json.dumps(record))
    assert train_cli.main(base) == 0  # resumed (every stage skipped)
    assert train_cli.main([*base, "td3bc.max_steps=99"]) == 0  # another method's setting
    assert train_cli.main([*base, "iql.max_steps=31"]) == 2  # its own: refused
    # CEDGE runs too (their config holds tuples, which a record read back holds as lists)
    planner = tmp_path / "planner"
    pbase = ["--task", "Hopper-gravity-0.5", "--method", "cedge-planner", "--preset", "smoke", "--run-dir",
             str(planner), "--prior-cache", str(tmp_path / "p"), "--until", "data"]
    assert train_cli.main(pbase) == 0
    record = json.loads((planner / "run.json").read_text())
    del record["config"]["cedge"]["energy"]["gamma"], record["config"]["td3bc"]
    record["config_sha256"] = "0" * 64
    (planner / "run.json").write_text(json.dumps(record))
    assert train_cli.main([*pbase, "--set", "iql.max_steps=7"]) == 0
    assert train_cli.main([*pbase, "--set", "cedge.prior.steps=7"]) == 2
    defaults = PipelineConfig().to_dict()
    assert set(run_identity("iql", defaults)) == {"data", "eval", "iql", "iql_reward_normalization"}
    assert set(run_identity("mobody", defaults)) == {"data", "dara", "eval", "mobody"}
    assert run_identity("iql", record["config"], defaults)["data"]["target_quality"] == "medium"


def test_cpu_preset_filters_synthetic_data_per_robot_and_paper_keeps_the_papers_ratios():
    from cedge_agent.experiments.presets import preset_config

    def ratios(preset, task):
        synthetic = preset_config(preset, task).synthetic
        return synthetic.keep_domain, synthetic.keep_return

    assert ratios("cpu", "Hopper-gravity-0.5") == ratios("cpu", "Hopper-friction-2.0") == (1.0, 1.0)
    assert ratios("cpu", "HalfCheetah-gravity-0.5") == ratios("cpu", "Walker2d-gravity-0.5") == (0.1, 0.5)
    assert ratios("paper", "Hopper-gravity-0.5") == (0.1, 0.5)


def test_start_states_mark_the_policys_label_and_run_dir_only():
    from cedge_agent.experiments.presets import RunSpec, resolve_config, run_label

    policy = RunSpec(task="HalfCheetah-gravity-0.5", method="cedge-policy", preset="smoke")
    assert run_label(policy, resolve_config(policy, ["synthetic.start_states=noise"])) == "cedge-policy"
    data = resolve_config(policy, ["synthetic.start_states=source+target"])
    assert run_label(policy, data) == "cedge-policy+data-starts"
    assert policy.default_run_dir("runs", run_label(policy, data)).endswith("cedge-policy_data-starts-smoke-seed0")
    assert run_label(policy, resolve_config(policy, ["synthetic.start_states=target"])) == "cedge-policy+target-starts"
    planner = RunSpec(task="HalfCheetah-gravity-0.5", method="cedge-planner", preset="smoke")
    assert run_label(planner, resolve_config(planner, ["synthetic.start_states=target"])) == "cedge-planner"
    both = resolve_config(policy, ["synthetic.start_states=source+target", "synthetic.downstream=synthetic+source+target"])
    assert run_label(policy, both) == "cedge-policy+data-starts+source"
    assert policy.default_run_dir("runs", run_label(policy, both)).endswith("cedge-policy_data-starts_source-smoke-seed0")
    assert run_label(planner, resolve_config(planner, ["synthetic.downstream=synthetic+source+target"])) == "cedge-planner"
    with pytest.raises(ValueError, match="downstream"):
        resolve_config(policy, ["synthetic.downstream=source"])


def test_the_cpu_preset_plans_over_a_source_target_prior_on_halfcheetah_only_and_policies_keep_the_source_prior():
    from cedge_agent.experiments.presets import RunSpec, resolve_config, run_label

    def prior_data(task, method, guidance="all", preset="cpu", overrides=()):
        return resolve_config(RunSpec(task=task, method=method, guidance=guidance, preset=preset), list(overrides)).prior_data

    # chosen on HalfCheetah's dev tasks; the unguided ablation plans over the same prior as the guided planner
    for task in ("HalfCheetah-gravity-0.5", "HalfCheetah-friction-0.1", "HalfCheetah-gravity-2.0"):
        assert prior_data(task, "cedge-planner") == prior_data(task, "cedge-planner", "none") == "source+target"
        assert prior_data(task, "cedge-policy") == "source"
    for task in ("Hopper-gravity-0.5", "Walker2d-gravity-0.5", "Ant-gravity-0.5"):  # not measured: the paper's
        assert prior_data(task, "cedge-planner") == "source"
    for preset in ("paper", "quickstart", "smoke"):  # only the cpu preset departs from the paper's prior
        assert prior_data("HalfCheetah-gravity-0.5", "cedge-planner", preset=preset) == "source"
    # the user's override still wins, and the label says which prior a run planned over
    spec = RunSpec(task="HalfCheetah-gravity-0.5", method="cedge-planner", preset="cpu")
    assert prior_data(spec.task, spec.method, overrides=["prior_data=source"]) == "source"
    assert run_label(spec, resolve_config(spec, ["prior_data=source"])) == "cedge-planner+dyn"
    assert "prior_data" not in resolve_config(spec, ["prior_data=source"]).to_dict()


def test_the_cpu_preset_plans_hopper_without_the_dynamics_model_and_keeps_it_for_policies_and_other_robots():
    from cedge_agent.experiments.presets import RunSpec, resolve_config, run_label

    def resolved(task, method, preset="cpu", overrides=()):
        spec = RunSpec(task=task, method=method, preset=preset)
        return spec, resolve_config(spec, list(overrides))

    spec, cfg = resolved("Hopper-gravity-0.5", "cedge-planner")
    g = cfg.cedge.guidance
    # the paper's three energies, guiding as the cpu preset's do, and nothing of the dynamics model
    assert not cfg.cedge.energy.dynamics and g.dynamics_pull == 0.0 and g.dynamics_rollout == 0.0
    assert (g.use_domain, g.use_return, g.use_policy, g.guidance_scale, g.guidance_clip) == (True, True, True, 0.1, 0.1)
    assert run_label(spec, cfg) == "cedge-planner+critic"
    assert spec.default_run_dir("runs", run_label(spec, cfg)).endswith("Hopper-gravity-0.5/cedge-planner_critic-cpu-seed0")
    # its energies are the unguided ablation's: one cached set serves both
    assert cfg.cedge.energy == resolve_config(RunSpec(task="Hopper-gravity-0.5", method="cedge-planner",
                                                      guidance="none", preset="cpu")).cedge.energy
    # CEDGE-Policy's generator on Hopper, and the planners of the other robots, keep the model and its pull
    _, policy = resolved("Hopper-gravity-0.5", "cedge-policy")
    assert policy.cedge.energy.dynamics and policy.cedge.guidance.dynamics_pull == 0.6
    for task in ("HalfCheetah-gravity-0.5", "Walker2d-gravity-0.5", "Ant-gravity-0.5"):
        _, other = resolved(task, "cedge-planner")
        assert other.cedge.energy.dynamics and other.cedge.guidance.dynamics_pull == 0.6
    # the user's override still turns the pull back on
    spec, back = resolved("Hopper-gravity-0.5", "cedge-planner",
                          overrides=["cedge.energy.dynamics=true", "cedge.guidance.dynamics_pull=0.6"])
    assert back.cedge.guidance.dynamics_pull == 0.6 and run_label(spec, back) == "cedge-planner+dyn+critic"


def test_the_cpu_preset_ranks_hopper_plans_by_a_target_critic_and_keeps_the_papers_ranking_elsewhere():
    from cedge_agent.experiments.pipeline import run_identity
    from cedge_agent.experiments.presets import RunSpec, resolve_config, run_label

    def resolved(task, method, guidance="all", preset="cpu", overrides=()):
        spec = RunSpec(task=task, method=method, guidance=guidance, preset=preset)
        return spec, resolve_config(spec, list(overrides))

    # chosen on Hopper-gravity-0.5; the unguided ablation ranks its candidates the same way
    for task in ("Hopper-gravity-0.5", "Hopper-friction-2.0"):
        for guidance, label in (("all", "cedge-planner+critic"), ("none", "cedge-planner[none]+critic")):
            spec, cfg = resolved(task, "cedge-planner", guidance)
            assert cfg.planner_rank == "critic" and run_label(spec, cfg) == label
            assert "iql" in run_identity("cedge-planner", cfg.to_dict())  # the critic's settings join the identity
    for task in ("HalfCheetah-gravity-0.5", "Walker2d-gravity-0.5", "Ant-gravity-0.5"):  # the paper's
        assert resolved(task, "cedge-planner")[1].planner_rank == "return"
    for method in ("diffuser", "cedge-policy"):  # Diffuser ranks by its own value; a policy plans nothing
        assert resolved("Hopper-gravity-0.5", method)[1].planner_rank == "return"
    for preset in ("paper", "quickstart", "smoke"):  # only the cpu preset departs from the paper's ranking
        assert resolved("Hopper-gravity-0.5", "cedge-planner", preset=preset)[1].planner_rank == "return"
    # the user's override restores the paper's ranking, and the label and identity say so
    spec, back = resolved("Hopper-gravity-0.5", "cedge-planner", overrides=["planner_rank=return"])
    assert run_label(spec, back) == "cedge-planner" and "planner_rank" not in back.to_dict()
    assert "iql" not in run_identity("cedge-planner", back.to_dict())


def test_dynamics_pull_marks_the_label_and_run_dir_and_the_none_ablation_turns_it_off():
    from cedge_agent.experiments.presets import RunSpec, resolve_config, run_label

    pull = ["cedge.energy.dynamics=true", "cedge.guidance.dynamics_pull=0.5"]
    spec = RunSpec(task="HalfCheetah-gravity-0.5", method="cedge-planner", preset="cpu")
    cfg = resolve_config(spec, pull)
    assert cfg.cedge.guidance.dynamics_pull == 0.5 and cfg.cedge.energy.dynamics
    assert run_label(spec, cfg) == "cedge-planner+dyn+st-prior"  # the cpu preset's HalfCheetah planner prior
    assert spec.default_run_dir("runs", run_label(spec, cfg)).endswith("cedge-planner_dyn_st-prior-cpu-seed0")
    assert run_label(spec, resolve_config(spec, ["cedge.guidance.dynamics_pull=0"])) == "cedge-planner+st-prior"
    roll = ["cedge.guidance.dynamics_pull=0", "cedge.guidance.dynamics_rollout=1"]
    assert run_label(spec, resolve_config(spec, roll)) == "cedge-planner+dyn+st-prior"  # the rollout alone uses the model
    off = ["cedge.guidance.dynamics_pull=0", "cedge.guidance.dynamics_rollout=0"]
    iql = RunSpec(task="HalfCheetah-gravity-0.5", method="iql", preset="cpu")
    assert run_label(iql, resolve_config(iql, pull)) == "iql[source+target]"
    # the cpu preset pulls; its unguided ablation and the Diffuser baseline do not (nor train the model)
    none = RunSpec(task="HalfCheetah-gravity-0.5", method="cedge-planner", guidance="none", preset="cpu")
    cfg_none = resolve_config(none)
    assert cfg_none.cedge.guidance.dynamics_pull == 0.0 and run_label(none, cfg_none) == "cedge-planner[none]+st-prior"
    assert cfg_none.cedge.guidance.dynamics_rollout == 0.0
    assert not cfg_none.cedge.energy.dynamics and cfg_none.synthetic.first_stage == "domain"
    with pytest.raises(ValueError, match="need the target dynamics model"):
        resolve_config(spec, ["cedge.energy.dynamics=false"])  # the cpu preset's pull and E4 filter without it

    diffuser = resolve_config(RunSpec(task="HalfCheetah-gravity-0.5", method="diffuser", preset="cpu"))
    assert diffuser.cedge.guidance.dynamics_pull == 0.0 and not diffuser.cedge.energy.dynamics
    assert diffuser.cedge.guidance.dynamics_rollout == 0.0
    policy = RunSpec(task="Hopper-gravity-0.5", method="cedge-policy", preset="cpu")
    paper_share = ["synthetic.synthetic_batch=0"]  # the cpu preset's +syn16 left out of these labels
    assert run_label(policy, resolve_config(policy, paper_share)) == "cedge-policy+dyn+data-starts"
    e4_only = resolve_config(policy, off + ["synthetic.start_states=noise"] + paper_share)
    assert run_label(policy, e4_only) == "cedge-policy+dyn"  # the E4 filter alone uses the model too
