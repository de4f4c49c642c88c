"""Minari (Farama's successor to D4RL) datasets: export this package's datasets and read them back.

    from odrl_envs import datasets
    datasets.to_minari(ds)                                   # -> odrl/halfcheetah-gravity-0_5/medium-v0
    ds = datasets.from_minari("odrl/halfcheetah-gravity-0_5/medium-v0")
    ds = datasets.load("HalfCheetah-gravity-0.5", kind="target", path="minari://odrl/halfcheetah-gravity-0_5/medium-v0")

Offline only: datasets live under ``$MINARI_DATASETS_PATH`` (Minari's own default otherwise);
nothing is downloaded. Requires the optional extra ``pip install -e ".[minari]"``.

What a Minari dataset holds here: one episode per episode of the dataset (cut at terminals and
timeouts), observations (T + 1, obs) with the final next observation, actions, rewards,
terminations (our ``terminals``) and truncations (our ``timeouts``). The env spec is the
registered id's, made portable (the ``odrl_envs.envs:make_task_env`` entry point with the task
id, never an absolute XML path), so ``recover_environment()`` works on any machine with
``odrl_envs`` installed. ``ref_min_score`` / ``ref_max_score`` are the ODRL reference returns;
note that Minari's normalized score is a fraction where ours is x100. The content hash, kind and
provenance go in the description as JSON.
"""

from __future__ import annotations

import json
import os
import re
import shutil
from typing import Any

import numpy as np

from odrl_envs.datasets.episodes import episode_bounds
from odrl_envs.datasets.hdf5io import Dataset, DatasetError, content_sha256, validate_arrays
from odrl_envs.scores import reference_scores
from odrl_envs.tasks import resolve_task_id

SCHEME = "minari://"


def _minari():
    try:
        import minari
    except ImportError:
        raise ImportError('Minari is not installed; pip install -e ".[minari]" (minari[hdf5])') from None
    return minari


def minari_id(task: str, quality: str = "medium", version: int = 0) -> str:
    """``HalfCheetah-gravity-0.5`` -> ``odrl/halfcheetah-gravity-0_5/medium-v0`` (Minari ids hold no dot)."""

    env_name = resolve_task_id(task).lower().replace(".", "_")
    if not re.fullmatch(r"[a-z0-9_]+", quality):
        raise ValueError(f"quality {quality!r} must be lower-case letters, digits or '_' (a Minari dataset name)")
    return f"odrl/{env_name}/{quality}-v{int(version)}"


def portable_env_spec(task: str):
    """The registered spec of ``task`` with the task-id entry point: no absolute path inside."""
    import dataclasses

    import gymnasium

    task = resolve_task_id(task)
    return dataclasses.replace(gymnasium.spec(task), entry_point="odrl_envs.envs:make_task_env", kwargs={"task": task})


