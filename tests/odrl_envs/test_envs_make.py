"""Construction and registration of the worlds as gymnasium environments."""

from __future__ import annotations

import os
import subprocess
import sys

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import odrl_envs
from odrl_envs.envs import SOURCE_KWARGS, xml_file_for
from odrl_envs.shifts import base_xml_path, shifted_xml
from odrl_envs.tasks import make_shift

ONE_PER_KIND = [
    "HalfCheetah-gravity-0.1", "HalfCheetah-friction-5.0", "HalfCheetah-kinematic-footjnt-hard",
    "HalfCheetah-morph-thigh-medium",
    "Hopper-gravity-2.0", "Hopper-friction-0.1", "Hopper-kinematic-legjnt-easy", "Hopper-morph-foot-hard",
    "Walker2d-gravity-5.0", "Walker2d-friction-0.5", "Walker2d-kinematic-thighjnt-medium",
    "Walker2d-morph-leg-hard",
    "Ant-gravity-0.5", "Ant-friction-2.0", "Ant-kinematic-anklejnt-hard", "Ant-morph-halflegs-easy",
]
SOURCES = [f"{r}-source" for r in odrl_envs.ROBOTS]
OBS = {"HalfCheetah": 17, "Hopper": 11, "Walker2d": 17, "Ant": 27}


@pytest.fixture(autouse=True)
def _private_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("ODRL_ENVS_CACHE", str(tmp_path / "cache"))


@pytest.mark.parametrize("task", SOURCES + ONE_PER_KIND)
def test_env_checker_and_limits(task):
    env = gymnasium.make(task)
    check_env(env.unwrapped, skip_render_check=True)
    assert env.spec.max_episode_steps == 1000
    robot = task.split("-")[0]
    assert env.observation_space.shape == (OBS[robot],)
    env.close()


def _rollout(env, seed: int, steps: int = 60):
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    out = [obs]
    rewards = []
    for _ in range(steps):
        obs, r, term, trunc, _ = env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
        out.append(obs)
        rewards.append(r)
        if term or trunc:
            break
    return np.array(out), np.array(rewards)


@pytest.mark.parametrize("task", ["HalfCheetah-morph-torso-hard", "Ant-kinematic-hipjnt-medium", "Hopper-friction-5.0"])
def test_seeded_resets_are_reproducible(task):
    a, ra = _rollout(gymnasium.make(task), seed=3)
    b, rb = _rollout(gymnasium.make(task), seed=3)
    c, _ = _rollout(gymnasium.make(task), seed=4)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(ra, rb)
    assert not np.array_equal(a[0], c[0])


UNMODIFIED = {
    "HalfCheetah": ("HalfCheetah-v5", {}),
    "Hopper": ("Hopper-v5", {}),
    "Walker2d": ("Walker2d-v5", {"xml_file": os.path.join(os.path.dirname(base_xml_path("Hopper")), "walker2d.xml")}),
    "Ant": ("Ant-v5", {"include_cfrc_ext_in_observation": False, "contact_cost_weight": 0.0}),
}


@pytest.mark.parametrize("robot", odrl_envs.ROBOTS)
def test_source_steps_like_unmodified_gymnasium_env(robot):
    env_id, kwargs = UNMODIFIED[robot]
    a, ra = _rollout(gymnasium.make(f"{robot}-source"), seed=7)
    b, rb = _rollout(gymnasium.make(env_id, **kwargs), seed=7)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(ra, rb)
    # ... and a target world of the same robot does not
    c, _ = _rollout(gymnasium.make(f"{robot}-gravity-0.5"), seed=7)
    assert not np.allclose(a[-1], c[-1])


def test_walker2d_source_is_walker2d_xml_not_v5():
    src = gymnasium.make("Walker2d-source").unwrapped.model
    v5 = gymnasium.make("Walker2d-v5").unwrapped.model
    diff = np.argwhere(~np.isclose(src.geom_friction, v5.geom_friction))
    assert [src.geom(int(i)).name for i in np.unique(diff[:, 0])] == ["foot_geom"]
    assert src.geom("foot_geom").friction[0] == 0.9
    assert SOURCE_KWARGS["Walker2d"]["xml_file"].endswith("walker2d.xml")


def test_source_ids_are_the_plain_v5_classes():
    env = gymnasium.make("Ant-source")
    assert type(env.unwrapped).__name__ == "AntEnv"
    assert env.unwrapped._contact_cost_weight == 0.0
    assert env.spec.entry_point == "gymnasium.envs.mujoco.ant_v5:AntEnv"


