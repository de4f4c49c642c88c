"""Gymnasium construction and registration of the ODRL worlds.

A task's edited XML (see :mod:`odrl_envs.shifts`) is written once into a cache directory under a
name derived from its content hash (temporary name + ``os.replace``, so a concurrent process sees
either no file or the whole file) and handed to the unmodified gymnasium v5 env class as its
``xml_file``, together with the source world's kwargs.

Registered on ``import odrl_envs`` (all with a 1000-step limit):

* ``{Robot}-source`` and the 80 ODRL target ids (``HalfCheetah-gravity-0.5`` ...);
* ``{Robot}-gravity`` / ``{Robot}-friction`` with a ``factor=`` kwarg (any positive factor);
* ``{Robot}-shifted`` with ``gravity=``, ``friction=``, ``kinematic=``, ``morph=`` kwargs.

Every target id also accepts ``ant_obs_dim=111`` on Ant (ODRL / D4RL's layout: 84 zero
columns appended) and any other v5 kwarg (``render_mode``, ``reset_noise_scale`` ...).
"""

from __future__ import annotations

import os
import tempfile
import warnings
from collections.abc import Mapping
from functools import cache
from typing import Any

import gymnasium
import numpy as np

from odrl_envs.atomic import atomic_write_text
from odrl_envs.shifts import ASSETS_DIR, base_xml_path, shifted_xml, xml_digest
from odrl_envs.tasks import (
    ROBOTS,
    Shift,
    UnknownTaskError,
    catalogue,
    check_robot,
    close_matches,
    get_task,
    make_shift,
    valid_levels,
)

MAX_EPISODE_STEPS = 1000
_ASSETS = ASSETS_DIR

# The gymnasium v5 class and the kwargs that reproduce ODRL's / D4RL's source world.
SOURCE_ENTRY_POINTS = {
    "HalfCheetah": "gymnasium.envs.mujoco.half_cheetah_v5:HalfCheetahEnv",
    "Hopper": "gymnasium.envs.mujoco.hopper_v5:HopperEnv",
    "Walker2d": "gymnasium.envs.mujoco.walker2d_v5:Walker2dEnv",
    "Ant": "gymnasium.envs.mujoco.ant_v5:AntEnv",
}
SOURCE_KWARGS = {
    "HalfCheetah": {},
    "Hopper": {},
    # Walker2d-v5's default walker2d_v5.xml changes the right foot's friction; ODRL used walker2d.xml.
    "Walker2d": {"xml_file": os.path.join(_ASSETS, "walker2d.xml")},
    # ODRL's Ant-v3 never computed contact forces: no contact cost, 27 live observation dims.
    "Ant": {"include_cfrc_ext_in_observation": False, "contact_cost_weight": 0.0},
}
#: Observation sizes of the source/target worlds (Ant: the 27-dim default).
OBS_DIMS = {"HalfCheetah": 17, "Hopper": 11, "Walker2d": 17, "Ant": 27}
ANT_ODRL_OBS_DIM = 111  # qpos[2:] 13 + qvel 14 + 84 contact-force columns, all zero in ODRL/D4RL


# ----------------------------------------------------------------------------- XML cache


def cache_dir() -> str:
    """Where edited XML files live: $ODRL_ENVS_CACHE, else the user cache dir, else a temp dir."""
    env = os.environ.get("ODRL_ENVS_CACHE")
    if env:
        return os.path.join(env, "xml")
    try:
        import platformdirs

        return os.path.join(platformdirs.user_cache_dir("odrl_envs"), "xml")
    except ImportError:  # platformdirs is a dependency, but do not fail on its absence
        return os.path.join(tempfile.gettempdir(), f"odrl_envs-{os.getuid()}", "xml")


_PATHS: dict[tuple[str, str], str] = {}


def xml_file_for(robot: str, shift: Shift) -> str:
    """Path of a complete XML file of `robot` under `shift`; the base asset for the identity.

    The file name carries the content hash, so a file that exists is the right one; it is
    written atomically, so concurrent processes never read a half-written file.
    """
    robot = check_robot(robot)
    if shift.is_identity:
        return base_xml_path(robot)
    text = shifted_xml(robot, shift)
    directory = cache_dir()
    key = (directory, xml_digest(text))
    path = _PATHS.get(key)
    if path is not None and os.path.exists(path):
        return path
    name = f"{robot.lower()}-{key[1][:24]}.xml"
    path = os.path.join(directory, name)
    if not os.path.exists(path):
        try:
            atomic_write_text(path, text)
        except OSError as exc:  # a read-only or full cache: a private temporary one still works
            fallback = os.path.join(tempfile.gettempdir(), f"odrl_envs-{os.getuid()}", "xml")
            if os.path.abspath(directory) == fallback:
                raise OSError(f"cannot write the world's XML to {directory} ({exc.strerror}); set ODRL_ENVS_CACHE "
                              "to a writable directory") from None
            warnings.warn(f"odrl_envs: XML cache {directory} is not writable ({exc.strerror}); using {fallback} "
                          "(set ODRL_ENVS_CACHE to choose another)", stacklevel=2)
            path = os.path.join(fallback, name)
            if not os.path.exists(path):
                atomic_write_text(path, text)
    _PATHS[key] = path
    return path


