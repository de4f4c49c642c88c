"""Atomic file writes: a file is written under a temporary name in its directory, flushed to
disk, then renamed over the target, so a crash never leaves a half file under the real name."""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from typing import Any


def _current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write(path: str | os.PathLike, write: Callable[[str], None]) -> str:
    """Call `write(tmp_path)` to produce the file, then rename it to `path`; returns `path`."""
    path = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    # a unique name per call: concurrent writers of one path (threads or processes) never share it
    fd, tmp = tempfile.mkstemp(prefix=f".{os.path.basename(path)}.", suffix=".tmp", dir=directory)
    os.close(fd)
    os.chmod(tmp, 0o666 & ~_current_umask())  # mkstemp makes 0600; the file gets the mode open() would give it
    try:
        write(tmp)
        with open(tmp, "rb") as f:  # the data reach the disk before the name does
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> str:
    def write(tmp: str) -> None:
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(text)

    return atomic_write(path, write)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> str:
    def write(tmp: str) -> None:
        with open(tmp, "wb") as f:
            f.write(data)

    return atomic_write(path, write)


def atomic_write_json(path: str | os.PathLike, obj: Any, **dumps_kwargs: Any) -> str:
    return atomic_write_text(path, json.dumps(obj, **{"indent": 1, **dumps_kwargs}))


def check_writable_dir(path: str | os.PathLike, what: str, fix: str) -> str:
    """Create ``path`` if needed and prove a file can be written there, before minutes of work
    would be lost on the first write. Raises PermissionError/OSError with one line naming it."""
    path = os.path.abspath(os.fspath(path))
    if os.path.exists(path) and not os.path.isdir(path):
        raise NotADirectoryError(f"{what} {path} is a file, not a directory; {fix}")
    try:
        os.makedirs(path, exist_ok=True)
        probe = os.path.join(path, f".write-check-{os.getpid()}")
        with open(probe, "w") as f:
            f.write("ok")
        os.remove(probe)
    except OSError as exc:
        raise type(exc)(f"{what} {path} cannot be written ({exc.strerror or exc}); {fix}") from None
    return path