def test_target_env_uses_cached_xml_written_whole(tmp_path):
    env = gymnasium.make("Hopper-morph-torso-easy")
    path = env.unwrapped.fullpath
    assert path.startswith(str(tmp_path / "cache"))
    with open(path, encoding="utf-8") as f:
        assert f.read() == shifted_xml("Hopper", odrl_envs.get_task("Hopper-morph-torso-easy").shift)
    assert not [n for n in os.listdir(os.path.dirname(path)) if n.startswith(".tmp-")]
    assert xml_file_for("Hopper", odrl_envs.get_task("Hopper-morph-torso-easy").shift) == path
    assert env.unwrapped.model.geom("torso_geom").size[0] == pytest.approx(0.075)


def test_ant_odrl_layout_appends_84_zero_columns():
    for task in ("Ant-morph-alllegs-easy", "Ant-source"):
        wide = odrl_envs.make(task, ant_obs_dim=111)
        narrow = odrl_envs.make(task)
        assert wide.observation_space.shape == (111,)
        a, _ = _rollout(wide, seed=1, steps=20)
        b, _ = _rollout(narrow, seed=1, steps=20)
        np.testing.assert_array_equal(a[:, :27], b)
        assert np.all(a[:, 27:] == 0.0)
    with pytest.raises(ValueError, match="27 or 111"):
        odrl_envs.make("Ant-gravity-0.5", ant_obs_dim=105)
    with pytest.raises(ValueError, match="Ant only"):
        odrl_envs.make("Hopper-gravity-0.5", ant_obs_dim=111)


def test_parametric_ids_and_make_shifted():
    env = gymnasium.make("HalfCheetah-gravity", factor=0.75)
    np.testing.assert_allclose(env.unwrapped.model.opt.gravity, [0, 0, -9.81 * 0.75])
    assert env.spec.max_episode_steps == 1000
    env = odrl_envs.make_shifted("Walker2d", gravity=0.75, friction=2.0)
    m = env.unwrapped.model
    np.testing.assert_allclose(m.opt.gravity, [0, 0, -9.81 * 0.75])
    assert m.geom("foot_left_geom").friction[0] == pytest.approx(3.8)
    # a fixed factor through the parametric id builds the same model as the catalogued id
    a = gymnasium.make("Ant-friction", factor=2.0).unwrapped.model
    b = gymnasium.make("Ant-friction-2.0").unwrapped.model
    np.testing.assert_array_equal(a.geom_friction, b.geom_friction)


def test_odrl_spelling_through_make():
    env = odrl_envs.make("hopper-kinematic-legjnt-easy")
    assert env.spec.id == "Hopper-kinematic-legjnt-easy"
    np.testing.assert_allclose(np.degrees(env.unwrapped.model.joint("leg_joint").range), [-120, 0])


@pytest.mark.parametrize(
    "call, exc, match",
    [
        (lambda: odrl_envs.make("HalfCheetah-gravty-0.5"), gymnasium.error.NameNotFound, "HalfCheetah-gravity-0.5"),
        (lambda: odrl_envs.make("Hopper-friction-0.7"), ValueError, "0.1, 0.5, 2.0, 5.0"),
        (lambda: gymnasium.make("HalfCheetah-gravity", factor=0.0), ValueError, "positive"),
        (lambda: gymnasium.make("HalfCheetah-gravity", factor=float("nan")), ValueError, "positive"),
        (lambda: gymnasium.make("HalfCheetah-friction"), ValueError, "needs a factor"),
        (lambda: gymnasium.make("HalfCheetah-gravity-0.5", factor=0.7), ValueError, "fixed task"),
        (lambda: gymnasium.make("Hopper-morph-foot-easy", xml_file="x.xml"), ValueError, "xml_file"),
        (lambda: odrl_envs.make_shifted("Ant", morph={"alllegs": "extreme"}), ValueError, "easy, medium, hard"),
        (lambda: odrl_envs.make_shifted("Cheetah", gravity=2.0), ValueError, "HalfCheetah, Hopper"),
    ],
)
def test_bad_input_errors(call, exc, match):
    with pytest.raises(exc, match=match):
        call()


def test_module_prefix_without_explicit_import(tmp_path):
    code = (
        "import gymnasium\n"
        "env = gymnasium.make('odrl_envs:HalfCheetah-gravity-0.5')\n"
        "print(env.unwrapped.model.opt.gravity[2])\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
        env={**os.environ, "ODRL_ENVS_CACHE": str(tmp_path / "c2")},
    )
    assert out.returncode == 0, out.stderr
    assert float(out.stdout.strip().splitlines()[-1]) == pytest.approx(-4.905)


def test_identity_shift_uses_base_asset():
    assert xml_file_for("Walker2d", make_shift("Walker2d")) == base_xml_path("Walker2d")
