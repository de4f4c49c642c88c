"""The benchmark grid: task groups, phases, the paper's table, aggregate statistics, and a grid of
2 tasks x 2 methods through a local Ray with one run killed mid-way."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from helpers import REPO

from cedge_agent.experiments.grid import GridRun, expand_tasks, group_tasks, plan_phases, shared_work
from cedge_agent.experiments.pipeline import STAGES, stages_until
from cedge_agent.experiments.presets import RunSpec, preset_config
from cedge_agent.experiments.report import paper_tables
from cedge_agent.experiments.stats import iqm, mean, stratified_bootstrap_ci

ROOT = REPO


# ---- statistics -------------------------------------------------------------------------------------
def test_iqm_and_mean_against_closed_forms():
    assert iqm(np.arange(8.0)) == pytest.approx(np.mean([2, 3, 4, 5]))  # 2 cut from each end
    assert iqm([1.0, 2.0, 3.0, 100.0]) == pytest.approx(2.5)  # the outlier is cut
    # 10 scores: the middle half's mass takes half of 2 and of 7 (2 * 0.05 + 3..6 * 0.1) / 0.5
    assert iqm(np.arange(10.0)) == pytest.approx((0.05 * 2 + 0.1 * (3 + 4 + 5 + 6) + 0.05 * 7) / 0.5)
    assert iqm([0.0, 10.0], weights=np.array([3.0, 1.0])) == 0.0  # 75% of the mass at 0
    assert mean([0.0, 10.0], weights=np.array([3.0, 1.0])) == 2.5
    assert mean([[1.0, 2.0], [3.0, 6.0]]) == 3.0
    with pytest.raises(ValueError):
        iqm([])


def test_stratified_bootstrap_resamples_runs_within_tasks():
    # one task of two runs, 0 and 10: a resample's mean is 0, 5 or 10 (p = 1/4, 1/2, 1/4)
    point, low, high = stratified_bootstrap_ci([[0.0, 10.0]], mean, reps=4000, seed=1)
    assert point == 5.0 and low == 0.0 and high == 10.0
    # stratified: a task with one run always contributes that run, so one run per task has no width
    assert stratified_bootstrap_ci([[3.0], [7.0]], mean, reps=200) == (5.0, 5.0, 5.0)
    # every task weighs the same and never borrows another's runs: (mean of task 1 + 100) / 2
    point, low, high = stratified_bootstrap_ci([[0.0, 2.0], [100.0]], mean, reps=2000)
    assert (point, low, high) == pytest.approx((50.5, 50.0, 51.0))  # task 1: resampled mean 0, 1 or 2
    # more seeds on a task do not make it count more
    assert stratified_bootstrap_ci([[50.0], [100.0, 100.0, 100.0]], mean)[0] == pytest.approx(75.0)
    assert stratified_bootstrap_ci([[50.0], [100.0, 100.0, 100.0]], iqm)[0] == pytest.approx(75.0)
    assert stratified_bootstrap_ci([[1.0, 2.0]], mean, seed=3) == stratified_bootstrap_ci([[1.0, 2.0]], mean, seed=3)
    with pytest.raises(ValueError, match="at least one run"):
        stratified_bootstrap_ci([[1.0], []], mean)


# ---- task groups --------------------------------------------------------------------------------------
def test_task_groups_are_the_papers_tables():
    assert len(group_tasks("gravity-friction")) == 32 and len(group_tasks("kinematic-morph")) == 32
    assert len(group_tasks("paper")) == 64 and len(group_tasks("all")) == 80
    hopper = group_tasks("kinematic-morph", "Hopper")
    assert len(hopper) == 8 and all(t.endswith(("-medium", "-hard")) for t in hopper)
    assert expand_tasks(["Hopper:gravity-friction"]) == group_tasks("gravity-friction", "Hopper")
    # ids, ODRL spellings and groups mix; repeats are dropped, the order is kept
    got = expand_tasks(["halfcheetah-gravity-0.5", "HalfCheetah:gravity-friction"])
    assert got[0] == "HalfCheetah-gravity-0.5" and len(got) == 8 and len(set(got)) == 8
    assert len(expand_tasks(["ant"])) == 20  # a robot: all its targets
    for bad, msg in (("Hopper:gravity", "not a task group"), ("Dog:all", "not a robot"), ("Hopper-source", "target")):
        with pytest.raises(ValueError, match=msg):
            expand_tasks([bad])


# ---- stages and phases -------------------------------------------------------------------------------
def test_stages_until_keeps_the_shared_stages_in_order():
    assert stages_until("cedge-policy", "prior") == ["data", "prior"]
    assert stages_until("cedge-policy", "train") == list(STAGES["cedge-policy"][:-1])
    assert stages_until("iql", "energies") == ["data"]  # no shared stage past the data
    assert stages_until("mobody", None) == list(STAGES["mobody"])
    with pytest.raises(ValueError, match="--until"):
        stages_until("iql", "synthetic")


def _grid_run(task: str, method: str, seed: int = 0) -> GridRun:
    spec = RunSpec(task=task, method=method, preset="smoke", seed=seed)
    return GridRun(spec, preset_config("smoke", task, seed), f"/runs/{task}/{method}-{seed}", ())


def test_phases_share_each_artifact_once():
    runs = [_grid_run(t, m) for t in ("HalfCheetah-gravity-0.5", "HalfCheetah-friction-0.5")
            for m in ("iql", "cedge-planner", "cedge-policy", "diffuser")]
    plan = {phase: (until, [r.name for r in members]) for phase, until, members in plan_phases(runs)}
    assert list(plan) == ["source data", "target data", "priors", "energies", "runs"]
    assert len(plan["source data"][1]) == 1  # one robot, one source dataset
    assert plan["target data"][1] == ["iql[source+target] on HalfCheetah-friction-0.5 seed 0"]
    # the source prior once for both targets; diffuser's source + target prior once per target
    assert len(plan["priors"][1]) == 3
    # energies per target and prior: planner and policy share one set per target, diffuser has its own
    assert len(plan["energies"][1]) == 4
    assert plan["runs"] == (None, [r.name for r in runs])
    assert plan["priors"][0] == "prior" and plan["energies"][0] == "energies"
    # another training seed is another prior on the same data; --until prior stops before the energies
    seeds = plan_phases([_grid_run("Hopper-gravity-0.5", "cedge-planner", s) for s in (0, 1)], until="prior")
    assert [(p, len(m)) for p, _, m in seeds] == [("source data", 1), ("priors", 2), ("runs", 2)]
    assert shared_work(runs[0]).keys() == {"source data", "target data"}


# ---- the paper's table --------------------------------------------------------------------------------
def _result(task, method, scores):
    return {"task": task, "method": method, "seed_mean_scores": scores}


def test_paper_table_marks_by_printed_value_and_ties_share_a_rank():
    tie = [_result("Hopper-gravity-0.5", m, [v]) for m, v in (("A", 50.04), ("B", 50.01), ("C", 40.0), ("D", 30.0))]
    row = next(r for r in paper_tables(tie, reps=10)[0].splitlines() if "| gravity | 0.5 |" in r)
    assert row == "| Hopper | gravity | 0.5 | **50.0 ± 0.0** | **50.0 ± 0.0** | 40.0 ± 0.0 | 30.0 ± 0.0 |"


def test_grid_skips_only_runs_complete_with_the_same_settings(tmp_path):
    import dataclasses as dc

    from cedge_agent.experiments.grid import is_complete

    run = _grid_run("Hopper-gravity-0.5", "cedge-planner")
    run = dc.replace(run, run_dir=str(tmp_path))
    record = {"spec": dc.asdict(run.spec), "config": json.loads(json.dumps(run.config.to_dict())),
              "stages": {s: {"status": "done"} for s in STAGES["cedge-planner"]}}
    (tmp_path / "run.json").write_text(json.dumps(record))
    assert is_complete(run)
    other = dc.replace(run, config=dc.replace(run.config, cedge=dc.replace(
        run.config.cedge, prior=dc.replace(run.config.cedge.prior, steps=7))))
    assert not is_complete(other)  # train.py then refuses the directory, naming the difference
    record["stages"]["evaluate"]["status"] = "running"
    (tmp_path / "run.json").write_text(json.dumps(record))
    assert not is_complete(run) and is_complete(run, until="train")


def test_paper_table_layout_best_second_totals_and_empty_rows():
    results = [
        _result("Hopper-gravity-0.5", "A", [10.0]), _result("Hopper-gravity-0.5", "A", [20.0]),
        _result("Hopper-gravity-0.5", "B", [30.0]), _result("Hopper-gravity-0.5", "C", [12.0, 14.0]),
        _result("Hopper-friction-2.0", "A", [50.0]), _result("Hopper-friction-2.0", "B", [40.0]),
        _result("Hopper-morph-foot-hard", "A", [5.0]),
    ]
    md, aggregates = paper_tables(results, reps=200)
    gravity, kinematic = md.split("### Kinematic and morphology shifts")
    rows = [line for line in gravity.splitlines() if line.startswith("| Hopper")]
    assert len(rows) == 8  # every gravity / friction level, run or not
    g05 = next(r for r in rows if "| gravity | 0.5 |" in r)
    # A: runs 10, 20 -> 15.0 ± 5.0 (n=2); B best; C: one run of mean 13 (its evaluation seeds pooled)
    assert g05 == "| Hopper | gravity | 0.5 | _15.0 ± 5.0 (n=2)_ | **30.0 ± 0.0** | 13.0 ± 0.0 |"
    assert "| Hopper | gravity | 0.1 |  |  |  |" in rows
    assert "| **total** | | | 65.0 | 70.0 | 13.0 (1 of 2 rows) |" in gravity
    assert "| Hopper | morph-foot | H | 5.0 ± 0.0 |" in kinematic
    # aggregates over the tasks every method has (Hopper-gravity-0.5 only)
    assert "over the 1 tasks every method has" in gravity
    iqm_b = aggregates["Gravity and friction shifts"]["B"]["IQM"]
    assert iqm_b == (30.0, 30.0, 30.0)


# ---- a grid on Ray, one run killed ----------------------------------------------------------------------
def _read_json(path):
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except (OSError, ValueError):
        return None


@pytest.mark.slow  # about 80 s of a local Ray cluster: outside the default suite's budget
def test_grid_on_local_ray_survives_a_killed_run_and_reports_it(tmp_path):
    pytest.importorskip("ray")
    runs_root = tmp_path / "runs"
    env = {**os.environ, "ODRL_DATA_DIR": str(tmp_path / "data"), "ODRL_ENVS_CACHE": str(tmp_path / "xml")}
    tasks = ["HalfCheetah-gravity-0.5", "HalfCheetah-friction-0.5"]
    cmd = [sys.executable, os.path.join(ROOT, "train.py"), "--tasks", *tasks, "--methods", "iql", "cedge-planner",
           "--preset", "smoke", "--runs-root", str(runs_root), "--prior-cache", str(tmp_path / "priors")]
    victim = runs_root / "HalfCheetah-friction-0.5" / "cedge-planner-smoke-seed0"
    proc = subprocess.Popen(cmd, cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    killed = None
    deadline = time.time() + 500
    while proc.poll() is None and time.time() < deadline and killed is None:
        stages = (_read_json(victim / "run.json") or {}).get("stages", {})
        if stages.get("planner", {}).get("status") == "done" and stages.get("evaluate", {}).get("status") != "done":
            holder = (victim / ".lock").read_text() if (victim / ".lock").exists() else ""
            if "(pid " in holder:  # the final phase's train.py, evaluating: kill it mid-way
                killed = int(holder.rsplit("(pid ", 1)[1].rstrip(")"))
                os.kill(killed, signal.SIGKILL)
        time.sleep(0.05)
    out, _ = proc.communicate(timeout=max(10, deadline - time.time()))
    assert killed is not None, out
    assert proc.returncode == 0, out
    assert "grid: 4/4 runs complete, 0 failures" in out
    log = (victim / "grid.log").read_text()
    assert "exit code -9" in log and log.count(" attempt: ") >= 3  # energies phase, killed try, retry
    for task in tasks:
        for name in ("iql-source_target-smoke-seed0", "cedge-planner-smoke-seed0"):
            record = _read_json(runs_root / task / name / "run.json")
            assert all(s["status"] == "done" for s in record["stages"].values()), (task, name)
            assert "evaluate" in record["stages"]
    # the paper's table from the grid's runs: HalfCheetah's 8 gravity / friction rows, 2 of them filled
    rep = subprocess.run([sys.executable, os.path.join(ROOT, "evaluate.py"), "report", str(runs_root)],
                         env=env, capture_output=True, text=True)
    assert rep.returncode == 0, rep.stderr
    md = (runs_root / "report.md").read_text()
    block = md.split("### Gravity and friction shifts")[1].split("\n## ")[0]  # up to the paper's own table
    rows = [line for line in block.splitlines() if line.startswith("| HalfCheetah")]
    assert len(rows) == 8 and sum(1 for r in rows if "±" in r) == 2
    assert "| **total** |" in md and (runs_root / "aggregates.png").exists()
    # a rerun skips what is complete: every task finds its stages done
    again = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0 and "4 runs already complete, skipped" in again.stdout, again.stdout
    assert "4/4 runs complete" in again.stdout
    assert (victim / "grid.log").read_text() == log  # nothing started


def test_a_run_follows_its_prior_cache_to_another_path(tmp_path, monkeypatch):
    """Shared storage mounted elsewhere (another node, a moved cache): a run recorded with the cache
    at one path finishes with --prior-cache at another (it finds the prior and energies by their
    cache-relative paths)."""
    import shutil

    import train as train_cli

    monkeypatch.setenv("ODRL_DATA_DIR", str(tmp_path / "data"))
    run_dir, old, new = tmp_path / "run", tmp_path / "cache_a", tmp_path / "cache_b"
    base = ["--task", "HalfCheetah-gravity-0.5", "--method", "cedge-planner", "--preset", "smoke",
            "--run-dir", str(run_dir), "--no-eval"]
    assert train_cli.main([*base, "--prior-cache", str(old), "--until", "energies"]) == 0
    shutil.move(old, new)
    assert train_cli.main([*base, "--prior-cache", str(new)]) == 0
    record = json.loads((run_dir / "run.json").read_text())
    assert record["stages"]["planner"]["status"] == "done" and not old.exists()
    assert record["stages"]["prior"]["outputs"]["cache_path"].endswith(os.path.join("", "prior"))
