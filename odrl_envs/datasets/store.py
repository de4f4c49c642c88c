"""The data store: ``load(task, kind)`` returns a validated dataset, building it when absent.

Files live in the data directory: ``$ODRL_DATA_DIR`` if set, else the user cache directory
(``platformdirs.user_cache_dir("odrl_envs")``, e.g. ``~/.cache/odrl_envs``)::

    {data_dir}/source/{Robot}-source_n{N}_seed{S}.hdf5
    {data_dir}/target/{Task}_n{N}_ft{F}_seed{S}.hdf5             (the source policy fine-tuned F steps)
    {data_dir}/target/{Task}_n{N}_target-policy_seed{S}.hdf5     (the task's shipped target-world policy)

Target qualities other than medium add their name after the task (``{Task}_expert_n{N}_...``).
A task's default medium target data come from its shipped target-world medium policy where one
ships (:func:`~odrl_envs.datasets.shipped.shipped_target_policy`: tasks where the fine-tuned
source policy misses ODRL's medium band), else from the source policy fine-tuned
``DEFAULT_FINETUNE_STEPS`` there; its default expert data likewise from its shipped expert policy
where one ships, else from the source policy fine-tuned ``EXPERT_FINETUNE_STEPS``. An explicit
``finetune_steps`` or ``policy_dir`` always means the (given or shipped) source policy fine-tuned
that long.

The name encodes every setting that changes the data, so different settings never share a file.
A file that exists but is truncated, corrupt, invalid or made with other settings is reported
with its path and the way out (delete it); it is never used and never overwritten.
"""

from __future__ import annotations

import os
import sys
from typing import Any

from odrl_envs.atomic import check_writable_dir, open_lock_file
from odrl_envs.datasets.collection import (
    DEFAULT_SOURCE_ENVS,
    TARGET_QUALITIES,
    collect_source,
    collect_target,
    default_finetune_steps,
    robot_of,
)
from odrl_envs.datasets.hdf5io import Dataset, DatasetError, read_dataset, write_dataset
from odrl_envs.datasets.minari_io import from_minari
from odrl_envs.datasets.readers import read_any
from odrl_envs.datasets.shipped import POLICY_DIR, WEIGHTS_FILE, file_sha256, shipped_target_policy, target_quality_band
from odrl_envs.envs import ROBOTS
from odrl_envs.tasks import resolve_task_id

DEFAULT_SOURCE_TRANSITIONS = 1_000_000
DEFAULT_TARGET_TRANSITIONS = 5_000


def data_dir() -> str:
    """``$ODRL_DATA_DIR``, else the user cache directory of ``odrl_envs``."""
    env = os.environ.get("ODRL_DATA_DIR")
    if env:
        return os.path.abspath(os.path.expanduser(env))
    import platformdirs

    return platformdirs.user_cache_dir("odrl_envs")


def _canonical(task: str, kind: str) -> str:
    if kind not in ("source", "target"):
        raise ValueError(f"kind {kind!r} is not 'source' or 'target'")
    if task in ROBOTS:  # a bare robot name stands for its source world
        task = f"{task}-source"
    try:
        task = resolve_task_id(task)
    except KeyError:
        raise ValueError(f"unknown task {task!r}; pass a canonical id such as 'HalfCheetah-gravity-0.5'") from None
    if kind == "source":
        return f"{robot_of(task)}-source"
    if task.endswith("-source"):
        raise ValueError(f"{task!r} is a source world; kind='target' needs a target task such as 'Hopper-gravity-0.5'")
    return task


def dataset_path(
    task: str,
    kind: str = "source",
    n_transitions: int | None = None,
    seed: int = 0,
    finetune_steps: int | None = None,
    root: str | None = None,
    quality: str = "medium",
) -> str:
    """Where :func:`load` keeps the dataset with these settings (it may not exist yet).

    For ``kind="source"`` any task of a robot maps to that robot's source data. A target quality
    other than medium adds its name (medium files keep the names they always had).
    """

    name = _canonical(task, kind)
    root = root or data_dir()
    if kind == "source":
        n = DEFAULT_SOURCE_TRANSITIONS if n_transitions is None else int(n_transitions)
        return os.path.join(root, "source", f"{name}_n{n}_seed{int(seed)}.hdf5")
    n = DEFAULT_TARGET_TRANSITIONS if n_transitions is None else int(n_transitions)
    q = "" if quality == "medium" else f"_{quality}"
    if default_target_policy(name, quality, finetune_steps) is not None:
        return os.path.join(root, "target", f"{name}{q}_n{n}_target-policy_seed{int(seed)}.hdf5")
    ft = default_finetune_steps(quality) if finetune_steps is None or quality == "random" else int(finetune_steps)
    return os.path.join(root, "target", f"{name}{q}_n{n}_ft{ft}_seed{int(seed)}.hdf5")


