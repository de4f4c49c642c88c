"""Crafted hdf5 inputs, as a careless or hostile user would pass them (--source-data / --target-data,
the data store): each is refused before anything is read, in one line naming the file and the member.

FIFOs, devices and directories are no dataset files; soft and external links, external raw storage
and virtual datasets would read other files of the machine; a declared shape larger than the memory
would end in a raw MemoryError.
"""

from __future__ import annotations

import os
import pickle
import select
import signal

import h5py
import numpy as np
import pytest

from odrl_envs import datasets
from odrl_envs.datasets import DatasetError, hdf5io, read_any, read_dataset, write_dataset
from odrl_envs.datasets.readers import read_d4rl_layout

TASK = "HalfCheetah-gravity-0.5"  # 17 observation columns, 6 action columns
N = 30


def d4rl_arrays(n=N, seed=0):
    rng = np.random.default_rng(seed)
    timeouts = np.zeros(n, bool)
    timeouts[-1] = True
    return {
        "observations": rng.normal(size=(n, 17)).astype(np.float32),
        "actions": rng.uniform(-1, 1, (n, 6)).astype(np.float32),
        "rewards": rng.normal(size=n).astype(np.float32),
        "next_observations": rng.normal(size=(n, 17)).astype(np.float32),
        "terminals": np.zeros(n, bool),
        "timeouts": timeouts,
    }


def write_crafted(path, observations):
    """A D4RL-layout file whose 'observations' member is made by ``observations(f)``."""
    arrays = d4rl_arrays()
    with h5py.File(path, "w") as f:
        for key, arr in arrays.items():
            if key != "observations":
                f[key] = arr
        observations(f)
    return str(path)


# every way a user's file is read: the three readers, and the data store behind --target-data
READERS = {
    "read_any": lambda p: read_any(p, task=TASK),
    "read_d4rl_layout": lambda p: read_d4rl_layout(p, task=TASK, kind="target", origin="external"),
    "read_dataset": lambda p: read_dataset(p),
    "datasets.load": lambda p: datasets.load(TASK, kind="target", path=p),
}


def _within(seconds, fn):
    """Raise what ``fn()`` raises, run in a forked child so that a call blocked for good (h5py holds
    the interpreter lock while it waits on a FIFO) is killed after ``seconds`` and reported as hanging."""
    read_end, write_end = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: report the outcome as (type name, message), then leave at once
        os.close(read_end)
        try:
            fn()
            outcome = ("returned", "")
        except BaseException as exc:  # noqa: BLE001  (reported to the parent)
            outcome = (type(exc).__name__, str(exc))
        os.write(write_end, pickle.dumps(outcome))
        os._exit(0)
    os.close(write_end)
    try:
        ready, _, _ = select.select([read_end], [], [], seconds)
        if not ready:
            os.kill(pid, signal.SIGKILL)
            pytest.fail(f"the read did not return within {seconds} s (blocked on its input)")
        chunks = []
        while chunk := os.read(read_end, 1 << 16):
            chunks.append(chunk)
    finally:
        os.close(read_end)
        os.waitpid(pid, 0)
    kind, message = pickle.loads(b"".join(chunks))
    if kind == "DatasetError":
        raise DatasetError(message)
    if kind != "returned":
        pytest.fail(f"the read raised {kind}: {message}")


@pytest.mark.parametrize("reader", list(READERS))
def test_a_fifo_is_refused_at_once_never_opened(tmp_path, reader):
    fifo = str(tmp_path / "hopper_kinematic_legjnt_medium_medium.hdf5")
    os.mkfifo(fifo)
    with pytest.raises(DatasetError, match=r"FIFO .*not a regular file") as info:
        _within(15, lambda: READERS[reader](fifo))
    assert fifo in str(info.value) and "\n" not in str(info.value)


@pytest.mark.parametrize("reader", ["read_any", "read_dataset"])
def test_a_directory_is_refused_as_not_a_regular_file(tmp_path, reader):
    folder = tmp_path / "halfcheetah-medium-v2.hdf5"
    folder.mkdir()
    with pytest.raises(DatasetError, match="a directory, not a regular file"):
        READERS[reader](str(folder))


def test_a_symlink_to_a_fifo_is_refused_but_one_to_a_real_file_reads(tmp_path):
    fifo = str(tmp_path / "pipe")
    os.mkfifo(fifo)
    link = tmp_path / "target.hdf5"
    link.symlink_to(fifo)
    with pytest.raises(DatasetError, match="FIFO"):
        _within(15, lambda: read_any(str(link), task=TASK))
    real = tmp_path / "real.hdf5"
    write_dataset(str(real), d4rl_arrays(), {"task": TASK, "kind": "target"})
    linked = tmp_path / "linked.hdf5"
    linked.symlink_to(real)  # where a user keeps the bytes is their choice: a link to a file is read
    assert read_any(str(linked), task=TASK).n_transitions == N


