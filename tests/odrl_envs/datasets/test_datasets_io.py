"""D4RL-layout hdf5 I/O: round trip, metadata, validation errors, atomic and checked files."""

import os
import subprocess
import sys
import textwrap

import h5py
import numpy as np
import pytest

from odrl_envs.datasets import Dataset, DatasetError, iter_episodes, read_dataset, validate_arrays, write_dataset
from odrl_envs.datasets.hdf5io import content_sha256
from odrl_envs.scores import normalized_score

TASK = "HalfCheetah-source"  # 17 obs, 6 actions


def make_arrays(n=40, obs_dim=17, act_dim=6, seed=0, episode_len=15):
    rng = np.random.default_rng(seed)
    terminals = np.zeros(n, bool)
    timeouts = np.zeros(n, bool)
    timeouts[episode_len - 1 :: episode_len] = True
    timeouts[-1] = True
    return {
        "observations": rng.normal(size=(n, obs_dim)).astype(np.float32),
        "actions": rng.uniform(-1, 1, (n, act_dim)).astype(np.float32),
        "rewards": rng.normal(size=n).astype(np.float32),
        "next_observations": rng.normal(size=(n, obs_dim)).astype(np.float32),
        "terminals": terminals,
        "timeouts": timeouts,
    }


def test_round_trip_keeps_arrays_and_metadata(tmp_path):
    data = make_arrays()
    path = tmp_path / "d.hdf5"
    meta_in = {"task": TASK, "kind": "synthetic", "seed": np.int64(7), "extra": {"a": [1, 2], "b": None}, "note": "x"}
    written = write_dataset(str(path), data, meta_in)
    ds = read_dataset(str(path))
    assert isinstance(ds, Dataset) and ds.n_transitions == 40
    for key, arr in data.items():
        np.testing.assert_array_equal(ds[key], arr)
        assert ds[key].dtype == arr.dtype
    meta = ds.metadata
    assert meta["seed"] == 7 and meta["extra"] == {"a": [1, 2], "b": None} and meta["note"] == "x"
    assert meta["kind"] == "synthetic" and meta["task"] == TASK
    # Derived fields: 40 transitions in episodes of 15, 15, 10.
    returns = [data["rewards"][a:b].astype(np.float64).sum() for a, b in ((0, 15), (15, 30), (30, 40))]
    assert meta["n_transitions"] == 40 and meta["n_episodes"] == 3
    assert meta["return_mean"] == pytest.approx(np.mean(returns), rel=1e-6)
    assert meta["return_std"] == pytest.approx(np.std(returns), rel=1e-6)
    assert meta["normalized_score"] == pytest.approx(normalized_score(TASK, np.mean(returns)))
    for field in ("package_version", "created", "content_sha256", "format_version"):
        assert field in meta
    assert written["content_sha256"] == content_sha256(ds)
    # The dataset writes back unchanged through its own mapping interface.
    write_dataset(str(tmp_path / "e.hdf5"), ds, ds.metadata)
    assert read_dataset(str(tmp_path / "e.hdf5")).metadata["content_sha256"] == meta["content_sha256"]
    assert [len(e["rewards"]) for e in iter_episodes(ds)] == [15, 15, 10]


def test_writer_keeps_caller_return_statistics(tmp_path):
    meta = write_dataset(str(tmp_path / "d.hdf5"), make_arrays(), {"task": TASK, "kind": "source", "return_mean": 5.0, "return_std": 1.0})
    assert meta["return_mean"] == 5.0 and meta["return_std"] == 1.0


def test_flags_as_floats_and_float64_arrays_are_canonicalised():
    data = make_arrays()
    data["terminals"] = data["terminals"].astype(np.float32)
    data["observations"] = data["observations"].astype(np.float64)
    out = validate_arrays(data, task=TASK)
    assert out["terminals"].dtype == np.bool_ and out["observations"].dtype == np.float32


@pytest.mark.parametrize(
    "mutate, words",
    [
        (lambda d: d.pop("timeouts"), ["missing key", "timeouts"]),
        (lambda d: d.update(rewards=d["rewards"][:-1]), ["'rewards'", "length 39", "expected 40"]),
        (lambda d: d["actions"].__setitem__((3, 2), np.nan), ["'actions'", "NaN or inf", "(3, 2)"]),
        (lambda d: d["observations"].__setitem__((5, 0), np.inf), ["'observations'", "NaN or inf", "(5, 0)"]),
        (lambda d: d.update(observations=np.zeros((40, 11), np.float32)), ["'observations'", "width 11", "expects 17"]),
        (lambda d: d.update(actions=np.zeros((40, 3), np.float32)), ["'actions'", "width 3", "expects 6"]),
        (lambda d: d.update(terminals=np.full(40, 2)), ["'terminals'", "0/1"]),
        (lambda d: d.update(rewards=np.zeros((40, 2), np.float32)), ["'rewards'", "shape (40, 2)"]),
    ],
)
def test_each_validation_error_names_file_key_and_expectation(tmp_path, mutate, words):
    data = make_arrays()
    mutate(data)
    path = tmp_path / "bad.hdf5"
    with pytest.raises(DatasetError) as info:
        write_dataset(str(path), data, {"task": TASK, "kind": "source"})
    for word in words + [str(path)]:
        assert word in str(info.value)
    assert not path.exists()
    # The same checks run on load, for files written by other tools.
    with h5py.File(path, "w") as f:
        for key, arr in data.items():
            f[key] = arr
        f.attrs["task"] = TASK
    with pytest.raises(DatasetError) as info:
        read_dataset(str(path))
    for word in words + [str(path)]:
        assert word in str(info.value)


