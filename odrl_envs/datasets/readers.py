"""Readers for the field's real files: D4RL ``{robot}-medium-v2.hdf5`` and ODRL target files.

Both are D4RL-layout hdf5 files that differ from this package's own files in four ways, all
handled here:

* ``rewards`` may be (N, 1) and ``terminals`` / ``timeouts`` float; they are flattened and cast.
* ``timeouts`` may be missing (ODRL). Episode ends are then inferred the way ODRL's loader does:
  an episode that has not terminated ends after 1,000 steps. Where stored next observations
  exist, a break in them (``next_observations[i] != observations[i+1]``) also ends an episode.
* ``next_observations`` may be missing. They are built **per episode**: ``observations[i+1]``
  inside an episode. The last transition of an episode has no recorded successor; a timeout one
  is dropped (as ``d4rl.qlearning_dataset`` does) and the transition before it becomes the
  timeout, while a terminal one is kept (its terminal flag matters) with ``next_observations``
  equal to its own observation, which every learner masks by ``terminals``. Unlike ODRL's
  loader, no transition is ever linked to the first observation of the next episode.
* Ant files have 111 observation columns (27 + 84 contact forces that gym<=0.21 never computed).
  They are reduced to the 27 of this package's Ant worlds after checking the 84 are all zero.
"""

from __future__ import annotations

import os
import re
from typing import Any

import h5py
import numpy as np

from odrl_envs.datasets.hdf5io import (
    ARRAY_KEYS,
    Dataset,
    DatasetError,
    check_regular_file,
    read_attrs,
    read_dataset,
    read_members,
    validate_arrays,
)
from odrl_envs.datasets.shipped import file_sha256
from odrl_envs.envs import MAX_EPISODE_STEPS, ROBOTS
from odrl_envs.tasks import resolve_task_id, robot_of

ANT_LIVE_DIMS = 27
ANT_V3_DIMS = 111
QUALITIES = ("random", "medium", "medium-expert", "expert")
_ROBOT_BY_LOWER = {r.lower(): r for r in ROBOTS}
_D4RL_NAME = re.compile(r"^(halfcheetah|hopper|walker2d|ant)-(random|medium|medium-replay|medium-expert|expert)-v(\d)$")


def parse_odrl_filename(path: str) -> tuple[str, str]:
    """``hopper_kinematic_legjnt_medium_medium.hdf5`` -> (``Hopper-kinematic-legjnt-medium``, ``medium``).

    The name is ``{env}_{level}_{quality}`` with ``env`` the ODRL task name whose ``-`` became
    ``_`` (spec section 4). Raises ``ValueError`` for a name that does not follow it.
    """

    stem = os.path.basename(path)
    stem = stem[: -len(".hdf5")] if stem.endswith(".hdf5") else stem
    parts = stem.split("_")
    if len(parts) < 4 or parts[-1] not in QUALITIES:
        raise ValueError(
            f"{path}: not an ODRL target file name; expected {{env}}_{{level}}_{{quality}}.hdf5 with quality in "
            f"{', '.join(QUALITIES)}, e.g. hopper_kinematic_legjnt_medium_medium.hdf5"
        )
    quality, level, env = parts[-1], parts[-2], parts[:-2]
    candidate = "-".join(env + [level])
    try:
        task = resolve_task_id(candidate)
    except KeyError:
        raise ValueError(f"{path}: {candidate!r} (from the file name) is not an ODRL task") from None
    return task, quality


def odrl_filename(task: str, quality: str = "medium") -> str:
    """The ODRL file name of ``task``'s target data, e.g. ``ant_friction_0.5_expert.hdf5``."""

    if quality not in QUALITIES:
        raise ValueError(f"quality {quality!r} is not one of {', '.join(QUALITIES)}")
    return resolve_task_id(task).lower().replace("-", "_") + f"_{quality}.hdf5"


def d4rl_task(path: str) -> str:
    """``halfcheetah-medium-v2.hdf5`` -> ``HalfCheetah-source`` (D4RL files come from the source world)."""
    stem = os.path.basename(path)
    stem = stem[: -len(".hdf5")] if stem.endswith(".hdf5") else stem
    m = _D4RL_NAME.match(stem)
    if not m:
        raise ValueError(f"{path}: not a D4RL MuJoCo file name such as hopper-medium-v2.hdf5")
    return f"{_ROBOT_BY_LOWER[m.group(1)]}-source"


def _flag(raw: dict, key: str, n: int, path: str) -> np.ndarray:
    arr = np.asarray(raw[key]).reshape(-1)
    if len(arr) != n:
        raise DatasetError(f"{path}: key {key!r} has length {len(arr)}; expected {n} (the length of 'observations')")
    if arr.dtype != np.bool_ and not np.isin(arr, (0, 1)).all():
        raise DatasetError(f"{path}: key {key!r} must hold only 0/1 (or bool)")
    return arr.astype(bool)


