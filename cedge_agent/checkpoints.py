"""Safe persistence: JSON + safetensors artifacts, weights-only training checkpoints, atomic writes.

Nothing here unpickles arbitrary objects: tensors go through safetensors, training checkpoints
through ``torch.load(weights_only=True)``, metadata through JSON.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from odrl_envs.atomic import atomic_write, atomic_write_text  # noqa: F401  (re-exported)


def save_json(path: str, obj: Any) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True))


MAX_JSON_BYTES = 64 * 2**20  # metadata files are kilobytes; refuse to parse anything huge


def load_json(path: str) -> Any:
    """A JSON file, refused with one line naming it when missing, huge or malformed."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: file not found (expected a JSON file written by cedge_agent)")
    size = os.path.getsize(path)
    if size > MAX_JSON_BYTES:
        raise ValueError(f"{path}: {size / 2**20:.0f} MiB is too large for a metadata file (limit "
                         f"{MAX_JSON_BYTES / 2**20:.0f} MiB); not a file cedge_agent wrote")
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: not valid JSON ({exc}); the file is damaged, re-save or retrain it") from None


def config_from_dict(build: Any, d: Any, where: str) -> Any:
    """A config read from a file: ``build(**d)`` for a dataclass, ``build(d)`` for a converter
    function; every error names the file."""
    if not isinstance(d, dict):
        raise ValueError(f"{where}: the config is not a JSON object")
    try:
        return build(**d) if isinstance(build, type) else build(d)
    except (TypeError, KeyError) as exc:  # unknown or missing fields
        raise ValueError(f"{where}: the config does not fit {getattr(build, '__name__', build)} ({exc}); "
                         "written by another version?") from None
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from None


def meta_int(meta: Any, key: str, where: str, lo: int = 1, hi: int = 4096) -> int:
    """An integer entry of a metadata dict, within sanity bounds, before anything is sized by it."""
    v = meta.get(key) if isinstance(meta, dict) else None
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
        raise ValueError(f"{where}: {key} must be an integer in [{lo}, {hi}], got {v!r}; the file is damaged")
    return v


def save_tensors(path: str, tensors: Mapping[str, torch.Tensor]) -> None:
    """Atomically save a flat name -> tensor dict as safetensors (tensors moved to CPU, contiguous)."""
    cpu = {k: v.detach().to("cpu").contiguous() for k, v in tensors.items()}
    atomic_write(path, lambda tmp: save_file(cpu, tmp))


def load_tensors(path: str, device: str | torch.device = "cpu") -> dict[str, torch.Tensor]:
    """Load a safetensors file and check every floating tensor is finite."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: tensor file not found (expected a .safetensors written by cedge_agent)")
    try:
        tensors = load_file(path, device=str(device))
    except Exception as exc:  # safetensors raises its own error type for a bad header or truncation
        raise ValueError(f"{path}: not a readable safetensors file ({exc}); the file is damaged, re-save or retrain it") from None
    for k, v in tensors.items():
        if v.is_floating_point() and not torch.isfinite(v).all():
            raise ValueError(f"{path}: tensor {k!r} holds non-finite values; the file is corrupt, retrain or re-save it")
    return tensors


def check_state_dict(module: torch.nn.Module, state: Mapping[str, torch.Tensor], what: str) -> None:
    """Fail clearly when ``state`` does not match ``module``'s parameter names and shapes."""
    own = module.state_dict()
    missing = sorted(set(own) - set(state))
    extra = sorted(set(state) - set(own))
    if missing or extra:
        raise ValueError(f"{what}: weights do not match the network (missing {missing[:5]}, unexpected {extra[:5]}); "
                         "the file was written for another architecture/config")
    for k, v in own.items():
        if tuple(v.shape) != tuple(state[k].shape):
            raise ValueError(f"{what}: tensor {k!r} has shape {tuple(state[k].shape)}, the network expects "
                             f"{tuple(v.shape)}; the file was written for another observation size or config")


def save_training_state(path: str, state: Mapping[str, Any]) -> None:
    """Atomically save a resumable training checkpoint (tensors, numbers, strings, nested dicts only)."""
    atomic_write(path, lambda tmp: torch.save(dict(state), tmp))


def load_training_state(path: str, device: str | torch.device = "cpu") -> dict[str, Any]:
    """Load a checkpoint written by :func:`save_training_state` without unpickling code."""
    return torch.load(path, map_location=device, weights_only=True)


def hash_tensors(tensors: Mapping[str, torch.Tensor], extra: Any = None) -> str:
    """SHA-256 (hex, 16 chars) over sorted names, dtypes, shapes and bytes, plus optional JSON ``extra``."""
    h = hashlib.sha256()
    for k in sorted(tensors):
        v = tensors[k].detach().to("cpu").contiguous().reshape(-1)
        h.update(k.encode())
        h.update(str(v.dtype).encode())
        h.update(str(tuple(v.shape)).encode())
        h.update(v.view(torch.uint8).numpy().tobytes() if v.numel() else b"")
    if extra is not None:
        h.update(json.dumps(extra, sort_keys=True).encode())
    return h.hexdigest()[:16]


def hash_arrays(data: Mapping[str, np.ndarray]) -> str:
    """SHA-256 (hex, 16 chars) of a dict of numpy arrays (a dataset's content hash)."""
    h = hashlib.sha256()
    for k in sorted(data):
        v = np.ascontiguousarray(np.asarray(data[k]))
        h.update(k.encode())
        h.update(str(v.dtype).encode())
        h.update(str(v.shape).encode())
        h.update(v.tobytes())
    return h.hexdigest()[:16]


class CsvLog:
    """Append-only CSV training log that survives resumption, mirrored to TensorBoard.

    On resume, rows with ``step`` beyond the checkpoint's step (written after the last checkpoint of
    a crashed run) are dropped so the log never holds two histories. When ``tag`` is given and
    ``torch.utils.tensorboard`` is importable (``pip install tensorboard``), every numeric value
    also goes to TensorBoard as ``{tag}/{field}`` in a ``tb/`` folder beside the CSV (events after
    the resume step purged); the CSV stays the canonical record.
    """

    def __init__(self, path: str, fields: list[str], resume_step: int = 0, tag: str | None = None) -> None:
        self.path, self.fields, self.tag = path, list(fields), tag
        rows: list[str] = []
        if resume_step > 0 and os.path.isfile(path):
            with open(path, encoding="utf-8") as f:
                lines = f.read().splitlines()
            if lines and lines[0].split(",") == self.fields:
                rows = [ln for ln in lines[1:] if ln and int(float(ln.split(",")[0])) <= resume_step]
        atomic_write_text(path, "\n".join([",".join(self.fields), *rows]) + "\n")
        self._tb = None
        if tag is not None:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:  # tensorboard is an optional extra
                SummaryWriter = None
            if SummaryWriter is not None:
                self._tb = SummaryWriter(os.path.join(os.path.dirname(os.path.abspath(path)), "tb"),
                                         purge_step=resume_step + 1 if resume_step > 0 else None)

    def write(self, **values: Any) -> None:
        with open(self.path, "a", encoding="utf-8") as f:
            f.write(",".join(f"{values.get(k, '')}" for k in self.fields) + "\n")
        if self._tb is not None and "step" in values:
            step = int(float(values["step"]))
            for k in self.fields[1:]:
                try:
                    v = float(values[k])
                except (KeyError, TypeError, ValueError):
                    continue
                if np.isfinite(v):
                    self._tb.add_scalar(f"{self.tag}/{k}", v, step)
            self._tb.flush()

    def close(self) -> None:
        if self._tb is not None:
            self._tb.close()
            self._tb = None