def default_target_policy(task: str, quality: str = "medium", finetune_steps: int | None = None,
                          policy_dir: str | None = None) -> str | None:
    """The shipped target-world policy that collects ``task``'s target data of ``quality`` (medium
    or expert) when the request leaves the policy and the fine-tuning to the store, else None."""
    if finetune_steps is not None or policy_dir is not None:
        return None

    return shipped_target_policy(task, quality)


def _expected(kind: str, task: str, n: int, seed: int, ft: int | None, quality: str = "medium",
              target_policy: str | None = None) -> dict[str, Any]:
    expected = {"task": task, "kind": kind, "n_transitions": n, "seed": seed}
    if kind == "target":
        expected["finetune_steps"] = ft
        if quality != "medium":
            expected["quality"] = quality
    if target_policy is not None:  # the file must hold that policy's data, not the source policy's as is
        expected["behaviour_policy.env_id"] = task
    return expected


def _metadata_value(metadata: dict[str, Any], key: str) -> Any:
    value: Any = metadata
    for part in key.split("."):
        value = value.get(part) if isinstance(value, dict) else None
    return value


def load(
    task: str,
    kind: str = "source",
    *,
    path: str | None = None,
    n_transitions: int | None = None,
    seed: int = 0,
    finetune_steps: int | None = None,
    build: bool = True,
    policy_dir: str | None = None,
    root: str | None = None,
    progress: bool = True,
    quality: str = "medium",
) -> Dataset:
    """A validated dataset for ``task``.

    * ``path`` given: that file (this package's format, a D4RL ``*-medium-v2.hdf5`` or an ODRL
      ``{env}_{level}_{quality}.hdf5``) or a local Minari dataset ``minari://ID``, validated
      against the task; nothing is built.
    * otherwise the store's file for (task, kind, n_transitions, seed, finetune_steps) under
      ``root`` (default :func:`data_dir`). When absent and ``build`` is true it is collected
      (a message and a progress bar), written atomically and returned; ``build=False`` raises
      ``FileNotFoundError`` with the command that builds it.

    ``kind="source"``: ``{Robot}-source`` data of ``task``'s robot (default 1,000,000
    transitions). ``kind="target"``: ``task``'s target data of ``quality`` (default 5,000
    transitions; medium and expert: the task's shipped target-world policy of that quality as it is
    where one ships, else the source policy fine-tuned ``finetune_steps``, default
    :func:`~odrl_envs.datasets.collection.default_finetune_steps`).
    Env counts are the collectors' defaults, so a stored file is a function of its name's settings.
    Raises :class:`DatasetError` for a stored file that is corrupt or was made with other
    settings; such a file is left in place for the user to inspect or delete.
    """
    name = _canonical(task, kind)
    if path is not None and os.fspath(path).startswith("minari://"):
        return from_minari(os.fspath(path), task=name)
    if path is not None:
        return read_any(os.fspath(path), task=name)

    n = int(n_transitions if n_transitions is not None else (DEFAULT_SOURCE_TRANSITIONS if kind == "source" else DEFAULT_TARGET_TRANSITIONS))

    if quality not in TARGET_QUALITIES:
        raise ValueError(f"target quality {quality!r} unknown; expected one of {', '.join(TARGET_QUALITIES)}")
    quality = quality if kind == "target" else "medium"
    ft = int(default_finetune_steps(quality) if finetune_steps is None or quality == "random" else finetune_steps) \
        if kind == "target" else None
    target_policy = default_target_policy(name, quality, finetune_steps, policy_dir) if kind == "target" else None
    if target_policy is not None:  # collected by it as it is
        ft, policy_dir = 0, target_policy
    file = dataset_path(name, kind, n, seed, None if target_policy else ft, root=root, quality=quality)
    if os.path.exists(file):
        try:
            ds = read_dataset(file, task=name)
        except DatasetError as exc:
            raise DatasetError(f"{exc}\nThe data store did not use or overwrite it; delete {file} to rebuild it.") from None
        for key, want in _expected(kind, name, n, seed, ft, quality, target_policy).items():
            if _metadata_value(ds.metadata, key) != want:
                raise DatasetError(
                    f"{file}: metadata {key}={_metadata_value(ds.metadata, key)!r}; expected {want!r} for this request. The file was "
                    f"not made with these settings; delete it to rebuild"
                )
        _check_behaviour_policy(ds, file, name, policy_dir)
        return ds

    command = _command(name, kind, n, seed, None if target_policy else ft) + ("" if quality == "medium" else f" --quality {quality}")
    if not build:
        raise FileNotFoundError(f"no {kind} dataset for {name} at {file}; build it with `{command}` or pass build=True")

    check_writable_dir(os.path.dirname(file), "the data directory",
                       "set ODRL_DATA_DIR to a writable directory (collecting would be lost on the first write)")
    import fcntl

    # two processes that need the same missing dataset build it once: the second waits, then reads it
    lock = open_lock_file(f"{file}.lock")  # never through a symlink, never a FIFO
    try:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            if os.path.exists(file):
                return load(task, kind, n_transitions=n, seed=seed, finetune_steps=None if target_policy else ft,
                            build=False, root=root, quality=quality)
            return _build(name, kind, n, seed, ft, file, policy_dir, progress, quality)
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)
    finally:
        os.close(lock)