# ----------------------------------------------------------------------------- env construction


class UnknownEnvError(gymnasium.error.NameNotFound, UnknownTaskError):
    """gymnasium's NameNotFound for an unknown id, with the closest valid ids in the message.

    Also a KeyError and a ValueError (via UnknownTaskError)."""


class AntODRLObservation(gymnasium.ObservationWrapper):
    """Ant's 27-dim observation + 84 zero columns = ODRL/D4RL's 111-dim layout.

    ODRL's Ant-v3 (mujoco-py >= 2.0) never computed contact forces, so those 84 entries of its
    observations (and of D4RL's ant datasets) are always 0.
    """

    def __init__(self, env: gymnasium.Env):
        super().__init__(env)
        n = env.observation_space.shape[0]
        if n != OBS_DIMS["Ant"]:
            raise ValueError(f"AntODRLObservation expects a 27-dim Ant observation, got {n}")
        self.observation_space = gymnasium.spaces.Box(
            -np.inf, np.inf, (ANT_ODRL_OBS_DIM,), np.float64
        )

    def observation(self, observation: np.ndarray) -> np.ndarray:
        return np.concatenate([observation, np.zeros(ANT_ODRL_OBS_DIM - observation.shape[0])])


@cache
def _env_class(robot: str):
    module, name = SOURCE_ENTRY_POINTS[robot].split(":")
    return getattr(__import__(module, fromlist=[name]), name)


def build_env(robot: str, shift: Shift, *, ant_obs_dim: int = 27, **env_kwargs: Any) -> gymnasium.Env:
    """The (un-time-limited) v5 env of `robot` under `shift` with the source world's kwargs.

    Args:
        robot: HalfCheetah, Hopper, Walker2d or Ant.
        shift: the change (validated here).
        ant_obs_dim: Ant only: 27 (gymnasium layout without contact forces) or 111 (ODRL/D4RL).
        **env_kwargs: passed to the v5 class; they override the source kwargs (not ``xml_file``).
    """
    robot = check_robot(robot)
    shift.validate(robot)
    if "xml_file" in env_kwargs:
        raise ValueError("xml_file is set by the task; build a world with make_shifted() instead")
    if robot == "Ant":
        if ant_obs_dim not in (OBS_DIMS["Ant"], ANT_ODRL_OBS_DIM):
            raise ValueError(f"ant_obs_dim must be 27 or 111, got {ant_obs_dim!r}")
    elif ant_obs_dim != 27:
        raise ValueError(f"ant_obs_dim applies to Ant only, not {robot}")
    kwargs = {**SOURCE_KWARGS[robot], **env_kwargs, "xml_file": xml_file_for(robot, shift)}
    env = _env_class(robot)(**kwargs)
    if robot == "Ant" and ant_obs_dim == ANT_ODRL_OBS_DIM:
        env = AntODRLObservation(env)
    return env


_SHIFT_KWARGS = ("factor", "gravity", "friction", "kinematic", "morph")


def make_task_env(task: str, **kwargs: Any) -> gymnasium.Env:
    """Entry point of the catalogued ids: the env of `task` (canonical id or ODRL spelling)."""
    spec = get_task(task)
    bad = [k for k in _SHIFT_KWARGS if k in kwargs]
    if bad:
        raise ValueError(
            f"{spec.id} is a fixed task (level {spec.level}); it takes no {', '.join(bad)}. "
            f"For other values use gymnasium.make('{spec.robot}-shifted', gravity=..., friction=..., "
            f"kinematic=..., morph=...) or gymnasium.make('{spec.robot}-gravity', factor=...)"
        )
    return build_env(spec.robot, spec.shift, **kwargs)


def make_factor_env(robot: str, kind: str, factor: float | None = None, **kwargs: Any) -> gymnasium.Env:
    """Entry point of ``{Robot}-gravity`` / ``{Robot}-friction``: any positive ``factor``."""
    if factor is None:
        raise ValueError(
            f"{robot}-{kind} needs a factor, e.g. gymnasium.make('{robot}-{kind}', factor=0.75)"
        )
    return build_env(robot, make_shift(robot, **{kind: factor}), **kwargs)


