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

from cedge_agent.checkpoints import load_json
from odrl_envs.atomic import (
    atomic_write_json,  # keys keep insertion order: stages in the order they ran
    check_writable_dir,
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


def absolute_outputs(run_dir: str, outputs: dict) -> dict:
    out = dict(outputs)
    for k in PATH_KEYS:
        v = out.get(k)
        if isinstance(v, str) and not os.path.isabs(v):
            out[k] = os.path.normpath(os.path.join(run_dir, v))
    return out


def read_record(run_dir: str) -> dict:
    """A run directory's run.json, with one-line errors for what is not a run directory."""
    path = os.path.join(run_dir, RUN_FILE)
    if os.path.isfile(run_dir):
        raise ValueError(f"{run_dir} is a file, not a run directory")
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{run_dir} is not a run directory (no {RUN_FILE}); train one with train.py")

    record = load_json(path)
    if not (isinstance(record, dict) and isinstance(record.get("spec"), dict) and isinstance(record.get("stages"), dict)):
        raise ValueError(f"{path}: not a run record (needs 'spec' and 'stages'); the file is damaged")
    return record


@contextlib.contextmanager
def exclusive_run(run_dir: str, what: str = "train.py"):
    """Hold the run directory for one process: a second one is refused at once, with who holds it."""
    import fcntl

    path = os.path.join(run_dir, LOCK_FILE)
    with open(path, "a+", encoding="utf-8") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            holder = f.read().strip() or "another process"
            raise RunBusyError(f"run directory {run_dir} is in use by {holder}; wait for it to finish, or choose "
                               "another --run-dir") from None
        f.seek(0)
        f.truncate()
        f.write(f"{what} (pid {os.getpid()})")
        f.flush()
        try:
            yield
        finally:
            f.seek(0)
            f.truncate()
            fcntl.flock(f, fcntl.LOCK_UN)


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
