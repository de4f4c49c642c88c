"""Every preset's resolved config, robot x method x ablation x bfloat16 support, pinned to a golden file.

A change to a preset file (or to how presets resolve) shows here as the dotted fields it changed.
After an intended change, rewrite the golden file with ``python tests/cedge_agent/experiments/test_presets_golden.py --write``
and commit it with the change.
"""

from __future__ import annotations

import json
import os
import sys

import pytest

from cedge_agent.experiments.configs import METHODS
from cedge_agent.experiments.presets import PRESETS, RunSpec, resolve_config, run_label

GOLDEN = os.path.join(os.path.dirname(os.path.abspath(__file__)), os.pardir, os.pardir, "data", "golden_configs.json")
TASKS = {"HalfCheetah": "HalfCheetah-gravity-0.5", "Hopper": "Hopper-gravity-0.5",
         "Walker2d": "Walker2d-friction-0.5", "Ant": "Ant-gravity-0.5"}


def _cases():
    for native in ("1", "0"):
        for preset in PRESETS:
            for task in TASKS.values():
                for method in METHODS:
                    variants = [("all", "source+target")]
                    if method in ("cedge-planner", "cedge-policy"):
                        variants += [("none", "source+target"), ("domain", "source+target")]
                    if method in ("iql", "td3bc"):
                        variants += [("all", "target"), ("all", "source")]
                    for guidance, data in variants:
                        yield f"bf16={native} {preset} {task} {method} guidance={guidance} data={data}"


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[prefix + k] = v
    return out


def resolved(case: str, monkeypatch=None) -> dict:
    """The flattened resolved config and run label of one case, e.g. 'bf16=1 cpu Hopper-gravity-0.5 iql ...'."""
    native, preset, task, method, guidance, data = case.split(" ")
    env = native.split("=")[1]
    old = os.environ.get("CEDGE_NATIVE_BF16")
    os.environ["CEDGE_NATIVE_BF16"] = env
    try:
        spec = RunSpec(task=task, method=method, data=data.split("=")[1], guidance=guidance.split("=")[1],
                       preset=preset, seed=0)
        config = resolve_config(spec, device="cpu")
    finally:
        if old is None:
            os.environ.pop("CEDGE_NATIVE_BF16", None)
        else:
            os.environ["CEDGE_NATIVE_BF16"] = old
    return {**_flat(json.loads(json.dumps(config.to_dict()))), "label": run_label(spec, config)}


def _base_case(case: str) -> str:
    native, preset, task = case.split(" ")[:3]
    return f"{native} {preset} {task} iql guidance=all data=source+target"


def _expected(golden: dict, case: str) -> dict:
    """A case's config: its robot's base (the iql run) with the case's delta applied."""
    base = dict(golden["bases"][" ".join(case.split(" ")[:3])])
    delta = dict(golden["cases"][case])
    for key in delta.pop("-", []):
        del base[key]
    return {**base, **delta}


def _write() -> None:
    cases = {case: resolved(case) for case in _cases()}
    bases, deltas = {}, {}
    for case, flat in cases.items():
        base = {k: v for k, v in cases[_base_case(case)].items() if k != "label"}
        bases[" ".join(case.split(" ")[:3])] = base
        delta = {k: v for k, v in flat.items() if base.get(k, object()) != v or k not in base}
        missing = [k for k in base if k not in flat]
        if missing:
            delta["-"] = missing
        deltas[case] = delta
    with open(GOLDEN, "w", encoding="utf-8") as f:
        json.dump({"bases": bases, "cases": deltas}, f, indent=1, sort_keys=True)
        f.write("\n")


@pytest.fixture(scope="module")
def golden() -> dict:
    with open(GOLDEN, encoding="utf-8") as f:
        return json.load(f)


def test_the_golden_file_covers_every_case(golden):
    assert sorted(golden["cases"]) == sorted(_cases())


@pytest.mark.parametrize("preset", PRESETS)
def test_every_resolved_config_equals_the_golden_file(golden, preset):
    wrong = {}
    for case in _cases():
        if case.split(" ")[1] != preset:
            continue
        got, want = resolved(case), _expected(golden, case)
        diff = {k: (want.get(k, "<absent>"), got.get(k, "<absent>"))
                for k in sorted(set(got) | set(want)) if got.get(k, "<absent>") != want.get(k, "<absent>")}
        if diff:
            wrong[case] = diff
    assert not wrong, "resolved configs differ from tests/data/golden_configs.json (field: (golden, now)):\n" + \
        "\n".join(f"{case}: {diff}" for case, diff in list(wrong.items())[:10])


if __name__ == "__main__":
    if sys.argv[1:] != ["--write"]:
        sys.exit("usage: python tests/cedge_agent/experiments/test_presets_golden.py --write")
    _write()
