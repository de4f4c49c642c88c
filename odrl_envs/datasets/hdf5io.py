"""D4RL-layout hdf5 files: the in-memory dataset, its validation, and atomic write / checked read.

A dataset in memory is a :class:`Dataset`: a read-only mapping of numpy arrays in the D4RL layout
plus a ``metadata`` dict.

=====================  ==================  =========  ==============================================
key                    shape               dtype      meaning
=====================  ==================  =========  ==============================================
``observations``       (N, obs_dim)        float32    s_t
``actions``            (N, act_dim)        float32    a_t, in the env's action units
``rewards``            (N,)                float32    r_t
``next_observations``  (N, obs_dim)        float32    s_{t+1} of the *same* episode
``terminals``          (N,)                bool       s_{t+1} is terminal (the MDP ended)
``timeouts``           (N,)                bool       the episode was cut after this step
=====================  ==================  =========  ==============================================

Episodes are stored contiguously; every episode's last transition has ``terminals`` or
``timeouts`` set (a collection cut at its transition budget marks its cut transition as a timeout).

Metadata (hdf5 root attributes) holds at least ``task`` (canonical id) and ``kind``
(``source`` / ``target`` / ``synthetic``). :func:`write_dataset` fills in ``n_transitions``,
``n_episodes``, ``package_version``, ``created`` (UTC ISO time), ``format_version`` and, unless the
caller gave them, ``return_mean``, ``return_std`` and ``normalized_score`` over the episodes of the
file. Collectors add the behaviour policy identity (``behaviour_policy``, ``behaviour_sha256``),
``seed`` and their own settings. Values that are not a str / int / float / bool are stored as JSON.

Every written file carries ``content_sha256`` over its arrays; :func:`read_dataset` recomputes it,
so a truncated, bit-flipped or half-written file is reported rather than used.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import os
import stat
from collections.abc import Iterator, Mapping
from functools import cache
from typing import Any

import h5py
import numpy as np

import odrl_envs
from odrl_envs.atomic import atomic_write
from odrl_envs.datasets.episodes import episode_bounds
from odrl_envs.scores import normalized_score
from odrl_envs.tasks import resolve_task_id

FORMAT_VERSION = 1
KINDS = ("source", "target", "synthetic")
ARRAY_KEYS = ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")
FLOAT_KEYS = ("observations", "actions", "rewards", "next_observations")
BOOL_KEYS = ("terminals", "timeouts")
_JSON_ATTRS = "_json_attrs"  # names of the attrs stored as JSON text


class DatasetError(ValueError):
    """A dataset file or array dict that does not satisfy the D4RL-layout contract."""


class Dataset(Mapping):
    """D4RL-layout arrays (see the module docstring) plus their ``metadata`` dict.

    Behaves as a read-only mapping key -> numpy array, so it can be passed wherever a dict of
    arrays is expected (``iter_episodes(ds)``, ``write_dataset(path, ds, ds.metadata)``).
    ``len(ds)`` is the number of keys, as for any mapping; use ``ds.n_transitions`` for N.
    """

    def __init__(self, arrays: Mapping[str, np.ndarray], metadata: Mapping[str, Any] | None = None):
        self._arrays = dict(arrays)
        self.metadata: dict[str, Any] = dict(metadata or {})

    def __getitem__(self, key: str) -> np.ndarray:
        return self._arrays[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._arrays)

    def __len__(self) -> int:
        return len(self._arrays)

    @property
    def n_transitions(self) -> int:
        return int(len(self._arrays["rewards"]))

    @property
    def arrays(self) -> dict[str, np.ndarray]:
        return dict(self._arrays)

    def __repr__(self) -> str:
        shapes = ", ".join(f"{k}{tuple(v.shape)}" for k, v in self._arrays.items())
        return f"Dataset(task={self.metadata.get('task')!r}, kind={self.metadata.get('kind')!r}, {shapes})"


# --------------------------------------------------------------------------------------------
# task dimensions


@cache
def task_dims(task: str) -> tuple[int, int]:
    """(obs_dim, act_dim) of a task's env in this package's default observation layout.

    Target worlds of a robot share the source world's spaces (no shift adds or removes joints),
    so the source world answers when the target id is not registered.
    """
    import gymnasium

    import odrl_envs  # noqa: F401  (registers the worlds)

    try:
        env_id = resolve_task_id(task)
    except KeyError:
        raise DatasetError(f"unknown task {task!r}; pass a canonical id such as 'HalfCheetah-gravity-0.5'") from None
    if env_id not in gymnasium.registry:
        env_id = f"{env_id.split('-')[0]}-source"
    env = gymnasium.make(env_id)
    dims = (int(env.observation_space.shape[0]), int(env.action_space.shape[0]))
    env.close()
    return dims


# --------------------------------------------------------------------------------------------
# validation


def validate_arrays(data: Mapping[str, Any], task: str | None = None, source: str = "<arrays>") -> dict[str, np.ndarray]:
    """Check ``data`` against the D4RL-layout contract; return the arrays in canonical dtypes.

    Floats become float32, 0/1 flags become bool. Raises :class:`DatasetError` naming
    ``source`` (a file name), the key and what was expected.
    """
    missing = [k for k in ARRAY_KEYS if k not in data]
    if missing:
        raise DatasetError(
            f"{source}: missing key(s) {', '.join(missing)}; a D4RL-layout dataset needs {', '.join(ARRAY_KEYS)}"
        )
    out: dict[str, np.ndarray] = {}
    n = None
    for key in ARRAY_KEYS:
        arr = np.asarray(data[key])
        want_ndim = 2 if key in ("observations", "actions", "next_observations") else 1
        if arr.ndim != want_ndim:
            raise DatasetError(f"{source}: key {key!r} has shape {arr.shape}; expected {want_ndim} dimension(s)")
        if n is None:
            n = len(arr)
            if n == 0:
                raise DatasetError(f"{source}: key {key!r} is empty; expected at least one transition")
        elif len(arr) != n:
            raise DatasetError(
                f"{source}: key {key!r} has length {len(arr)}; expected {n} (the length of {ARRAY_KEYS[0]!r})"
            )
        if key in FLOAT_KEYS:
            if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
                raise DatasetError(f"{source}: key {key!r} has dtype {arr.dtype}; expected a float array")
            arr = arr.astype(np.float32, copy=False)
            finite = np.isfinite(arr)
            if not finite.all():
                bad = np.argwhere(~finite)[0]
                raise DatasetError(
                    f"{source}: key {key!r} holds NaN or inf (first at index {tuple(int(i) for i in bad)}); "
                    "expected finite values"
                )
        else:
            if arr.dtype != np.bool_:
                if not (np.issubdtype(arr.dtype, np.number)) or not np.isin(arr, (0, 1)).all():
                    raise DatasetError(f"{source}: key {key!r} must hold only 0/1 (or bool); got dtype {arr.dtype}")
                arr = arr.astype(bool)
        out[key] = arr
    if task is not None:
        obs_dim, act_dim = task_dims(task)
        for key, want in (("observations", obs_dim), ("next_observations", obs_dim), ("actions", act_dim)):
            if out[key].shape[1] != want:
                raise DatasetError(
                    f"{source}: key {key!r} has width {out[key].shape[1]}; task {task!r} expects {want}"
                )
    if out["next_observations"].shape[1] != out["observations"].shape[1]:
        raise DatasetError(
            f"{source}: key 'next_observations' has width {out['next_observations'].shape[1]}; expected "
            f"{out['observations'].shape[1]} (the width of 'observations')"
        )
    return out


# --------------------------------------------------------------------------------------------
# metadata


def _package_version() -> str:
    return odrl_envs.__version__


def episode_returns(arrays: Mapping[str, np.ndarray]) -> np.ndarray:
    """Undiscounted return of every episode (split on terminals and timeouts), float64 (E,)."""
    rewards = np.asarray(arrays["rewards"], np.float64)
    bounds = episode_bounds(arrays["terminals"], arrays["timeouts"])
    return np.asarray([rewards[a:b].sum() for a, b in bounds])


def content_sha256(arrays: Mapping[str, np.ndarray]) -> str:
    """sha256 over the six arrays in canonical order (name, dtype, shape, bytes)."""
    h = hashlib.sha256()
    for key in ARRAY_KEYS:
        arr = np.ascontiguousarray(arrays[key])
        h.update(f"{key}|{arr.dtype.str}|{arr.shape}|".encode())
        h.update(memoryview(arr).cast("B"))
    return h.hexdigest()


def complete_metadata(arrays: Mapping[str, np.ndarray], metadata: Mapping[str, Any]) -> dict[str, Any]:
    """The caller's metadata plus the fields the writer derives from the arrays."""
    meta = dict(metadata)
    for field in ("task", "kind"):
        if field not in meta:
            raise DatasetError(f"metadata lacks {field!r}; every dataset records its task id and kind ({'/'.join(KINDS)})")
    if meta["kind"] not in KINDS:
        raise DatasetError(f"metadata kind {meta['kind']!r} is not one of {', '.join(KINDS)}")
    returns = episode_returns(arrays)
    meta["n_transitions"] = int(len(arrays["rewards"]))
    meta["n_episodes"] = int(len(returns))
    if "return_mean" not in meta:
        meta["return_mean"] = float(returns.mean())
        meta["return_std"] = float(returns.std())
        try:
            meta["normalized_score"] = float(normalized_score(meta["task"], meta["return_mean"]))
        except KeyError:
            meta["normalized_score"] = None
    meta.setdefault("package_version", _package_version())
    meta.setdefault("created", _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"))
    meta["format_version"] = FORMAT_VERSION
    return meta


def _json_default(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"metadata value {value!r} of type {type(value).__name__} cannot be stored; use JSON types")


def _write_attrs(attrs, meta: Mapping[str, Any]) -> None:
    as_json = []
    for key, value in meta.items():
        if isinstance(value, np.generic):
            value = value.item()
        if isinstance(value, (str, bool, int, float)):
            attrs[key] = value
        else:
            attrs[key] = json.dumps(value, default=_json_default)
            as_json.append(key)
    attrs[_JSON_ATTRS] = json.dumps(as_json)


def read_attrs(attrs) -> dict[str, Any]:
    """hdf5 attributes -> plain Python metadata (JSON-encoded attrs decoded)."""
    as_json = set(json.loads(attrs[_JSON_ATTRS])) if _JSON_ATTRS in attrs else set()
    meta: dict[str, Any] = {}
    for key, value in attrs.items():
        if key == _JSON_ATTRS:
            continue
        if isinstance(value, bytes):
            value = value.decode()
        if key in as_json:
            value = json.loads(value)
        elif isinstance(value, np.generic):
            value = value.item()
        meta[key] = value
    return meta


# --------------------------------------------------------------------------------------------
# checked reading: only regular files, only data stored in the file itself, only what fits


def check_regular_file(path: str) -> None:
    """Refuse a missing path, or one that is not a regular file, before anything opens it: opening
    a FIFO waits for a writer for ever, and a device or directory is no dataset."""
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        raise FileNotFoundError(f"no dataset file at {path}") from None
    except OSError as exc:
        raise DatasetError(f"{path}: cannot be read ({exc.strerror or exc}); pass a readable hdf5 file") from None
    if not stat.S_ISREG(mode):
        what = ("a FIFO (named pipe)" if stat.S_ISFIFO(mode) else "a directory" if stat.S_ISDIR(mode)
                else "a device or socket")
        raise DatasetError(f"{path}: {what}, not a regular file; pass the path of an hdf5 dataset file itself")


def available_memory() -> int | None:
    """Bytes this process can still allocate: the system's available memory, or what is left under
    its cgroup's limit where that is less; None where neither can be read."""
    avail = None
    try:
        import psutil  # optional: most exact where it is installed

        avail = int(psutil.virtual_memory().available)
    except ImportError:
        try:
            with open("/proc/meminfo", encoding="ascii") as f:
                for line in f:
                    if line.startswith("MemAvailable:"):
                        avail = int(line.split()[1]) * 1024
                        break
        except (OSError, ValueError):
            pass
    if avail is None:
        try:
            avail = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError, AttributeError):
            pass
    for limit_file, usage_file in (("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
                                   ("/sys/fs/cgroup/memory/memory.limit_in_bytes",
                                    "/sys/fs/cgroup/memory/memory.usage_in_bytes")):
        try:
            with open(limit_file, encoding="ascii") as f:
                limit = f.read().strip()
            with open(usage_file, encoding="ascii") as f:
                usage = int(f.read().strip())
        except (OSError, ValueError):
            continue
        if limit.isdigit() and int(limit) < 2**60:  # "max" or a huge number: no limit
            usage -= _cgroup_reclaimable(os.path.dirname(limit_file))  # page cache the kernel gives back
            left = max(0, int(limit) - usage)
            avail = left if avail is None else min(avail, left)
        break
    return avail


def _cgroup_reclaimable(cgroup_dir: str) -> int:
    """Bytes of a cgroup's usage that are inactive page cache (``inactive_file``), 0 where unreadable."""
    try:
        with open(os.path.join(cgroup_dir, "memory.stat"), encoding="ascii") as f:
            for line in f:
                key, _, value = line.partition(" ")
                if key in ("inactive_file", "total_inactive_file"):
                    return int(value)
    except (OSError, ValueError):
        pass
    return 0


def _gib(n: float) -> str:
    return f"{n / 2**30:.1f} GiB" if n >= 2**30 else f"{n / 2**20:.1f} MiB"


def _link_type(group: h5py.Group, name: str):
    """The kind of link ``name`` is in ``group`` (hard, soft, external), found without following it;
    None when there is none (``name in group`` would follow an external link into its file)."""
    try:
        return group.id.links.get_info(name.encode()).type
    except (KeyError, RuntimeError):
        return None


def read_members(f: h5py.File, path: str, keys) -> dict[str, np.ndarray]:
    """The datasets named ``keys`` at the root of the open file ``f`` (those present; groups are
    left out), each checked before anything is read: stored in this file itself (no soft or external
    link, no external raw storage, no virtual dataset, any of which reads other files), and all of
    them together small enough for the memory available. Refusals are DatasetError naming the member."""
    datasets: dict[str, h5py.Dataset] = {}
    for key in keys:
        kind = _link_type(f, key)
        if kind is None:
            continue
        if kind == h5py.h5l.TYPE_SOFT:
            target = f.get(key, getlink=True).path
            raise DatasetError(f"{path}: member {key!r} is a soft link (to {target}), refused: a dataset file holds its "
                               "arrays itself; re-save the file with the array copied in")
        if kind == h5py.h5l.TYPE_EXTERNAL:
            link = f.get(key, getlink=True)
            raise DatasetError(f"{path}: member {key!r} is an external link (to {link.path} in {link.filename}), "
                               "refused: it would read another file; re-save the file with the array copied in")
        if kind != h5py.h5l.TYPE_HARD:
            raise DatasetError(f"{path}: member {key!r} is a user-defined link, refused; re-save the file with the "
                               "array copied in")
        obj = f[key]
        if not isinstance(obj, h5py.Dataset):
            continue
        if obj.is_virtual:
            sources = sorted({vs.file_name for vs in obj.virtual_sources()})
            raise DatasetError(f"{path}: member {key!r} is a virtual dataset (its data live in {', '.join(sources)}), "
                               "refused: it would read other files; re-save the file with the array copied in")
        plist = obj.id.get_create_plist()
        if plist.get_external_count() > 0:
            name = plist.get_external(0)[0]
            name = name.decode("utf-8", "replace") if isinstance(name, bytes) else name
            raise DatasetError(f"{path}: member {key!r} keeps its data in external raw storage ({name}), refused: it "
                               "would read another file; re-save the file with the array stored in it")
        datasets[key] = obj
    sizes = {k: int(np.prod(d.shape, dtype=np.float64) * d.dtype.itemsize) if d.shape else d.dtype.itemsize
             for k, d in datasets.items()}
    total = sum(sizes.values())
    avail = available_memory()
    if avail is not None and total > avail:
        big = max(sizes, key=sizes.get)
        d = datasets[big]
        raise DatasetError(f"{path}: member {big!r} declares shape {d.shape} of {d.dtype} ({_gib(sizes[big])}); the "
                           f"arrays to read need {_gib(total)}, more than the {_gib(avail)} of memory available. The "
                           "file is damaged, or too large for this machine: use a smaller file or more memory")
    try:
        return {k: d[()] for k, d in datasets.items()}
    except MemoryError:
        raise DatasetError(f"{path}: its arrays ({_gib(total)}) do not fit in the memory available; use a smaller "
                           "file or more memory") from None


# --------------------------------------------------------------------------------------------
# write / read


def write_dataset(path: str, data: Mapping[str, Any], metadata: Mapping[str, Any], compression: str | None = None) -> dict[str, Any]:
    """Validate ``data`` and write it with ``metadata`` to ``path`` atomically.

    The file is written by :func:`odrl_envs.atomic.atomic_write` (a hidden ``.tmp`` name, flushed
    to disk, renamed), so ``path`` either does not exist or holds a complete file. ``metadata`` must hold ``task`` and ``kind``; the
    widths are checked against the task. Returns the metadata as written.
    """
    task = metadata.get("task")
    arrays = validate_arrays(data, task=task, source=str(path))
    meta = complete_metadata(arrays, metadata)
    meta["content_sha256"] = content_sha256(arrays)
    def write(tmp: str) -> None:
        with h5py.File(tmp, "w") as f:
            for key in ARRAY_KEYS:
                f.create_dataset(key, data=arrays[key], compression=compression)
            _write_attrs(f.attrs, meta)

    atomic_write(path, write)
    return meta


def read_dataset(path: str, task: str | None = None, verify: bool = True) -> Dataset:
    """Read and validate a file written by :func:`write_dataset`.

    ``task`` (default: the file's own ``task`` attribute) fixes the expected observation and
    action widths. ``verify`` recomputes ``content_sha256``. Raises ``FileNotFoundError`` for a
    missing file and :class:`DatasetError` for an unreadable, truncated, corrupt or invalid one.
    """
    check_regular_file(path)
    try:
        with h5py.File(path, "r") as f:
            meta = read_attrs(f.attrs)
            raw = read_members(f, path, ARRAY_KEYS)
    except DatasetError:
        raise
    except (OSError, KeyError, ValueError, json.JSONDecodeError) as exc:
        raise DatasetError(
            f"{path}: cannot be read as hdf5 ({exc}); the file is truncated or corrupt. Delete it "
            "(or fetch it again) and rebuild; it was not used"
        ) from None
    if task is not None and meta.get("task") not in (None, task):
        raise DatasetError(f"{path}: the file holds data of {meta.get('task')} ({meta.get('kind', '?')}), not of {task}; "
                           "pass a file made for this task")
    arrays = validate_arrays(raw, task=task or meta.get("task"), source=str(path))
    if verify and "content_sha256" not in meta:
        raise DatasetError(f"{path}: no content_sha256 attribute, so nothing shows the arrays are the ones written; "
                           "refused. Rebuild the file, or re-save trusted arrays with write_dataset")
    if verify:
        stored = {k: np.asarray(raw[k]) for k in ARRAY_KEYS}
        if content_sha256(stored) != meta["content_sha256"]:
            raise DatasetError(
                f"{path}: content does not match its recorded content_sha256; the file is corrupt. "
                "Delete it and rebuild; it was not used"
            )
    return Dataset(arrays, meta)
