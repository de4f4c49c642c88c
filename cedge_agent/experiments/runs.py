"""Run directories: the record of what a run is, which stages finished, and what each was made from.

A run directory holds `run.json`:

    {"spec": {...the command-line choices...}, "label": "cedge-planner", "config": {...resolved...},
     "config_sha256": "...", "stages": {"prior": {"status": "done", "wall_time_s": 12.3,
     "reused": false, "outputs": {...}}, ...}}

A stage that is recorded as done is skipped on rerun; one that was interrupted runs again and
resumes from its own checkpoints. A run directory made by another spec or config is refused,
so nothing of an earlier run is overwritten by accident.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import time
from collections.abc import Callable
from typing import Any

from cedge_agent.checkpoints import FileRecord, load_json
from odrl_envs.atomic import (
    UnsafePathError,
    atomic_write_json,  # keys keep insertion order: stages in the order they ran
    check_writable_dir,
    confined,
    open_lock_file,
)

RUN_FILE = "run.json"
LOCK_FILE = ".lock"
# output entries that are paths: stored relative to the run directory when inside it, so a moved or
# copied run reads its own artifacts (shared caches outside it stay absolute)
PATH_KEYS = ("agent", "dir", "results", "csv", "path")


class RunBusyError(OSError):
    """Another process is working in this run directory."""


def relative_outputs(run_dir: str, outputs: dict) -> dict:
    out = dict(outputs)
    for k in PATH_KEYS:
        v = out.get(k)
        if isinstance(v, str) and os.path.isabs(v):
            rel = os.path.relpath(v, run_dir)
            if not rel.startswith(os.pardir):
                out[k] = rel
    return out


class RunPathError(ValueError):
    """A run record names a path outside its run directory."""


def absolute_outputs(run_dir: str, outputs: dict, outside_ok: bool = False) -> dict:
    """``outputs`` with their paths absolute, each required to stay inside ``run_dir`` (after ``..``
    and symbolic links are resolved), unless ``outside_ok``: a record names only its own artifacts.
    The one exception is a shared-cache artifact (an entry with a ``cache_path``: the prior, the
    energies), whose ``dir`` lives in --prior-cache and is read as tensors and JSON only."""
    run_dir = os.path.abspath(run_dir)
    # a FileRecord keeps naming run.json and the stage for a missing output, so does the copy
    out = FileRecord(outputs, file=outputs.file, at=outputs.at, fix=outputs.fix) if isinstance(outputs, FileRecord) \
        else dict(outputs)
    real_run = os.path.realpath(run_dir)
    for k in PATH_KEYS:
        v = out.get(k)
        if v is None:
            continue
        if not isinstance(v, str) or not v:
            raise RunPathError(f"{os.path.join(run_dir, RUN_FILE)}: output {k!r} is {v!r}, not a path; the record "
                               "is damaged, train the run again into a fresh --run-dir")
        path = os.path.normpath(os.path.join(run_dir, v))
        out[k] = path
        if outside_ok or (k == "dir" and "cache_path" in out):
            continue
        real = os.path.realpath(path)
        if os.path.commonpath([real, real_run]) != real_run:
            raise RunPathError(f"{os.path.join(run_dir, RUN_FILE)}: output {k!r} = {v!r} leads outside the run "
                               f"directory (to {real}); a run's record names only files inside it, so this record "
                               "is damaged or crafted: train the run again into a fresh --run-dir")
    return out


def read_record(run_dir: str) -> dict:
    """A run directory's run.json, with one-line errors for what is not a run directory."""
    path = os.path.join(run_dir, RUN_FILE)
    if os.path.isfile(run_dir):
        raise ValueError(f"{run_dir} is a file, not a run directory")
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{run_dir} is not a run directory (no {RUN_FILE}); train one with train.py")

    record = load_json(path)  # an object; a key missing from it later names this file
    if not (isinstance(record.get("spec"), dict) and isinstance(record.get("stages"), dict)):
        raise ValueError(f"{path}: not a run record (needs 'spec' and 'stages'); the file is damaged")
    fix = "the file is damaged, train the run again into a fresh --run-dir"
    for key in ("task", "method"):
        if not isinstance(record["spec"].get(key), str):
            raise ValueError(f"{path}: spec.{key} is {record['spec'].get(key)!r}, not a name; {fix}")
    for name, stage in record["stages"].items():
        if not isinstance(stage, dict):
            raise ValueError(f"{path}: stage {name!r} is a JSON {type(stage).__name__}, not an object; {fix}")
        if "status" in stage and not isinstance(stage["status"], str):
            raise ValueError(f"{path}: stage {name!r} has status {stage['status']!r}, not a word; {fix}")
        if not isinstance(stage.get("outputs", {}), dict) or (stage.get("status") == "done" and "outputs" not in stage):
            raise ValueError(f"{path}: stage {name!r} has no outputs object; {fix}")
    return record