def _drop_ant_contacts(arr: np.ndarray, key: str, path: str) -> np.ndarray:
    extra = arr[:, ANT_LIVE_DIMS:]
    nonzero = np.flatnonzero(np.any(extra != 0, axis=0))
    if len(nonzero):
        raise DatasetError(
            f"{path}: key {key!r} has {arr.shape[1]} columns but columns "
            f"{', '.join(str(ANT_LIVE_DIMS + int(c)) for c in nonzero[:5])} (contact forces) are not all zero; "
            f"expected columns {ANT_LIVE_DIMS}..{arr.shape[1] - 1} to be zero so that they can be dropped to this "
            f"package's {ANT_LIVE_DIMS}-dim Ant observation"
        )
    return arr[:, :ANT_LIVE_DIMS]


def _infer_timeouts(terminals: np.ndarray, obs: np.ndarray, next_obs: np.ndarray | None) -> np.ndarray:
    """ODRL's rule: a non-terminated episode ends after MAX_EPISODE_STEPS steps; also at breaks
    in stored next observations; and the file's last transition ends its episode."""
    n = len(terminals)
    timeouts = np.zeros(n, bool)
    if next_obs is not None and n > 1:
        timeouts[:-1] = np.any(next_obs[:-1] != obs[1:], axis=1) & ~terminals[:-1]
    steps = 0
    for i in range(n):
        steps += 1
        if terminals[i] or timeouts[i]:
            steps = 0
        elif steps == MAX_EPISODE_STEPS:
            timeouts[i] = True
            steps = 0
    if not terminals[-1]:
        timeouts[-1] = True
    return timeouts


def _next_obs_per_episode(obs: np.ndarray, terminals: np.ndarray, timeouts: np.ndarray):
    """Build next observations inside episodes; returns (keep mask, next_obs, new timeouts)."""
    n = len(obs)
    ends = terminals | timeouts
    ends[-1] = True
    next_obs = np.empty_like(obs)
    next_obs[:-1] = obs[1:]
    # An episode's last transition has no recorded successor.
    terminal_ends = ends & terminals
    next_obs[terminal_ends] = obs[terminal_ends]
    keep = ~(ends & ~terminals)
    new_timeouts = np.zeros(n, bool)
    # The transition before a dropped timeout end becomes the episode's timeout, if it is in the
    # same episode (i.e. not itself the end of an earlier episode).
    dropped = np.flatnonzero(~keep)
    prev = dropped - 1
    prev = prev[(prev >= 0) & ~ends[np.maximum(prev, 0)]]
    new_timeouts[prev] = True
    return keep, next_obs, new_timeouts


def read_d4rl_layout(path: str, task: str | None = None, kind: str = "source", origin: str = "d4rl") -> Dataset:
    """Read any D4RL-layout hdf5 file (extra keys such as ``infos/*`` are ignored).

    ``task`` fixes the expected widths (and, for Ant, enables the 111 -> 27 reduction; a file
    with 111 columns is also recognised as Ant by its width). Returns a validated :class:`Dataset`
    whose metadata records ``origin``, the source file and what was inferred.
    """

    check_regular_file(path)
    try:
        with h5py.File(path, "r") as f:
            raw = read_members(f, path, ARRAY_KEYS)  # only data stored in this file, and only what fits
            file_attrs = read_attrs(f.attrs)
    except DatasetError:
        raise
    except (OSError, KeyError, ValueError) as exc:
        raise DatasetError(f"{path}: cannot be read as hdf5 ({exc}); the file is truncated or corrupt") from None
    for key in ("observations", "actions", "rewards", "terminals"):
        if key not in raw:
            raise DatasetError(
                f"{path}: missing key {key!r}; a D4RL/ODRL file needs observations, actions, rewards, terminals"
            )
    obs = np.asarray(raw["observations"])
    if obs.ndim != 2:
        raise DatasetError(f"{path}: key 'observations' has shape {obs.shape}; expected (N, obs_dim)")
    n = len(obs)
    rewards = np.asarray(raw["rewards"]).reshape(n, -1) if np.asarray(raw["rewards"]).size == n else None
    if rewards is None:
        raise DatasetError(f"{path}: key 'rewards' has shape {np.asarray(raw['rewards']).shape}; expected ({n},) or ({n}, 1)")
    rewards = rewards.reshape(n)
    terminals = _flag(raw, "terminals", n, path)
    next_obs = np.asarray(raw["next_observations"]) if "next_observations" in raw else None
    notes: dict[str, Any] = {}

    is_ant = (task is not None and robot_of(task) == "Ant") or obs.shape[1] == ANT_V3_DIMS
    if is_ant and obs.shape[1] == ANT_V3_DIMS:
        obs = _drop_ant_contacts(obs, "observations", path)
        if next_obs is not None:
            if next_obs.ndim != 2 or next_obs.shape[1] != ANT_V3_DIMS:
                raise DatasetError(f"{path}: key 'next_observations' has shape {next_obs.shape}; expected ({n}, {ANT_V3_DIMS})")
            next_obs = _drop_ant_contacts(next_obs, "next_observations", path)
        notes["ant_obs_reduced"] = f"{ANT_V3_DIMS} -> {ANT_LIVE_DIMS} (dropped columns were all zero)"

    if next_obs is not None and next_obs.shape != obs.shape:
        raise DatasetError(f"{path}: key 'next_observations' has shape {next_obs.shape}; expected {obs.shape}")
    if "timeouts" in raw and n > MAX_EPISODE_STEPS and not (_flag(raw, "timeouts", n, path).any() or terminals.any()):
        # no episode ends at all in more than one episode's steps: the flags were not recorded
        import warnings

        warnings.warn(f"{path}: {n} transitions with no terminal and no timeout flag set; episode ends are inferred "
                      f"every {MAX_EPISODE_STEPS} steps as for a file without timeouts", stacklevel=2)
        notes["flags_missing"] = "no terminal or timeout set in the file; episode ends inferred"
        timeouts = _infer_timeouts(terminals, obs, next_obs)
        notes["timeouts_origin"] = f"inferred (every {MAX_EPISODE_STEPS} steps unless terminal)"
    elif "timeouts" in raw:
        timeouts = _flag(raw, "timeouts", n, path)
        if not (terminals[-1] or timeouts[-1]):
            timeouts[-1] = True  # the file ends mid-episode: the budget cut is a timeout
            notes["last_transition_marked_timeout"] = True
        notes["timeouts_origin"] = "stored"
    else:
        timeouts = _infer_timeouts(terminals, obs, next_obs)
        notes["timeouts_origin"] = f"inferred (every {MAX_EPISODE_STEPS} steps unless terminal)"

    arrays = {
        "observations": obs,
        "actions": raw.get("actions"),
        "rewards": rewards,
        "terminals": terminals,
        "timeouts": timeouts,
    }
    if next_obs is not None:
        arrays["next_observations"] = next_obs
        notes["next_observations_origin"] = "stored"
    else:
        keep, built, new_timeouts = _next_obs_per_episode(obs, terminals, timeouts)
        actions = np.asarray(arrays["actions"])
        if len(actions) != n:
            raise DatasetError(f"{path}: key 'actions' has length {len(actions)}; expected {n} (the length of 'observations')")
        arrays = {
            "observations": obs[keep],
            "actions": actions[keep],
            "rewards": rewards[keep],
            "next_observations": built[keep],
            "terminals": terminals[keep],
            "timeouts": (timeouts & keep | new_timeouts)[keep],
        }
        notes["next_observations_origin"] = "built per episode"
        notes["dropped_timeout_transitions"] = int((~keep).sum())

    expected_task = task or file_attrs.get("task")
    validated = validate_arrays(arrays, task=expected_task, source=str(path))
    meta = {
        "task": expected_task,
        "kind": kind,
        "origin": origin,
        "source_file": os.path.abspath(path),
        "source_file_sha256": file_sha256(path),
        **notes,
    }
    return Dataset(validated, meta)


