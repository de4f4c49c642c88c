"""Every target world's compiled model against the spec's `compiled_changes` (and nothing else)."""

from __future__ import annotations

import json
import os

import mujoco
import numpy as np
import pytest
from helpers import TEST_DATA

import odrl_envs
from odrl_envs.shifts import base_xml_path, base_xml_text, shifted_xml
from odrl_envs.tasks import list_tasks, make_shift

# compiled_changes copied from the project spec (shared/specs/odrl_mujoco.json, ODRL @ 34bba73).
SPEC_PATH = os.path.join(TEST_DATA, "odrl_mujoco_spec.json")

# Quantities MuJoCo derives from geometry and masses; they may differ only in morph tasks.
DERIVED = {
    "actuator_acc0", "body_invweight0", "body_iquat", "body_sameframe", "body_subtreemass",
    "bvh_aabb", "cam_poscom0", "dof_M0", "dof_invweight0", "dof_length", "geom_aabb",
    "geom_rbound", "geom_sameframe", "light_poscom0", "stat.meaninertia", "stat.meanmass",
    "stat.meansize", "stat.extent", "stat.center",
}
# spec (section, key) -> (compiled array name, object type); data arrays are prefixed "data.".
FIELDS = {
    ("geoms", "friction"): ("geom_friction", mujoco.mjtObj.mjOBJ_GEOM),
    ("geoms", "size"): ("geom_size", mujoco.mjtObj.mjOBJ_GEOM),
    ("geoms", "pos"): ("geom_pos", mujoco.mjtObj.mjOBJ_GEOM),
    ("geoms", "quat"): ("geom_quat", mujoco.mjtObj.mjOBJ_GEOM),
    ("geoms", "xpos"): ("data.geom_xpos", mujoco.mjtObj.mjOBJ_GEOM),
    ("bodies", "mass"): ("body_mass", mujoco.mjtObj.mjOBJ_BODY),
    ("bodies", "inertia"): ("body_inertia", mujoco.mjtObj.mjOBJ_BODY),
    ("bodies", "ipos"): ("body_ipos", mujoco.mjtObj.mjOBJ_BODY),
    ("bodies", "pos"): ("body_pos", mujoco.mjtObj.mjOBJ_BODY),
    ("bodies", "xipos"): ("data.xipos", mujoco.mjtObj.mjOBJ_BODY),
    ("joints", "range"): ("jnt_range", mujoco.mjtObj.mjOBJ_JOINT),
    ("joints", "pos"): ("jnt_pos", mujoco.mjtObj.mjOBJ_JOINT),
    ("joints", "xanchor"): ("data.xanchor", mujoco.mjtObj.mjOBJ_JOINT),
}


@pytest.fixture(scope="module")
def spec_shifts():
    with open(SPEC_PATH, encoding="utf-8") as f:
        return json.load(f)["shifts"]


def _compile(text: str):
    m = mujoco.MjModel.from_xml_string(text)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)  # world-frame quantities at qpos0
    return m, d


def _arrays(m, d) -> dict[str, np.ndarray]:
    out = {}
    for name in dir(m):
        if name.startswith("_"):
            continue
        try:
            v = getattr(m, name)
        except Exception:
            continue
        if isinstance(v, np.ndarray):
            out[name] = v.copy()
    for sub in ("opt", "stat"):
        obj = getattr(m, sub)
        for name in dir(obj):
            v = getattr(obj, name) if not name.startswith("_") else None
            if isinstance(v, (np.ndarray, float, int)) and not isinstance(v, bool):
                out[f"{sub}.{name}"] = np.array(v, dtype=float)
    for name in ("geom_xpos", "xipos", "xanchor"):
        out[f"data.{name}"] = getattr(d, name).copy()
    return out


_BASES: dict[str, tuple] = {}


def _base(robot):
    if robot not in _BASES:
        _BASES[robot] = _arrays(*_compile(base_xml_text(robot)))
    return _BASES[robot]


def _expected(robot, changes, m) -> dict[str, np.ndarray]:
    """The base arrays with the spec's changes applied, for every field the spec touches."""
    exp: dict[str, np.ndarray] = {}
    base = _base(robot)
    for c in changes:
        sec, key, name = c["section"], c["key"], c["name"]
        if sec == "opt":
            field = "opt." + key
            exp.setdefault(field, base[field].copy())[:] = c["after"]
            continue
        if sec == "totals":
            continue  # checked separately: it is the sum of body_mass
        field, objtype = FIELDS[(sec, key)]
        idx = int(name[1:]) if name.startswith("#") else mujoco.mj_name2id(m, objtype, name)
        assert idx >= 0, f"{name} not in the model"
        exp.setdefault(field, base[field].copy())[idx] = c["after"]
    return exp


TARGETS = [t for t in list_tasks() if t.kind != "source"]


def test_catalogue_covers_spec(spec_shifts):
    assert sorted(t.odrl_id for t in TARGETS) == sorted(spec_shifts)


