"""Compact run records: one small JSON per finished, evaluated run, kept in the repository under
``results/{task}/{label}-{preset}-seed{N}.json`` so that tables rebuild from the repository alone.

A record holds the run's task, method label, seed and preset, the hash of its resolved config and
the code version, its evaluation summary with every episode's score, each stage's wall time, the
machine kind it ran on and the command that reproduces it. ``python evaluate.py record RUN_DIR``
writes one; ``python evaluate.py report results/`` turns them into docs/results.md.
"""

from __future__ import annotations

import json
import os
import platform
import shlex
import subprocess
import sys

import torch

from cedge_agent.checkpoints import load_json
from cedge_agent.experiments.presets import run_label
from cedge_agent.experiments.runs import read_record, sha256_json
from cedge_agent.runtime.precision import native_bfloat16
from odrl_envs import __version__
from odrl_envs.atomic import atomic_write_text

RECORD_KIND = "cedge-odrl run record"
RECORD_VERSION = 1
REPRODUCE = "python train.py --task {task} --method {method} --preset {preset} --seed {seed}"


def machine_kind(device: str = "cpu") -> str:
    """The accelerator or CPU kind that decides speed and float types: a GPU's name, else the CPU's
    widest vector unit (AMX, AVX-512 with or without bfloat16, AVX2)."""
    if str(device).startswith("cuda") and torch.cuda.is_available():
        return torch.cuda.get_device_name(torch.device(device))
    flags = set()
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("flags"):
                    flags = set(line.split(":", 1)[1].split())
                    break
    except OSError:
        pass
    if "amx_bf16" in flags:
        return "x86 AMX"
    if "avx512f" in flags:
        return "x86 AVX-512 bfloat16" if native_bfloat16("cpu") else "x86 AVX-512"
    if "avx2" in flags:
        return "x86 AVX2"
    return platform.machine() or "unknown"


def code_version() -> str:
    """The package version, with the git commit of the checkout when there is one."""
    here = os.path.dirname(os.path.abspath(__file__))
    try:
        commit = subprocess.run(["git", "-C", here, "rev-parse", "--short=12", "HEAD"], capture_output=True,
                                text=True, timeout=10, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return __version__
    return f"{__version__}+g{commit}"


def reproduce_command(spec: dict) -> str:
    cmd = REPRODUCE.format(**spec)
    if spec.get("data", "source+target") != "source+target":
        cmd += f" --data {shlex.quote(spec['data'])}"
    if spec.get("guidance", "all") != "all":
        cmd += f" --guidance {spec['guidance']}"
    return cmd


def make_record(run_dir: str, machine: str | None = None, version: str | None = None) -> dict:
    """The compact record of an evaluated run directory (``run.json`` and ``eval/results.json``)."""
    run = read_record(run_dir)
    results_path = os.path.join(run_dir, "eval", "results.json")
    if not os.path.isfile(results_path):
        raise FileNotFoundError(f"{run_dir}: not evaluated (no eval/results.json); run `python evaluate.py --run {run_dir}`")
    results = load_json(results_path)
    spec = run["spec"]
    return {
        "kind": RECORD_KIND,
        "version": RECORD_VERSION,
        "task": spec["task"],
        "label": run["label"],
        "method": spec["method"],
        "seed": spec["seed"],
        "preset": spec["preset"],
        "spec": spec,
        "config_sha256": run.get("config_sha256") or sha256_json(run["config"]),
        "code_version": version or code_version(),
        "machine": machine or machine_kind(),
        "evaluation": {
            "episodes_per_seed": results["episodes_per_seed"],
            "seeds": results["seeds"],
            "mean_score": results["mean_score"],
            "seed_mean_scores": results["seed_mean_scores"],
            "seed_mean_returns": results["seed_mean_returns"],
            "normalized_scores": results["normalized_scores"],
            "returns": results["returns"],
        },
        "stage_wall_time_s": {name: (None if st.get("reused") else st.get("wall_time_s"))
                              for name, st in run.get("stages", {}).items()},
        "command": reproduce_command(spec),
    }


def record_path(root: str, record: dict) -> str:
    name = record["label"].replace("[", "-").replace("]", "").replace("+", "_")
    return os.path.join(root, record["task"], f"{name}-{record['preset']}-seed{record['seed']}.json")


def has_record(root: str, spec, config) -> bool:
    """Whether ``root`` holds the record of this run: the same task, label, preset and seed, and a
    resolved config of the same hash."""
    label = run_label(spec, config)
    path = record_path(root, {"task": spec.task, "label": label, "preset": spec.preset, "seed": spec.seed})
    if not os.path.isfile(path):
        return False
    try:
        data = load_json(path)
    except (OSError, ValueError):
        return False
    return is_record(data) and data.get("config_sha256") == sha256_json(config.to_dict())


def write_record(root: str, record: dict) -> str:
    os.makedirs(os.path.dirname(record_path(root, record)), exist_ok=True)
    return atomic_write_text(record_path(root, record), json.dumps(record, indent=1, sort_keys=True) + "\n")


def is_record(data: object) -> bool:
    return isinstance(data, dict) and data.get("kind") == RECORD_KIND


def read_records(root: str) -> list[dict]:
    """Every run record below ``root``, in the report's form (task, method, scores, stages)."""
    found = []
    for dirpath, _dirs, files in sorted(os.walk(root)):
        for name in sorted(files):
            if not name.endswith(".json"):
                continue
            path = os.path.join(dirpath, name)
            try:
                data = load_json(path)
            except (OSError, ValueError) as exc:
                print(f"report: skipping {path}: {exc}", file=sys.stderr)
                continue
            if not is_record(data):
                continue
            ev = data["evaluation"]
            found.append({"run_dir": path, "task": data["task"], "method": f"{data['label']} ({data['preset']})",
                          "seed_mean_scores": ev["seed_mean_scores"], "seed_mean_returns": ev["seed_mean_returns"],
                          "stages": {k: {"wall_time_s": v} if v is not None else {"reused": True}
                                     for k, v in data.get("stage_wall_time_s", {}).items()},
                          "synthetic_quality": None})
    return found
