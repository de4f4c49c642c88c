"""Offline datasets in the D4RL layout: I/O, readers of the real files, collection, the store.

    from odrl_envs import datasets
    ds = datasets.load("HalfCheetah-gravity-0.5", kind="target")   # Dataset (a mapping of arrays)
    ds["observations"].shape, ds.metadata["normalized_score"]
    for episode in datasets.iter_episodes(ds): ...

A dataset in memory is a :class:`Dataset`: a read-only mapping of the six D4RL arrays
(observations (N, obs_dim) float32, actions (N, act_dim) float32, rewards (N,) float32,
next_observations (N, obs_dim) float32, terminals (N,) bool, timeouts (N,) bool) plus a
``metadata`` dict. Write any such mapping with ``write_dataset(path, data, metadata)``; read it
back, validated, with ``read_dataset(path, task=None)``.

Minari support is imported on first use (the optional `minari` extra).
"""

from odrl_envs.datasets.episodes import episode_bounds, iter_episodes
from odrl_envs.datasets.hdf5io import (
    ARRAY_KEYS,
    KINDS,
    Dataset,
    DatasetError,
    episode_returns,
    read_dataset,
    task_dims,
    validate_arrays,
    write_dataset,
)
from odrl_envs.datasets.readers import odrl_filename, parse_odrl_filename, read_any, read_d4rl, read_odrl
from odrl_envs.datasets.store import data_dir, dataset_path, load

_LAZY = {
    "collect_source": "odrl_envs.datasets.collection",
    "collect_target": "odrl_envs.datasets.collection",
    "rollout": "odrl_envs.datasets.collection",
    "BatchedActor": "odrl_envs.datasets.collection",
    "DEFAULT_FINETUNE_STEPS": "odrl_envs.datasets.collection",
    "to_minari": "odrl_envs.datasets.minari_io",
    "from_minari": "odrl_envs.datasets.minari_io",
    "minari_id": "odrl_envs.datasets.minari_io",
}

__all__ = [
    "ARRAY_KEYS",
    "KINDS",
    "Dataset",
    "DatasetError",
    "data_dir",
    "dataset_path",
    "episode_bounds",
    "episode_returns",
    "iter_episodes",
    "load",
    "odrl_filename",
    "parse_odrl_filename",
    "read_any",
    "read_d4rl",
    "read_dataset",
    "read_odrl",
    "task_dims",
    "validate_arrays",
    "write_dataset",
    *_LAZY,
]


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'odrl_envs.datasets' has no attribute {name!r}")
