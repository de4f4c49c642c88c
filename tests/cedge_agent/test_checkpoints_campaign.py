"""Crafted metadata and checkpoint files: each ends in one line naming the file and where in it,
never a RecursionError, an AttributeError or a bare ``KeyError: 'task'``."""

import json
import pickle

import pytest
import torch

import evaluate
from cedge_agent.checkpoints import MAX_JSON_DEPTH, config_from_dict, load_json, load_training_state
from cedge_agent.config import prior_config_from_dict
from cedge_agent.experiments.pipeline import load_agent
from cedge_agent.experiments.runs import read_record
from cedge_agent.sampling.planner import PLANNER_JSON


def test_deeply_nested_json_is_refused_naming_the_file(tmp_path):
    deep = tmp_path / "run.json"
    deep.write_text('{"a": ' + "[" * 100_000 + "]" * 100_000 + "}")
    with pytest.raises(ValueError, match=f"{deep}: JSON nested 100001 levels deep \\(limit {MAX_JSON_DEPTH}\\)"):
        load_json(str(deep))
    # the limit itself loads, and brackets inside strings do not count
    edge = tmp_path / "edge.json"
    edge.write_text('{"s": "' + "[{" * 500 + '\\"]", "a": ' + "[" * (MAX_JSON_DEPTH - 1) + "]" * (MAX_JSON_DEPTH - 1) + "}")
    assert load_json(str(edge))["s"].startswith("[{[{")
    over = tmp_path / "over.json"
    over.write_text('{"a": ' + "[" * MAX_JSON_DEPTH + "]" * MAX_JSON_DEPTH + "}")
    with pytest.raises(ValueError, match=f"nested {MAX_JSON_DEPTH + 1} levels"):
        load_json(str(over))


def test_a_list_where_an_object_is_expected_names_the_file(tmp_path):
    planner = tmp_path / "planner"
    planner.mkdir()
    (planner / PLANNER_JSON).write_text("[1, 2]")
    with pytest.raises(ValueError, match=f"{planner / PLANNER_JSON}: holds a JSON list, not an object"):
        load_agent(str(planner))
    where = "prior.json"
    with pytest.raises(ValueError, match="prior.json: the config does not fit prior_config_from_dict"):
        config_from_dict(prior_config_from_dict, {"schedule": [1]}, where)


def test_a_missing_key_names_the_file_and_its_place(tmp_path):
    path = tmp_path / "results.json"
    path.write_text(json.dumps({"spec": {"method": "iql"}, "runs": [{"x": 1}]}))
    data = load_json(str(path))
    with pytest.raises(KeyError) as exc:
        data["spec"]["task"]  # noqa: B018
    assert exc.value.args[0].startswith(f"{path}: 'spec' has no 'task' entry;")
    with pytest.raises(KeyError) as exc:
        data["runs"][0]["y"]  # noqa: B018
    assert exc.value.args[0].startswith(f"{path}: 'runs[0]' has no 'y' entry;")
    assert json.loads(json.dumps(data)) == {"spec": {"method": "iql"}, "runs": [{"x": 1}]}


def _run(tmp_path, record):
    run = tmp_path / "run"
    run.mkdir(exist_ok=True)
    (run / "run.json").write_text(json.dumps(record))
    return run


@pytest.mark.parametrize("record, words", [
    ({"spec": {"method": "iql"}, "stages": {"iql": {"status": "done", "outputs": {"agent": "iql/agent.zip"}}}},
     "spec.task is None"),
    ({"spec": {"task": "HalfCheetah-gravity-0.5", "method": "iql"}, "stages": {"iql": "done"}},
     "stage 'iql' is a JSON str, not an object"),
    ({"spec": {"task": "HalfCheetah-gravity-0.5", "method": "iql"}, "stages": {"iql": {"status": "done"}}},
     "stage 'iql' has no outputs object"),
    ({"spec": {"task": "HalfCheetah-gravity-0.5", "method": "iql"}, "stages": {"iql": {"status": ["done"]}}},
     "stage 'iql' has status"),
])
def test_a_wrongly_shaped_run_record_is_one_line_naming_the_file(tmp_path, capsys, record, words):
    run = _run(tmp_path, record)
    with pytest.raises(ValueError, match=words):
        read_record(str(run))
    assert evaluate.main(["--run", str(run)]) == 2
    err = capsys.readouterr().err
    assert f"{run / 'run.json'}: " in err and words in err and len(err.strip().splitlines()) == 1


class _Payload:
    def __reduce__(self):
        return (print, ("ran",))


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")  # torch's note on the plain pickle below
def test_a_damaged_training_checkpoint_is_one_line_naming_it(tmp_path):
    pickled = tmp_path / "prior_ckpt.pt"
    torch.save({"step": 1, "x": _Payload()}, pickled)
    with pytest.raises(ValueError, match=f"{pickled}: not a training checkpoint cedge_agent wrote .*GLOBAL print"):
        load_training_state(str(pickled))
    plain = tmp_path / "plain.pt"
    plain.write_bytes(pickle.dumps({"step": 1}))
    with pytest.raises(ValueError, match=f"{plain}: not a training checkpoint"):
        load_training_state(str(plain))
    good = tmp_path / "good.pt"
    torch.save({"step": 3}, good)
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[:100])
    with pytest.raises(ValueError, match=f"{truncated}: not a readable training checkpoint"):
        load_training_state(str(truncated))
    state = load_training_state(str(good))
    assert state["step"] == 3
    with pytest.raises(KeyError) as exc:
        state["model"]  # noqa: B018
    assert exc.value.args[0].startswith(f"{good}: has no 'model' entry;")


def test_a_done_stage_without_its_agent_output_names_the_record(tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    spec = {"task": "HalfCheetah-gravity-0.5", "method": "iql", "data": "target", "guidance": "all", "preset": "smoke",
            "seed": 0}
    (run / "run.json").write_text(json.dumps({"spec": spec, "label": "iql[target]", "config": {}, "config_sha256": "x",
                                              "stages": {"iql": {"status": "done", "outputs": {"dir": "iql"}}}}))
    assert evaluate.main(["--run", str(run)]) == 2
    err = capsys.readouterr().err
    assert "run.json: 'stages.iql.outputs' has no 'agent' entry" in err and "Traceback" not in err