@pytest.mark.parametrize("task", TARGETS, ids=lambda t: t.id)
def test_compiled_model_matches_spec(task, spec_shifts):
    m, d = _compile(shifted_xml(task.robot, task.shift))
    got = _arrays(m, d)
    base = _base(task.robot)
    changes = spec_shifts[task.odrl_id]["compiled_changes"]
    expected = _expected(task.robot, changes, m)
    for field, want in expected.items():
        have = got[field]
        if field == "geom_quat":  # q and -q are the same rotation
            flip = np.sum(have * want, axis=1) < 0
            have = np.where(flip[:, None], -have, have)
        np.testing.assert_allclose(have, want, atol=1e-6, rtol=0, err_msg=f"{task.id}: {field}")
    for c in changes:
        if c["section"] == "totals":
            assert got["body_mass"].sum() == pytest.approx(c["after"], abs=1e-6)
    for field, value in base.items():
        if field in expected or (task.kind == "morph" and field in DERIVED):
            continue
        assert got[field].shape == value.shape and np.array_equal(got[field], value), (
            f"{task.id}: {field} differs from the base model but the spec lists no change"
        )


def test_source_worlds_are_gymnasium_assets():
    for robot in odrl_envs.ROBOTS:
        assert shifted_xml(robot, make_shift(robot)) == base_xml_text(robot)
    assert os.path.basename(base_xml_path("Walker2d")) == "walker2d.xml"


def test_hopper_friction_leaves_floor_and_extra_components():
    m0, _ = _compile(base_xml_text("Hopper"))
    m, _ = _compile(shifted_xml("Hopper", make_shift("Hopper", friction=0.1)))
    floor = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "floor")
    np.testing.assert_array_equal(m.geom_friction[floor], [1.0, 0.005, 0.0001])
    robot = [i for i in range(m.ngeom) if i != floor]
    np.testing.assert_allclose(m.geom_friction[robot, 0], 0.1 * m0.geom_friction[robot, 0], rtol=1e-15)
    np.testing.assert_array_equal(m.geom_friction[robot, 1:], m0.geom_friction[robot, 1:])


def test_arbitrary_combination_composes_rules():
    """Walker2d gravity 0.75 + friction 2.0 + hard footjnt: exactly those three fields change."""
    shift = make_shift("Walker2d", gravity=0.75, friction=2.0, kinematic={"footjnt": 0.3})
    m, d = _compile(shifted_xml("Walker2d", shift))
    base, got = _base("Walker2d"), _arrays(m, d)
    np.testing.assert_allclose(got["opt.gravity"], [0, 0, -9.81 * 0.75], rtol=1e-15)
    np.testing.assert_allclose(got["geom_friction"], 2.0 * base["geom_friction"], rtol=1e-15)
    for j in ("foot_joint", "foot_left_joint"):
        i = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j)
        np.testing.assert_allclose(got["jnt_range"][i], 0.3 * base["jnt_range"][i], rtol=1e-12)
    changed = {k for k in base if not np.array_equal(base[k], got[k])}
    assert changed == {"opt.gravity", "geom_friction", "jnt_range"}


def test_kinematic_shrink_keeps_ant_inner_bound():
    m, _ = _compile(shifted_xml("Ant", make_shift("Ant", kinematic={"anklejnt": 0.25})))
    i = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "ankle_1")
    np.testing.assert_allclose(np.degrees(m.jnt_range[i]), [30.0, 40.0], atol=1e-9)
    i = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "ankle_2")
    np.testing.assert_allclose(np.degrees(m.jnt_range[i]), [-40.0, -30.0], atol=1e-9)


def test_morph_combination_halfcheetah_keeps_total_mass():
    shift = make_shift("HalfCheetah", morph={"thigh": "hard", "torso": "hard"}, gravity=2.0)
    m, _ = _compile(shifted_xml("HalfCheetah", shift))
    assert m.body_mass.sum() == pytest.approx(14.0, abs=1e-9)  # settotalmass after the edits
    i = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "bthigh")
    np.testing.assert_allclose(m.body_pos[i], [-0.1, 0, 0], atol=1e-12)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"gravity": 0.0}, "gravity factor"),
        ({"friction": float("nan")}, "friction factor"),
        ({"gravity": -2}, "positive"),
        ({"kinematic": {"kneejnt": 0.5}}, "valid parts: thighjnt, footjnt"),
        ({"kinematic": {"thighjnt": "extreme"}}, "valid levels: easy, medium, hard"),
        ({"morph": {"torso": "0.5"}}, "valid levels: easy, medium, hard"),
        ({"morph": {"wing": "easy"}}, "valid parts: leg, torso"),
    ],
)
def test_invalid_shift_raises_value_error(kwargs, match):
    with pytest.raises(ValueError, match=match):
        make_shift("Walker2d", **kwargs)


def test_ant_overlapping_morphs_rejected():
    with pytest.raises(ValueError, match="overlap"):
        make_shift("Ant", morph={"alllegs": "easy", "halflegs": "hard"})