def to_minari(dataset: Dataset, dataset_id: str | None = None, *, quality: str | None = None,
              author: str = "odrl_envs", overwrite: bool = False):
    """Write ``dataset`` as a local Minari dataset (id from :func:`minari_id` unless given)."""
    minari = _minari()
    from minari.data_collector import EpisodeBuffer

    md = dict(dataset.metadata)
    task = md.get("task")
    if not task:
        raise DatasetError("to_minari: the dataset's metadata names no task")
    quality = quality or str(md.get("quality") or "medium")
    dataset_id = dataset_id or minari_id(task, quality)
    if dataset_id in minari.list_local_datasets():
        if not overwrite:
            raise DatasetError(f"to_minari: a local Minari dataset {dataset_id!r} exists; pass overwrite=True "
                               "or another dataset_id")
        minari.delete_dataset(dataset_id)
    obs, nxt = np.asarray(dataset["observations"]), np.asarray(dataset["next_observations"])
    buffers = []
    for i, (a, b) in enumerate(episode_bounds(dataset["terminals"], dataset["timeouts"])):
        buffers.append(EpisodeBuffer(
            id=i, observations=np.concatenate([obs[a:b], nxt[b - 1 : b]]).astype(np.float32),
            actions=np.asarray(dataset["actions"][a:b], np.float32),
            rewards=np.asarray(dataset["rewards"][a:b], np.float64),
            terminations=np.asarray(dataset["terminals"][a:b], bool),
            truncations=np.asarray(dataset["timeouts"][a:b], bool), infos={}))
    low, high = reference_scores()[task]
    provenance = {"odrl_envs": {"task": task, "kind": md.get("kind"), "quality": quality,
                                "content_sha256": md.get("content_sha256") or content_sha256(dict(dataset)),
                                "n_transitions": int(len(obs)),
                                "provenance": {k: v for k, v in md.items()
                                               if isinstance(v, (str, int, float, bool)) and k != "task"}}}
    from minari.storage import get_dataset_path

    try:
        return minari.create_dataset_from_buffers(
            dataset_id, buffers, env=portable_env_spec(task), algorithm_name=str(md.get("origin", "odrl_envs")),
            author=author, code_permalink="https://github.com/OffDynamicsRL/off-dynamics-rl",
            ref_min_score=float(low), ref_max_score=float(high), description=json.dumps(provenance, sort_keys=True),
            data_format="hdf5")
    except BaseException:
        # a failed create leaves a directory that breaks minari.list_local_datasets(): remove it
        path = os.path.join(str(get_dataset_path()), *dataset_id.split("/"))
        shutil.rmtree(path, ignore_errors=True)
        raise


def from_minari(dataset_id: str, task: str | None = None) -> Dataset:
    """A local Minari dataset as this package's validated :class:`Dataset` (D4RL layout)."""
    minari = _minari()
    if dataset_id.startswith(SCHEME):
        dataset_id = dataset_id[len(SCHEME):]
    if dataset_id not in minari.list_local_datasets():
        raise FileNotFoundError(f"no local Minari dataset {dataset_id!r} under $MINARI_DATASETS_PATH "
                                f"({os.environ.get('MINARI_DATASETS_PATH', 'Minari default')}); nothing is downloaded")
    ds = minari.load_dataset(dataset_id)
    spec = ds.spec.env_spec
    recorded = (spec.kwargs or {}).get("task") if spec is not None else None
    try:
        info = json.loads(ds.storage.metadata.get("description") or "{}").get("odrl_envs", {})
    except (json.JSONDecodeError, AttributeError, TypeError):
        info = {}  # a Minari dataset written elsewhere: no provenance of ours
    recorded = info.get("task") or recorded
    if task is not None and recorded not in (None, task):
        raise DatasetError(f"minari://{dataset_id} holds data of {recorded}, not of {task}")
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("observations", "next_observations", "actions", "rewards",
                                                          "terminals", "timeouts")}
    for ep in ds.iterate_episodes():
        o = np.asarray(ep.observations)
        parts["observations"].append(o[:-1])
        parts["next_observations"].append(o[1:])
        parts["actions"].append(np.asarray(ep.actions))
        parts["rewards"].append(np.asarray(ep.rewards))
        parts["terminals"].append(np.asarray(ep.terminations, bool))
        parts["timeouts"].append(np.asarray(ep.truncations, bool))
    arrays = {k: np.concatenate(v) for k, v in parts.items()}
    arrays = validate_arrays(arrays, task=task or recorded, source=f"minari://{dataset_id}")
    meta: dict[str, Any] = {"task": task or recorded, "kind": info.get("kind") or (
        "source" if str(recorded).endswith("-source") else "target"), "origin": "minari",
        "minari_dataset_id": dataset_id, "content_sha256": content_sha256(arrays)}
    if info.get("content_sha256") and info["content_sha256"] != meta["content_sha256"]:
        raise DatasetError(f"minari://{dataset_id}: content does not match the content_sha256 it was exported with")
    return Dataset(arrays, meta)
