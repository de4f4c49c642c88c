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

import hashlib
import json
import os
import time
from collections.abc import Callable
from typing import Any

from odrl_envs.atomic import atomic_write_json  # keys keep insertion order: stages in the order they ran

RUN_FILE = "run.json"


def sha256_json(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()


class RunMismatchError(ValueError):
    """The run directory belongs to a run with another spec or config."""


class Run:
    """One run directory and its stage bookkeeping."""

    def __init__(self, run_dir: str, spec: dict, label: str, config: dict):
        self.dir = os.path.abspath(run_dir)
        self.path = os.path.join(self.dir, RUN_FILE)
        config_sha = sha256_json(config)
        if os.path.exists(self.path):
            with open(self.path, encoding="utf-8") as f:
                record = json.load(f)
            if record.get("spec") != spec or record.get("config_sha256") != config_sha:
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
            os.makedirs(self.dir, exist_ok=True)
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
        return self.record["stages"][stage]["outputs"]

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
            "outputs": outputs,
        }
        self.save()
        print(f"[{name}] {'reused' if reused else 'done'} in {wall:.1f} s")
        return outputs
