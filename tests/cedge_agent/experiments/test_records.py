"""Compact run records: made from an evaluated run directory, written under results/, read back by
the report, and the README's results block filled from them."""

import json
import os

import pytest

from cedge_agent.experiments.records import make_record, read_records, record_path, write_record
from cedge_agent.experiments.report import build_report, fill_readme


def _evaluated_run(root, task="HalfCheetah-gravity-0.5", seed=0, scores=(40.0, 44.0)):
    run = os.path.join(root, f"run{seed}")
    os.makedirs(os.path.join(run, "eval"))
    spec = {"task": task, "method": "iql", "data": "target", "guidance": "all", "preset": "smoke", "seed": seed}
    with open(os.path.join(run, "run.json"), "w") as f:
        json.dump({"spec": spec, "label": "iql[target]", "config": {"a": 1}, "config_sha256": "ab" * 32,
                   "stages": {"data": {"wall_time_s": 2.5}, "iql": {"wall_time_s": 10.0}, "prior": {"reused": True}}}, f)
    with open(os.path.join(run, "eval", "results.json"), "w") as f:
        json.dump({"task": task, "seeds": [0, 1], "episodes_per_seed": 1, "returns": [1.0, 2.0],
                   "normalized_scores": list(scores), "seed_mean_scores": list(scores),
                   "seed_mean_returns": [1.0, 2.0], "mean_score": sum(scores) / len(scores)}, f)
    return run


def test_a_record_keeps_identity_scores_stage_times_and_the_command(tmp_path):
    rec = make_record(_evaluated_run(str(tmp_path)), machine="x86 AVX2", version="0.1.0")
    assert (rec["task"], rec["label"], rec["seed"], rec["preset"]) == ("HalfCheetah-gravity-0.5", "iql[target]", 0, "smoke")
    assert rec["evaluation"]["normalized_scores"] == [40.0, 44.0] and rec["evaluation"]["mean_score"] == 42.0
    assert rec["stage_wall_time_s"] == {"data": 2.5, "iql": 10.0, "prior": None}
    assert rec["command"] == ("python train.py --task HalfCheetah-gravity-0.5 --method iql --preset smoke --seed 0 "
                              "--data target")
    assert rec["config_sha256"] == "ab" * 32 and rec["machine"] == "x86 AVX2"


def test_records_round_trip_into_the_report_and_the_readme_block(tmp_path):
    results = str(tmp_path / "results")
    for seed, scores in ((0, (40.0, 44.0)), (1, (50.0, 50.0))):
        path = write_record(results, make_record(_evaluated_run(str(tmp_path), seed=seed, scores=scores)))
        assert path == record_path(results, json.load(open(path)))
    found = read_records(results)
    assert [r["seed_mean_scores"] for r in found] == [[40.0, 44.0], [50.0, 50.0]]
    readme = tmp_path / "README.md"
    readme.write_text("intro\n<!-- results:start -->\nold\n<!-- results:end -->\nend\n")
    md, _ = build_report(results, str(tmp_path / "docs"), name="results.md", readme=str(readme))
    text = readme.read_text()
    assert text.startswith("intro\n") and text.endswith("end\n") and "old" not in text
    assert "46.0 ± 4.2 (n=4)" in text  # the four seed means 40, 44, 50, 50
    assert "46.0 ± 4.2 (n=4)" in open(md).read()


def test_a_readme_without_the_block_is_refused_and_left_alone(tmp_path):
    readme = tmp_path / "README.md"
    readme.write_text("no block here\n")
    with pytest.raises(ValueError, match="results:start"):
        fill_readme(str(readme), "| table |")
    assert readme.read_text() == "no block here\n"


def test_an_unevaluated_run_names_the_command_that_evaluates_it(tmp_path):
    run = _evaluated_run(str(tmp_path))
    os.remove(os.path.join(run, "eval", "results.json"))
    with pytest.raises(FileNotFoundError, match="evaluate.py --run"):
        make_record(run)


def test_the_report_carries_the_papers_table_1_beside_the_runs(tmp_path):
    from cedge_agent.experiments.report import paper_reference_table

    table = paper_reference_table()
    rows = [line for line in table.splitlines() if line.startswith("| ") and "---" not in line][1:]
    assert len(rows) == 32  # 4 robots x gravity and friction x 4 levels
    assert rows[0].startswith("| HalfCheetah-gravity-0.1 | 9.3 ± 1.9 |") and rows[0].endswith("| 20.0 ± 3.5 |")
    results = str(tmp_path / "results")
    write_record(results, make_record(_evaluated_run(str(tmp_path))))
    md, _ = build_report(results, str(tmp_path / "docs"), name="results.md")
    assert "## The paper's Table 1, for reference" in open(md).read()


def test_a_grid_skips_the_runs_whose_record_is_in_the_results_folder(tmp_path, capsys):
    import sys

    from helpers import REPO

    sys.path.insert(0, REPO)
    import train
    from cedge_agent.experiments.presets import RunSpec, resolve_config, run_label
    from cedge_agent.experiments.records import RECORD_KIND, has_record
    from cedge_agent.experiments.runs import sha256_json

    results = str(tmp_path / "results")
    for seed in (0, 1):
        spec = RunSpec(task="HalfCheetah-gravity-0.5", method="iql", data="target", preset="smoke", seed=seed)
        config = resolve_config(spec)
        rec = {"kind": RECORD_KIND, "task": spec.task, "label": run_label(spec, config), "preset": "smoke",
               "seed": seed, "config_sha256": sha256_json(config.to_dict())}
        os.makedirs(os.path.dirname(record_path(results, rec)), exist_ok=True)
        with open(record_path(results, rec), "w") as f:
            json.dump(rec, f)
        assert has_record(results, spec, config)
        other = resolve_config(spec, ["iql.max_steps=61"])
        assert not has_record(results, spec, other)  # another config: not this run's record
    argv = ["--tasks", "HalfCheetah-gravity-0.5", "--methods", "iql", "--data", "target", "--seeds", "0", "1",
            "--preset", "smoke", "--results-dir", results, "--runs-root", str(tmp_path / "runs")]
    assert train.main(argv) == 0
    assert "2 runs already have a record" in capsys.readouterr().out
    assert not (tmp_path / "runs").exists()