def _take_lock(fd: int, run_dir: str, shared: bool, fix: str) -> None:
    """Take the lock on ``fd`` at once or raise RunBusyError naming who holds it: the writer's own
    note, or, where only readers hold it, that evaluations are reading the run."""
    import fcntl

    want = fcntl.LOCK_SH if shared else fcntl.LOCK_EX
    for _ in range(40):  # ~1 s: a writer between taking the lock and writing its note, or just releasing it
        try:
            fcntl.flock(fd, want | fcntl.LOCK_NB)
            return
        except BlockingIOError:
            pass
        if not shared:
            try:
                fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
            except BlockingIOError:
                pass  # a writer holds it
            else:  # no writer: readers hold it, or it was just released
                fcntl.flock(fd, fcntl.LOCK_UN)
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    return
                except BlockingIOError:
                    pass
                try:  # readers still, unless a writer came in between: then its note is read below
                    fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
                except BlockingIOError:
                    pass
                else:
                    fcntl.flock(fd, fcntl.LOCK_UN)
                    raise RunBusyError(f"run directory {run_dir} is in use by evaluate.py reading it (evaluations "
                                       f"into their own --out share a run, a writer is refused until they finish); {fix}")
        # only a writer is left: its note says who it is (a note with no writer is stale, so is not read first)
        note = os.pread(fd, 4096, 0).decode("utf-8", "replace").strip()
        if note:
            raise RunBusyError(f"run directory {run_dir} is in use by {note}; {fix}")
        time.sleep(0.025)
    raise RunBusyError(f"run directory {run_dir} is in use by another process; {fix}")


@contextlib.contextmanager
def hold_run(run_dir: str, what: str, shared: bool = False,
             fix: str = "wait for it to finish, or choose another --run-dir"):
    """Hold the run directory: ``shared`` for a process that only reads it (any number of them at
    once), else exclusively for one that writes it; a conflicting holder is refused at once, named.

    The lock file is never followed through a symbolic link, nor is anything but a regular file
    truncated; an exclusive holder's writes inside the run never pass through a symbolic link.
    """
    path = os.path.join(run_dir, LOCK_FILE)
    try:
        fd = open_lock_file(path)
    except UnsafePathError:
        raise
    except OSError:
        if not shared:
            raise
        try:  # a read-only run (a shared or committed one): its lock can still be taken to read it
            fd = open_lock_file(path, create=False, writable=False)
        except (PermissionError, FileNotFoundError):
            fd = None  # no lock file and none can be made: nobody can write this run either
    if fd is None:
        yield
        return
    try:
        _take_lock(fd, run_dir, shared, fix)
        if shared:
            yield
            return
        note = f"{what} (pid {os.getpid()})".encode()
        os.pwrite(fd, note, 0)  # the note first, then its end: a reader never sees it empty while it is held
        os.ftruncate(fd, len(note))
        _refuse_symlinks_inside(run_dir)
        try:
            with confined(run_dir):
                yield
        finally:
            os.ftruncate(fd, 0)
    finally:
        os.close(fd)  # closing the only descriptor releases the lock


