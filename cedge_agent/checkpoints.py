"""Safe persistence: JSON + safetensors artifacts, weights-only training checkpoints, atomic writes.

Nothing here unpickles arbitrary objects: tensors go through safetensors, training checkpoints
through ``torch.load(weights_only=True)``, metadata through JSON.
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import re
import stat
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file
from safetensors.torch import save as save_tensor_bytes

from odrl_envs.atomic import atomic_write, atomic_write_bytes, atomic_write_text  # noqa: F401  (re-exported)


def save_json(path: str, obj: Any) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True))


MAX_JSON_BYTES = 64 * 2**20  # metadata files are kilobytes; refuse to parse anything huge
MAX_JSON_DEPTH = 64  # metadata nests a few levels; deeper is crafted, and would overflow the parser's recursion
_JSON_STRING = re.compile(rb'"[^"\\]*(?:\\.[^"\\]*)*"', re.DOTALL)  # brackets inside strings do not nest
_OPEN, _CLOSE = np.frombuffer(b"[{", np.uint8), np.frombuffer(b"]}", np.uint8)


def json_depth(raw: bytes) -> int:
    """How deeply a JSON text's arrays and objects nest, counted without parsing it (so without recursion)."""
    text = _JSON_STRING.sub(b"", raw)
    depth = peak = 0
    for start in range(0, len(text), 2**20):  # in chunks: a 64 MiB file needs no 512 MiB of counters
        chunk = np.frombuffer(text, np.uint8, count=min(2**20, len(text) - start), offset=start)
        level = depth + np.cumsum(np.isin(chunk, _OPEN).astype(np.int64) - np.isin(chunk, _CLOSE))
        peak, depth = max(peak, int(level.max())), int(level[-1])
    return peak


def check_json_depth(raw: bytes, where: str) -> None:
    """Refuse a JSON text nested deeper than MAX_JSON_DEPTH, with one line naming it."""
    depth = json_depth(raw)
    if depth > MAX_JSON_DEPTH:
        raise ValueError(f"{where}: JSON nested {depth} levels deep (limit {MAX_JSON_DEPTH}); not a file cedge_agent "
                         "wrote, re-save or retrain it")


class FileRecord(dict):
    """A dict read from a file whose missing keys are named with the file and where in it they were
    expected, so a damaged or foreign file never ends in a bare ``KeyError: 'task'``."""

    def __init__(self, *args: Any, file: str = "", at: str = "", fix: str = "", **kw: Any) -> None:
        super().__init__(*args, **kw)
        self.file, self.at, self.fix = file, at, fix

    def __missing__(self, key: Any):
        place = f"{self.at!r} has" if self.at else "has"
        raise KeyError(f"{self.file}: {place} no {key!r} entry; {self.fix}")


_JSON_FIX = "the file is damaged or was written by another version, re-save or retrain it"


def _named(value: Any, file: str, at: str) -> Any:
    """``value`` with every JSON object inside it a FileRecord that knows its place in ``file``."""
    nested = (dict, list)  # only containers get a place name: a long list of numbers costs no strings
    if isinstance(value, dict):
        return FileRecord({k: _named(v, file, f"{at}.{k}" if at else str(k)) if isinstance(v, nested) else v
                           for k, v in value.items()}, file=file, at=at, fix=_JSON_FIX)
    if isinstance(value, list):
        return [_named(v, file, f"{at}[{i}]") if isinstance(v, nested) else v for i, v in enumerate(value)]
    return value


def _regular_file(path: str, what: str) -> None:
    """Refuse a missing path or one that is not a regular file (a FIFO would block the read forever)."""
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: file not found (expected {what})") from None
    except OSError as exc:
        raise OSError(f"{path}: cannot be read ({exc.strerror}); expected {what}") from None
    if not stat.S_ISREG(mode):
        raise ValueError(f"{path}: not a regular file (expected {what}); pass the file itself")