@pytest.mark.parametrize("reader", list(READERS))
def test_an_external_link_member_is_refused(tmp_path, reader):
    other = tmp_path / "elsewhere.h5"
    with h5py.File(other, "w") as f:
        f["observations"] = d4rl_arrays()["observations"]
    path = write_crafted(tmp_path / "ext.hdf5", lambda f: f.__setitem__(
        "observations", h5py.ExternalLink(str(other), "observations")))
    with pytest.raises(DatasetError, match=r"member 'observations' is an external link") as info:
        _within(15, lambda: READERS[reader](path))
    assert path in str(info.value) and str(other) in str(info.value)


def test_an_external_link_into_a_fifo_never_blocks(tmp_path):
    fifo = str(tmp_path / "pipe.h5")
    os.mkfifo(fifo)
    path = write_crafted(tmp_path / "ext.hdf5", lambda f: f.__setitem__(
        "observations", h5py.ExternalLink(fifo, "observations")))
    with pytest.raises(DatasetError, match="external link"):
        _within(15, lambda: read_any(path, task=TASK))


def test_an_external_link_with_a_matching_content_hash_is_refused_all_the_same(tmp_path):
    # the content hash is over the arrays as read: it cannot tell that they came from another file
    arrays = d4rl_arrays()
    path = str(tmp_path / "ours.hdf5")
    write_dataset(path, arrays, {"task": TASK, "kind": "target"})
    other = tmp_path / "elsewhere.h5"
    with h5py.File(other, "w") as f:
        f["observations"] = arrays["observations"]
    with h5py.File(path, "r+") as f:
        del f["observations"]
        f["observations"] = h5py.ExternalLink(str(other), "observations")
    with pytest.raises(DatasetError, match="member 'observations' is an external link"):
        read_dataset(path)


@pytest.mark.parametrize("reader", list(READERS))
def test_a_soft_link_member_is_refused(tmp_path, reader):
    def soft(f):
        f.create_dataset("infos/obs", data=d4rl_arrays()["observations"])
        f["observations"] = h5py.SoftLink("/infos/obs")

    path = write_crafted(tmp_path / "soft.hdf5", soft)
    with pytest.raises(DatasetError, match=r"member 'observations' is a soft link \(to /infos/obs\)"):
        READERS[reader](path)


@pytest.mark.parametrize("reader", list(READERS))
def test_external_raw_storage_is_refused_before_the_other_file_is_read(tmp_path, reader):
    secret = tmp_path / "secret.bin"
    secret.write_bytes(np.arange(N * 17, dtype=np.float32).tobytes())  # any file of the machine
    path = write_crafted(tmp_path / "raw.hdf5", lambda f: f.create_dataset(
        "observations", shape=(N, 17), dtype="f4", external=[(str(secret), 0, N * 17 * 4)]))
    with pytest.raises(DatasetError, match=r"member 'observations' keeps its data in external raw storage") as info:
        READERS[reader](path)
    assert path in str(info.value) and "secret.bin" in str(info.value)


@pytest.mark.parametrize("reader", list(READERS))
def test_a_virtual_dataset_is_refused(tmp_path, reader):
    other = tmp_path / "source.h5"
    with h5py.File(other, "w") as f:
        f["data"] = d4rl_arrays()["observations"]

    def virtual(f):
        layout = h5py.VirtualLayout(shape=(N, 17), dtype="f4")
        layout[:] = h5py.VirtualSource(str(other), "data", shape=(N, 17))
        f.create_virtual_dataset("observations", layout)

    path = write_crafted(tmp_path / "virtual.hdf5", virtual)
    with pytest.raises(DatasetError, match=r"member 'observations' is a virtual dataset") as info:
        READERS[reader](path)
    assert "source.h5" in str(info.value)


@pytest.mark.parametrize("member", ["observations", "rewards"])
@pytest.mark.parametrize("reader", list(READERS))
def test_a_huge_declared_shape_is_refused_before_anything_is_allocated(tmp_path, reader, member):
    shape = (10**10, 17) if member == "observations" else (10**11,)
    arrays = d4rl_arrays()
    path = str(tmp_path / "huge.hdf5")
    with h5py.File(path, "w") as f:  # chunked and compressed: a few KiB on disk, 680 GB declared
        for key, arr in arrays.items():
            if key == member:
                f.create_dataset(key, shape=shape, dtype="f4", chunks=(1024,) + shape[1:], compression="gzip")
            else:
                f[key] = arr
    with pytest.raises(DatasetError, match=rf"member '{member}' declares shape \({shape[0]}, ?"
                                           rf"{shape[1] if len(shape) > 1 else ''}\) of float32") as info:
        READERS[reader](path)
    assert path in str(info.value) and "memory available" in str(info.value)


def test_declared_sizes_are_summed_against_the_memory_available(tmp_path, monkeypatch):
    real = hdf5io.available_memory()
    assert real is None or real > 0
    path = write_crafted(tmp_path / "d.hdf5", lambda f: f.__setitem__("observations", d4rl_arrays()["observations"]))
    need = sum(a.nbytes for a in d4rl_arrays().values())
    monkeypatch.setattr(hdf5io, "available_memory", lambda: need - 1)
    with pytest.raises(DatasetError, match="more than the .* of memory available"):
        read_any(path, task=TASK)
    monkeypatch.setattr(hdf5io, "available_memory", lambda: need)
    assert read_any(path, task=TASK).n_transitions == N