def _refuse_symlinks_inside(run_dir: str) -> None:
    """A symbolic link inside a run (a linked eval/, a linked checkpoint) would carry its writes
    elsewhere: refused before any work, naming it."""
    for parent, dirs, files in os.walk(run_dir):
        for name in dirs + files:
            entry = os.path.join(parent, name)
            if os.path.islink(entry):
                raise UnsafePathError(f"{entry} is a symbolic link (to {os.readlink(entry)}) inside the run directory "
                                      f"{run_dir}; a run writes only inside its directory: replace the link with a "
                                      "real directory or file (or move it away) and rerun")


@contextlib.contextmanager
def exclusive_run(run_dir: str, what: str = "train.py", fix: str = "wait for it to finish, or choose another --run-dir"):
    """Hold the run directory for one process: a second one is refused at once, with who holds it."""
    with hold_run(run_dir, what, fix=fix):
        yield


@contextlib.contextmanager
def shared_run(run_dir: str, what: str = "evaluate.py"):
    """Hold the run directory to read it, beside other readers; refused while a writer holds it."""
    with hold_run(run_dir, what, shared=True,
                  fix="wait for it to finish (evaluations that only read the run can share it)"):
        yield


def sha256_json(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()


class RunMismatchError(ValueError):
    """The run directory belongs to a run with another spec or config."""


class Run:
    """One run directory and its stage bookkeeping."""

    def __init__(self, run_dir: str, spec: dict, label: str, config: dict,
                 identity: Callable[[dict], Any] | None = None):
        """``identity(config dict)``: what of a config makes a run this run (default: all of it); an
        existing record whose config has the same identity is resumed."""
        self.dir = os.path.abspath(run_dir)
        self.path = os.path.join(self.dir, RUN_FILE)
        config_sha = sha256_json(config)
        if os.path.exists(self.dir) and not os.path.isdir(self.dir):
            raise ValueError(f"run directory {self.dir} is a file; choose another --run-dir")
        if os.path.exists(self.path):
            record = read_record(self.dir)
            stored = record.get("config")
            same = (record.get("config_sha256") == config_sha or
                    (identity is not None and isinstance(stored, dict)
                     and sha256_json(identity(stored)) == sha256_json(identity(config))))  # JSON: tuples == lists
            if record.get("spec") != spec or not same:
                diff = {
                    k: (record.get("spec", {}).get(k), spec.get(k))
                    for k in sorted(set(spec) | set(record.get("spec", {})))
                    if record.get("spec", {}).get(k) != spec.get(k)
                }
                raise RunMismatchError(
                    f"run directory {self.dir} holds another run "
                    f"({'spec differs: ' + str(diff) if diff else 'config differs'}); "
                    "rerun with the same options to resume it, or choose another --run-dir"
                )
            self.record = record
        else:
            check_writable_dir(self.dir, "run directory", "choose another --run-dir")
            self.record = {
                "spec": spec,
                "label": label,
                "config": config,
                "config_sha256": config_sha,
                "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                "stages": {},
            }
            atomic_write_json(os.path.join(self.dir, "config.json"), config)
            self.save()

    def save(self) -> None:
        atomic_write_json(self.path, self.record)

    def done(self, stage: str) -> bool:
        return self.record["stages"].get(stage, {}).get("status") == "done"

    def outputs(self, stage: str) -> dict:
        return absolute_outputs(self.dir, self.record["stages"][stage]["outputs"])

    def stage(self, name: str, fn: Callable[[], tuple[dict, bool]]) -> dict:
        """Run `fn` unless `name` is done; `fn` returns (outputs, reused). Returns the outputs."""
        if self.done(name):
            print(f"[{name}] done earlier, skipped")
            return self.outputs(name)
        print(f"[{name}] ...")
        self.record["stages"][name] = {"status": "running", "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
        self.save()
        started = time.time()
        outputs, reused = fn()
        wall = time.time() - started
        self.record["stages"][name] = {
            "status": "done",
            "wall_time_s": wall,
            "reused": bool(reused),
            "outputs": relative_outputs(self.dir, outputs),
        }
        self.save()
        print(f"[{name}] {'reused' if reused else 'done'} in {wall:.1f} s")
        return outputs