def load_json(path: str) -> FileRecord:
    """A JSON object from a file, refused with one line naming it when missing, not a regular file, huge,
    nested too deeply, malformed or not an object; a missing key read from it names the file."""
    _regular_file(path, "a JSON file written by cedge_agent")
    size = os.path.getsize(path)
    if size > MAX_JSON_BYTES:
        raise ValueError(f"{path}: {size / 2**20:.0f} MiB is too large for a metadata file (limit "
                         f"{MAX_JSON_BYTES / 2**20:.0f} MiB); not a file cedge_agent wrote")
    with open(path, "rb") as f:
        raw = f.read(MAX_JSON_BYTES + 1)
    check_json_depth(raw, path)
    try:
        obj = json.loads(raw.decode("utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: not valid JSON ({exc}); the file is damaged, re-save or retrain it") from None
    except RecursionError:  # the depth count above makes this unreachable for well-formed files; kept as a net
        raise ValueError(f"{path}: JSON nested too deeply; not a file cedge_agent wrote") from None
    if not isinstance(obj, dict):
        raise ValueError(f"{path}: holds a JSON {type(obj).__name__}, not an object; not a file cedge_agent wrote, "
                         "re-save or retrain it")
    return _named(obj, path, "")


def config_from_dict(build: Any, d: Any, where: str) -> Any:
    """A config read from a file: ``build(**d)`` for a dataclass, ``build(d)`` for a converter
    function; every error names the file."""
    if not isinstance(d, dict):
        got = "missing" if d is None else f"a JSON {type(d).__name__}"
        raise ValueError(f"{where}: the config is {got}, not a JSON object; the file is damaged or was written by "
                         "another version")
    try:
        return build(**d) if isinstance(build, type) else build(d)
    except (TypeError, KeyError, AttributeError) as exc:  # unknown, missing or wrongly shaped fields
        msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        raise ValueError(f"{where}: the config does not fit {getattr(build, '__name__', build)} ({msg}); "
                         "written by another version?") from None
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from None


def meta_int(meta: Any, key: str, where: str, lo: int = 1, hi: int = 4096) -> int:
    """An integer entry of a metadata dict, within sanity bounds, before anything is sized by it."""
    if not isinstance(meta, dict):
        raise ValueError(f"{where}: holds a JSON {type(meta).__name__}, not an object; the file is damaged")
    if key not in meta:
        raise ValueError(f"{where}: no {key!r} entry (an integer in [{lo}, {hi}]); the file is damaged or was "
                         "written by another version")
    v = meta[key]
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
        raise ValueError(f"{where}: {key} must be an integer in [{lo}, {hi}], got {v!r}; the file is damaged")
    return v


def save_tensors(path: str, tensors: Mapping[str, torch.Tensor]) -> None:
    """Atomically save a flat name -> tensor dict as safetensors (tensors moved to CPU, contiguous)."""
    cpu = {k: v.detach().to("cpu").contiguous() for k, v in tensors.items()}
    # serialized here and written by Python: a full disk is an OSError naming the file, and the
    # file keeps the mode atomic_write gives it (save_file re-creates it as 0600)
    atomic_write_bytes(path, save_tensor_bytes(cpu))


def load_tensors(path: str, device: str | torch.device = "cpu") -> dict[str, torch.Tensor]:
    """Load a safetensors file and check every floating tensor is finite."""
    _regular_file(path, "a .safetensors written by cedge_agent")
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
    def write(tmp: str) -> None:
        # through a Python file: a full disk is then ENOSPC, not torch's "enforce fail at inline_container.cc"
        with open(tmp, "wb") as f:
            torch.save(dict(state), f)

    atomic_write(path, write)


def torch_load_reason(exc: BaseException) -> str:
    """The line of a torch.load error that says what is wrong (its messages run to paragraphs of advice)."""
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    key = next((ln for ln in lines if "GLOBAL" in ln or "Unsupported" in ln), lines[0] if lines else type(exc).__name__)
    return key.split(". ")[0][:200]  # its first sentence: the rest is advice on loading it anyway


def load_training_state(path: str, device: str | torch.device = "cpu") -> FileRecord:
    """Load a checkpoint written by :func:`save_training_state` without unpickling code; a damaged or
    foreign file is refused with one line naming it, and a missing entry read from it names it too."""
    fix = "delete it to train from the start"
    _regular_file(path, "a training checkpoint written by cedge_agent")
    try:
        state = torch.load(path, map_location=device, weights_only=True)
    except pickle.UnpicklingError as exc:  # weights_only refused a global: the file holds more than tensors
        raise ValueError(f"{path}: not a training checkpoint cedge_agent wrote (it pickles objects: "
                         f"{torch_load_reason(exc)}); {fix}") from None
    except (RuntimeError, EOFError, ValueError, OSError) as exc:  # torch's reader on a truncated or garbled file
        raise ValueError(f"{path}: not a readable training checkpoint ({torch_load_reason(exc)}); the file is "
                         f"damaged, {fix}") from None
    if not isinstance(state, dict):
        raise ValueError(f"{path}: holds a {type(state).__name__}, not a training checkpoint; {fix}")
    return FileRecord(state, file=path, fix=f"the checkpoint is damaged or of another version, {fix}")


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
