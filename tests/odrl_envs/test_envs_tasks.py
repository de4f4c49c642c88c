"""The task catalogue and id resolution."""

from __future__ import annotations

import pytest

import odrl_envs
from odrl_envs.tasks import LEVELS, UnknownTaskError, get_task, resolve_task_id

PARTS = {
    "HalfCheetah": (("thighjnt", "footjnt"), ("thigh", "torso")),
    "Hopper": (("legjnt", "footjnt"), ("foot", "torso")),
    "Walker2d": (("thighjnt", "footjnt"), ("leg", "torso")),
    "Ant": (("hipjnt", "anklejnt"), ("alllegs", "halflegs")),
}


def _issue_ids():
    ids = []
    for robot, (kin, morph) in PARTS.items():
        ids.append(f"{robot}-source")
        for kind in ("gravity", "friction"):
            ids += [f"{robot}-{kind}-{k}" for k in ("0.1", "0.5", "2.0", "5.0")]
        ids += [f"{robot}-kinematic-{p}-{lv}" for p in kin for lv in LEVELS]
        ids += [f"{robot}-morph-{p}-{lv}" for p in morph for lv in LEVELS]
    return ids


def test_catalogue_is_exactly_the_issue_list():
    assert sorted(odrl_envs.task_ids()) == sorted(_issue_ids())
    assert len(odrl_envs.task_ids(include_sources=False)) == 80


def test_tasks_callable_lists_metadata_and_filters():
    all_tasks = odrl_envs.tasks()
    assert len(all_tasks) == 84
    ant_morph = odrl_envs.tasks(robot="Ant", kind="morph")
    assert [t.id for t in ant_morph] == [
        f"Ant-morph-{p}-{lv}" for p in ("alllegs", "halflegs") for lv in LEVELS
    ]
    meta = get_task("Hopper-morph-foot-medium").metadata()
    assert meta == {
        "id": "Hopper-morph-foot-medium", "robot": "Hopper", "kind": "morph", "part": "foot",
        "level": "medium", "factor": 0.6, "odrl_id": "hopper-morph-foot-medium",
    }
    assert get_task("Ant-kinematic-anklejnt-hard").factor == 0.2
    assert get_task("Walker2d-gravity-2.0").shift.gravity == 2.0
    # the module stays a module for attribute access
    assert odrl_envs.tasks.resolve_task_id is resolve_task_id


@pytest.mark.parametrize(
    "spelling, canonical",
    [
        ("halfcheetah-gravity-0.5", "HalfCheetah-gravity-0.5"),
        ("hopper-kinematic-legjnt-easy", "Hopper-kinematic-legjnt-easy"),
        ("ANT-MORPH-HALFLEGS-HARD", "Ant-morph-halflegs-hard"),
        ("Walker2d-friction-5.0", "Walker2d-friction-5.0"),
        ("odrl_envs:Hopper-source", "Hopper-source"),
    ],
)
def test_resolve_accepts_canonical_and_odrl_spellings(spelling, canonical):
    assert resolve_task_id(spelling) == canonical


def test_unknown_id_error_is_key_and_value_error_with_hints():
    with pytest.raises(KeyError):
        resolve_task_id("hopper-kinematic-legjnt-eazy")
    with pytest.raises(ValueError) as info:
        resolve_task_id("hopper-kinematic-legjnt-eazy")
    msg = str(info.value)
    assert "Hopper-kinematic-legjnt-easy" in msg and "valid levels" in msg
    with pytest.raises(UnknownTaskError, match="0.1, 0.5, 2.0, 5.0"):
        resolve_task_id("ant-gravity-2")  # ODRL's keys spell 2.0
    with pytest.raises(UnknownTaskError, match="string"):
        resolve_task_id(3)


def test_filters_validate():
    with pytest.raises(ValueError, match="HalfCheetah, Hopper, Walker2d, Ant"):
        odrl_envs.tasks(robot="Humanoid")
    with pytest.raises(ValueError, match="source, gravity, friction, kinematic, morph"):
        odrl_envs.tasks(kind="mass")