def _check_behaviour_policy(ds: Dataset, file: str, task: str, policy_dir: str | None) -> None:
    """A stored file collected by a behaviour policy must come from the policy in use now: the
    shipped policies change between versions, and the file's name does not say which made it."""
    made_by = ds.metadata.get("behaviour_sha256")
    if made_by is None:  # uniform-random data, or a file from before policies were recorded
        return

    weights = os.path.join(policy_dir or os.path.join(POLICY_DIR, robot_of(task)), WEIGHTS_FILE)
    if not os.path.exists(weights):
        return
    current = file_sha256(weights)
    if made_by != current:
        raise DatasetError(
            f"{file}: collected by behaviour policy {made_by[:12]}..., but the policy in use is {current[:12]}... "
            f"({weights}); delete the file to rebuild it with the current policy, or pass that policy's directory"
        )


def _build(name: str, kind: str, n: int, seed: int, ft: int | None, file: str, policy_dir: str | None,
           progress: bool, quality: str = "medium") -> Dataset:
    print(f"odrl_envs: building the {kind} dataset of {name} ({n} transitions, seed {seed}) -> {file}", file=sys.stderr)
    if kind == "source":
        ds = collect_source(name, n, seed=seed, n_envs=DEFAULT_SOURCE_ENVS, policy_dir=policy_dir, progress=progress)
    else:
        ds = collect_target(name, n, finetune_steps=ft, seed=seed, policy_dir=policy_dir, progress=progress,
                            quality=quality)
        note = target_quality_note(ds.metadata)
        if note:
            print(f"odrl_envs: note: {note}", file=sys.stderr)
    ds.metadata = write_dataset(file, ds, ds.metadata)
    return ds


def target_quality_note(meta: dict) -> str | None:
    """What to tell the user when target data miss the quality they were asked for (None: they meet
    it), with the way out. A target-world policy was held to its band on 30 episodes when it was
    made, so its data are not judged by their few episodes; fine-tuned data only have these."""

    task, detail, quality = meta["task"], meta.get("quality_detail", {}), meta.get("quality")
    if quality == "expert":
        policy = meta.get("behaviour_policy", {})
        low, high = target_quality_band("expert")
        held_score = policy.get("eval_normalized_score") if policy.get("env_id") == task else None
        held = held_score is not None and low <= held_score <= high
        if held or detail.get("in_odrl_expert_band", True):
            return None
        low, high = detail["odrl_expert_band"]
        return (f"these expert data of {task} score {detail['normalized_score']:.1f} (after {detail['finetune_steps']:,} "
                f"SAC steps there), outside ODRL's expert band [{low:.1f}, {high:.1f}]; a policy trained there to it "
                f"(resumable, selected by its data): `python -m odrl_envs.collect behaviour --task {task} --select "
                f"expert --init-from {os.path.join(POLICY_DIR, robot_of(task))}` (it ships to policies/experts/{task}), "
                f"then `python -m odrl_envs.collect target --task {task} --quality expert` collects with it")
    fine_tuned = "odrl_medium_band" in detail and meta["behaviour_policy"]["env_id"] != task
    if fine_tuned and not detail["in_odrl_medium_band"]:
        low, high = detail["odrl_medium_band"]
        return (f"these medium data of {task} score {detail['normalized_score']:.1f}, outside ODRL's medium band "
                f"[{low:.1f}, {high:.1f}]; a policy trained there matches it: `python -m odrl_envs.collect behaviour "
                f"--task {task} --select data --init-from {os.path.join(POLICY_DIR, robot_of(task))}`")
    return None


def _command(task: str, kind: str, n: int, seed: int, ft: int | None) -> str:
    """The CLI line that builds the file; ``ft`` None: the store's default (the task's target-world policy)."""
    if kind == "source":
        return f"python -m odrl_envs.collect source --robot {task.split('-')[0]} --transitions {n} --seed {seed}"
    finetune = "" if ft is None else f" --finetune-steps {ft}"
    return f"python -m odrl_envs.collect target --task {task} --transitions {n}{finetune} --seed {seed}"