def test_read_with_explicit_task_checks_the_files_task(tmp_path):
    path = str(tmp_path / "d.hdf5")
    write_dataset(path, make_arrays(), {"task": TASK, "kind": "source"})
    with pytest.raises(DatasetError, match="holds data of HalfCheetah-source .source., not of Hopper-gravity-0.5"):
        read_dataset(path, task="Hopper-gravity-0.5")
    # same robot and sizes, another world: refused all the same
    with pytest.raises(DatasetError, match="not of HalfCheetah-gravity-0.5"):
        read_dataset(path, task="HalfCheetah-gravity-0.5")
    assert read_dataset(path, task=TASK).metadata["task"] == TASK


def test_a_file_without_its_content_hash_is_refused(tmp_path):
    import h5py

    path = str(tmp_path / "d.hdf5")
    write_dataset(path, make_arrays(), {"task": TASK, "kind": "source"})
    with h5py.File(path, "a") as f:  # rewards edited and the hash removed
        f["rewards"][0] = 1e3
        del f.attrs["content_sha256"]
    with pytest.raises(DatasetError, match="no content_sha256"):
        read_dataset(path)


def test_metadata_needs_task_and_a_known_kind(tmp_path):
    with pytest.raises(DatasetError, match="kind"):
        write_dataset(str(tmp_path / "d.hdf5"), make_arrays(), {"task": TASK, "kind": "mystery"})
    with pytest.raises(DatasetError, match="task"):
        write_dataset(str(tmp_path / "d.hdf5"), make_arrays(), {"kind": "source"})


def test_truncated_and_bit_flipped_files_are_reported(tmp_path):
    path = tmp_path / "d.hdf5"
    write_dataset(str(path), make_arrays(n=400), {"task": TASK, "kind": "source"})
    blob = path.read_bytes()
    truncated = tmp_path / "truncated.hdf5"
    truncated.write_bytes(blob[: len(blob) // 2])
    with pytest.raises(DatasetError, match="truncated or corrupt"):
        read_dataset(str(truncated))
    # Flip one byte inside the observations' raw data: hdf5 still opens, the checksum catches it.
    with h5py.File(path, "r") as f:
        offset = f["observations"].id.get_offset()
    flipped = bytearray(blob)
    flipped[offset + 100] ^= 0xFF
    corrupt = tmp_path / "corrupt.hdf5"
    corrupt.write_bytes(bytes(flipped))
    with pytest.raises(DatasetError, match="content_sha256"):
        read_dataset(str(corrupt))
    assert read_dataset(str(path)).n_transitions == 400


def test_exception_during_write_leaves_no_file_and_keeps_the_old_one(tmp_path, monkeypatch):
    path = tmp_path / "d.hdf5"
    old = make_arrays(seed=1)
    write_dataset(str(path), old, {"task": TASK, "kind": "source"})
    calls = {"n": 0}
    original = h5py.Group.create_dataset

    def failing(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return original(self, *args, **kwargs)

    monkeypatch.setattr(h5py.Group, "create_dataset", failing)
    with pytest.raises(KeyboardInterrupt):
        write_dataset(str(path), make_arrays(seed=2), {"task": TASK, "kind": "source"})
    monkeypatch.undo()
    assert sorted(os.listdir(tmp_path)) == ["d.hdf5"]  # temp file removed
    np.testing.assert_array_equal(read_dataset(str(path))["observations"], old["observations"])


@pytest.mark.parametrize("crash_in", ["create_dataset", "replace"])
def test_killed_writer_leaves_no_file_that_loads(tmp_path, crash_in):
    """A process that dies mid-write (no cleanup runs) leaves at most a temp file, which does not load."""
    path = tmp_path / "d.hdf5"
    script = textwrap.dedent(
        f"""
        import os, h5py, numpy as np
        from odrl_envs.datasets import write_dataset
        from odrl_envs.atomic import os as hos
        calls = [0]
        original = h5py.Group.create_dataset
        def crash_create(self, *a, **k):
            calls[0] += 1
            if calls[0] == 4:
                self.file.flush()
                os._exit(17)
            return original(self, *a, **k)
        if {crash_in!r} == "create_dataset":
            h5py.Group.create_dataset = crash_create
        else:
            hos.replace = lambda *a: os._exit(17)
        n = 50
        data = dict(observations=np.zeros((n, 17), np.float32), actions=np.zeros((n, 6), np.float32),
                    rewards=np.zeros(n, np.float32), next_observations=np.zeros((n, 17), np.float32),
                    terminals=np.zeros(n, bool), timeouts=np.ones(n, bool))
        write_dataset({str(path)!r}, data, {{"task": "HalfCheetah-source", "kind": "source"}})
        """
    )
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 17, proc.stderr
    assert not path.exists()
    leftovers = list(tmp_path.iterdir())
    assert len(leftovers) == 1
    # The temp name is hidden and does not end in .hdf5, so nothing looking for datasets takes it.
    assert leftovers[0].name.startswith(".d.hdf5.") and leftovers[0].name.endswith(".tmp")
    if crash_in == "create_dataset":
        with pytest.raises(DatasetError):
            read_dataset(str(leftovers[0]))
