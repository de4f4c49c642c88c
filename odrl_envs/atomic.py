"""Atomic file writes: a file is written under a temporary name in its directory, flushed to
disk, then renamed over the target, so a crash never leaves a half file under the real name.

Every file gets the mode ``open()`` would give it under the process umask, whatever the writer
did to the temporary file. A destination that is a symbolic link is refused, and inside a
directory held by :func:`confined` (a run under its lock) so is a symlinked directory on the way,
so a write never lands outside where it was meant to. A write that fails for want of space raises
:class:`DiskFullError` naming the file; the previous file, if any, is left as it was.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import stat
import tempfile
import threading
from collections.abc import Callable, Iterator
from typing import Any

# a write that failed with less than this free on its filesystem failed for want of space
_NEARLY_FULL_BYTES = 1 << 20


class UnsafePathError(OSError):
    """A path to write is a symbolic link (or passes through one) where that would lead elsewhere."""


class DiskFullError(OSError):
    """A write failed because its filesystem (or the user's quota) has no space left."""

    def __str__(self) -> str:  # the message alone, without OSError's "[Errno 28] ...: 'path'" around it
        return str(self.strerror)


def _current_umask() -> int:
    try:  # Linux reports it without changing it: the umask(0) dance below is racy across threads
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0)
    os.umask(mask)
    return mask


def file_mode() -> int:
    """The mode ``open()`` gives a new file under the current umask."""
    return 0o666 & ~_current_umask()


_CONFINED: list[str] = []
_CONFINED_LOCK = threading.Lock()


@contextlib.contextmanager
def confined(root: str | os.PathLike) -> Iterator[str]:
    """While held, atomic writes below ``root`` refuse to pass through a symbolic link."""
    root = os.path.abspath(os.fspath(root))
    with _CONFINED_LOCK:
        _CONFINED.append(root)
    try:
        yield root
    finally:
        with _CONFINED_LOCK:
            _CONFINED.remove(root)


def _inside(path: str, root: str) -> bool:
    return path != root and os.path.commonpath([path, root]) == root


def check_no_symlinks(path: str | os.PathLike, root: str | os.PathLike) -> str:
    """Refuse ``path`` when it, or a directory between ``root`` and it, is a symbolic link
    (``root`` itself may be one: where a run directory lives is the user's choice)."""
    path = os.path.abspath(os.fspath(path))
    root = os.path.abspath(os.fspath(root))
    if not _inside(path, root):
        return path
    current = root
    for part in os.path.relpath(path, root).split(os.sep):
        current = os.path.join(current, part)
        if os.path.islink(current):
            raise UnsafePathError(f"{current} is a symbolic link (to {os.readlink(current)}) inside {root}; files written "
                                  f"through it would land outside {root}: replace the link with a real directory or file")
    return path


def _check_destination(path: str) -> None:
    with _CONFINED_LOCK:
        roots = [r for r in _CONFINED if _inside(path, r)]
    if roots and os.path.islink(path):  # inside a held run: its files are its own, never links out of it
        raise UnsafePathError(f"{path} is a symbolic link (to {os.readlink(path)}); writing it would replace the link, "
                              "not the file it points to: remove the link, or write to the real path")
    for root in roots:
        check_no_symlinks(path, root)


def _free_bytes(directory: str) -> int | None:
    try:
        st = os.statvfs(directory)
    except OSError:
        return None
    # root may use the blocks reserved for it: its writes fail only when none is left at all
    return (st.f_bfree if os.geteuid() == 0 else st.f_bavail) * st.f_frsize


def _disk_full(path: str, exc: BaseException) -> DiskFullError | None:
    """``exc`` as a DiskFullError naming ``path`` when it is one, or when a writer's own error
    (torch.save, safetensors) came while the filesystem had no space left."""
    if isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT):
        pass
    elif isinstance(exc, OSError) or not isinstance(exc, Exception):
        return None
    else:
        free = _free_bytes(os.path.dirname(path))
        if free is None or free >= _NEARLY_FULL_BYTES:
            return None
    return DiskFullError(errno.ENOSPC, f"no space left on device: {path} (nothing was replaced; free some space "
                                       "and rerun)", path)


def atomic_write(path: str | os.PathLike, write: Callable[[str], None]) -> str:
    """Call `write(tmp_path)` to produce the file, then rename it to `path`; returns `path`."""
    path = os.fspath(path)
    target = os.path.abspath(path)
    directory = os.path.dirname(target)
    _check_destination(target)
    os.makedirs(directory, exist_ok=True)
    mode = file_mode()
    # a unique name per call: concurrent writers of one path (threads or processes) never share it
    fd, tmp = tempfile.mkstemp(prefix=f".{os.path.basename(path)}.", suffix=".tmp", dir=directory)
    os.close(fd)
    try:
        try:
            write(tmp)
            fd = os.open(tmp, os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC)
            try:
                # writers may re-create the file (safetensors does, as 0600): the mode is set after them
                os.fchmod(fd, mode)
                os.fsync(fd)  # the data reach the disk before the name does
            finally:
                os.close(fd)
        except Exception as exc:
            full = _disk_full(target, exc)
            if full is not None:
                raise full from None
            raise
        os.replace(tmp, path)
    finally:
        if os.path.lexists(tmp):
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


def open_lock_file(path: str | os.PathLike, *, create: bool = True, writable: bool = True) -> int:
    """A file descriptor on the lock file ``path``, never through a symbolic link and never on a
    FIFO, device or directory (truncating one of those would damage whatever it is)."""
    path = os.fspath(path)
    flags = (os.O_RDWR if writable else os.O_RDONLY) | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC
    if create:
        flags |= os.O_CREAT
    try:
        fd = os.open(path, flags, 0o666)
    except OSError as exc:
        if exc.errno == errno.ELOOP or os.path.islink(path):
            raise UnsafePathError(f"lock file {path} is a symbolic link (to {os.readlink(path)}); a lock must be a "
                                  "regular file: remove the link and rerun") from None
        if exc.errno in (errno.EISDIR, errno.ENXIO):
            raise UnsafePathError(f"lock file {path} is not a regular file; remove it and rerun") from None
        raise
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise UnsafePathError(f"lock file {path} is not a regular file (a FIFO, device or socket); remove it "
                                  "and rerun")
        if st.st_nlink > 1:  # a hard link to another file: truncating the lock would empty that file
            raise UnsafePathError(f"lock file {path} has {st.st_nlink} hard links, so it is also another file; "
                                  "remove it and rerun")
        os.set_blocking(fd, True)
    except BaseException:
        os.close(fd)
        raise
    return fd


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


def check_can_write_dir(path: str | os.PathLike, what: str, fix: str) -> str:
    """Prove ``path`` (or, where it does not exist yet, the nearest directory above it that does)
    takes new files, without creating anything: a directory refused later is not left behind."""
    path = os.path.abspath(os.fspath(path))
    existing = path
    while not os.path.lexists(existing):
        existing = os.path.dirname(existing)
    if not os.path.isdir(existing):
        raise NotADirectoryError(f"{what} {path}: {existing} is a file, not a directory; {fix}")
    try:
        fd, probe = tempfile.mkstemp(prefix=".write-check-", dir=existing)
        os.close(fd)
        os.remove(probe)
    except OSError as exc:
        raise type(exc)(f"{what} {path} cannot be written ({exc.strerror or exc}); {fix}") from None
    return path