def read_d4rl(path: str, task: str | None = None) -> Dataset:
    """A D4RL MuJoCo file (e.g. ``hopper-medium-v2.hdf5``); task defaults to the robot's source world.
    A given task must be of the robot the file name says."""
    try:
        named = d4rl_task(path)
    except ValueError:
        if task is None:
            raise
        named = task  # not named like a D4RL file: the caller's task is all there is to go by
    if task is None:
        task = named
    elif robot_of(task) != robot_of(named):
        raise DatasetError(f"{path}: a D4RL file of {named.split('-')[0]} (by its name), not of {task}'s robot")
    return read_d4rl_layout(path, task=task, kind="source", origin="d4rl")


def read_odrl(path: str, task: str | None = None) -> Dataset:
    """An ODRL target file (``{env}_{level}_{quality}.hdf5``); task defaults to the one in its name."""
    quality = None
    if task is None:
        task, quality = parse_odrl_filename(path)
    else:
        try:
            named, quality = parse_odrl_filename(path)
        except ValueError:
            pass
        else:
            if named != task:
                raise DatasetError(f"{path}: an ODRL file of {named} (by its name), not of {task}")
    ds = read_d4rl_layout(path, task=task, kind="target", origin="odrl")
    ds.metadata["quality"] = quality
    return ds


def read_any(path: str, task: str | None = None) -> Dataset:
    """A file of this package, D4RL or ODRL, recognised by its attributes and name."""
    check_regular_file(path)  # before h5py opens it: a FIFO would block the open for ever
    try:
        with h5py.File(path, "r") as f:
            ours = "format_version" in f.attrs and "kind" in f.attrs
    except OSError as exc:
        raise DatasetError(f"{path}: cannot be read as hdf5 ({exc}); the file is truncated or corrupt") from None
    if ours:
        return read_dataset(path, task=task)
    # Dispatch on the file name (read_odrl with an explicit task accepts any name, so trying it
    # first would label a D4RL source file as ODRL target data).
    try:
        parse_odrl_filename(path)
    except ValueError:
        pass
    else:
        return read_odrl(path, task=task)
    try:
        d4rl_task(path)
    except ValueError:
        pass
    else:
        return read_d4rl(path, task=task)
    if task is None:
        raise DatasetError(
            f"{path}: neither a file of this package nor named like a D4RL/ODRL file; pass task= to read it "
            "as a D4RL-layout file of that task"
        )
    return read_d4rl_layout(path, task=task, kind="source" if task.endswith("-source") else "target", origin="external")