def make_shifted_env(
    robot: str,
    gravity: float | None = None,
    friction: float | None = None,
    kinematic: Mapping[str, float | str] | None = None,
    morph: Mapping[str, str] | None = None,
    **kwargs: Any,
) -> gymnasium.Env:
    """Entry point of ``{Robot}-shifted``: any combination of shifts (see tasks.make_shift)."""
    shift = make_shift(robot, gravity=gravity, friction=friction, kinematic=kinematic, morph=morph)
    return build_env(robot, shift, **kwargs)


def make_shifted(
    robot: str,
    *,
    gravity: float | None = None,
    friction: float | None = None,
    kinematic: Mapping[str, float | str] | None = None,
    morph: Mapping[str, str] | None = None,
    **kwargs: Any,
) -> gymnasium.Env:
    """``gymnasium.make`` of a world with arbitrary shifts, e.g.
    ``make_shifted("Walker2d", gravity=0.75, friction=2.0)`` or
    ``make_shifted("Hopper", kinematic={"footjnt": 0.3}, morph={"torso": "easy"})``.

    Factors must be positive and finite; kinematic values may be a level name; morph values are
    level names (easy/medium/hard). Other kwargs go to gymnasium.make / the v5 class.
    """
    robot = check_robot(robot)
    make_shift(robot, gravity=gravity, friction=friction, kinematic=kinematic, morph=morph)  # fail early
    return gymnasium.make(
        f"{robot}-shifted", gravity=gravity, friction=friction, kinematic=kinematic, morph=morph, **kwargs
    )


def make(task: str, **kwargs: Any) -> gymnasium.Env:
    """``gymnasium.make`` that also accepts ODRL's spellings and explains unknown ids.

    Ant-only kwarg: ``ant_obs_dim=111`` for ODRL/D4RL's observation layout (works for
    ``Ant-source`` too). Unknown ids raise gymnasium's own error with the closest valid ids added.
    """
    try:
        task_id = get_task(task).id
    except UnknownTaskError:
        task_id = task  # maybe a parametric id (HalfCheetah-gravity) or any gymnasium id
    ant_obs_dim = kwargs.pop("ant_obs_dim", None)
    spec = catalogue().get(task_id)
    if spec is not None and spec.kind == "source" and ant_obs_dim is not None:
        # The source ids use the plain gymnasium class (kept exactly as the behaviour policies
        # were trained); apply the ODRL layout as a wrapper here.
        if spec.robot != "Ant" or ant_obs_dim not in (27, ANT_ODRL_OBS_DIM):
            raise ValueError(f"ant_obs_dim must be 27 or 111 and applies to Ant only, got {ant_obs_dim!r}")
        env = gymnasium.make(task_id, **kwargs)
        return AntODRLObservation(env) if ant_obs_dim == ANT_ODRL_OBS_DIM else env
    if ant_obs_dim is not None:
        kwargs["ant_obs_dim"] = ant_obs_dim
    try:
        return gymnasium.make(task_id, **kwargs)
    except gymnasium.error.Error as e:
        if task_id in gymnasium.registry:
            raise
        if not isinstance(e, gymnasium.error.NameNotFound):
            raise
        low = str(task).lower()
        hint = close_matches(task) + [i for i in _parametric_ids() if low.startswith(i.lower())]
        msg = f"{e}" + (f" Closest valid ids: {', '.join(dict.fromkeys(hint))}." if hint else "")
        levels = valid_levels(str(task))
        if levels:
            msg += f" Valid levels for {levels[0]}: {', '.join(levels[1])}"
            if "gravity" in levels[0] or "friction" in levels[0]:
                msg += f" (other factors: gymnasium.make('{levels[0]}', factor=...))"
            msg += "."
        msg += " All task ids: odrl_envs.task_ids()."
        raise UnknownEnvError(msg) from None


# ----------------------------------------------------------------------------- registration


def _parametric_ids() -> list[str]:
    return [f"{r}-{k}" for r in ROBOTS for k in ("gravity", "friction", "shifted")]


def _register(env_id: str, entry_point, kwargs: dict) -> None:
    if env_id not in gymnasium.registry:
        gymnasium.register(
            id=env_id, entry_point=entry_point, max_episode_steps=MAX_EPISODE_STEPS, kwargs=kwargs
        )


def register_all() -> None:
    """Register every id (idempotent; run on ``import odrl_envs``)."""
    for spec in catalogue().values():
        if spec.kind == "source":
            # Unchanged since the behaviour policies were trained: the plain v5 class + kwargs.
            _register(spec.id, SOURCE_ENTRY_POINTS[spec.robot], dict(SOURCE_KWARGS[spec.robot]))
        else:
            _register(spec.id, "odrl_envs.envs:make_task_env", {"task": spec.id})
    for robot in ROBOTS:
        for kind in ("gravity", "friction"):
            _register(f"{robot}-{kind}", "odrl_envs.envs:make_factor_env", {"robot": robot, "kind": kind})
        _register(f"{robot}-shifted", "odrl_envs.envs:make_shifted_env", {"robot": robot})


register_all()
