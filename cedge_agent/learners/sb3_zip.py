"""Open Stable-Baselines3 model zips without unpickling anything.

An SB3 zip's ``data`` entry is JSON, but every value that is not plain JSON (the spaces, the
policy and buffer classes, schedules, policy kwargs holding classes) is stored as a base64
cloudpickle under ``":serialized:"``, which ``SAC.load`` unpickles: a shared zip can run any code
on load. This loader never unpickles. It rebuilds each such value from the readable fields SB3
writes beside the pickle and hands it to SB3 through ``custom_objects``, so SB3 never touches a
pickle either (its ``.pth`` entries are loaded with ``weights_only=True``):

- ``observation_space`` / ``action_space``: a ``Box`` from its stated dtype, shape and bounds, or a
  ``Discrete`` from ``n`` and ``start``;
- ``policy_class``, ``replay_buffer_class``, ``rollout_buffer_class``: a class of SB3 itself,
  named by its module and its methods' qualified names;
- ``policy_kwargs``: its readable items, classes resolved only inside ``torch.nn``, ``torch.optim``
  and ``stable_baselines3``;
- ``lr_schedule``, ``clip_range``, ``clip_range_vf``: constant schedules (their stated value, or
  ``learning_rate``), which is all that inference needs;
- ``train_freq``: SB3's default ``(1, "step")`` (its value is not stated; it matters only to
  continued online training).

Any other pickled field is refused, naming it. As a tamper check, the opcodes of every rebuilt
field's pickle are scanned (not run): a pickle that reaches beyond the libraries SB3 itself pickles
from is not what SB3 writes, and the zip is refused.
"""

from __future__ import annotations

import base64
import binascii
import importlib
import json
import math
import pickletools
import re
import zipfile
from typing import Any

import numpy as np

ALGORITHMS = ("sac", "td3", "ddpg", "ppo", "a2c")
MAX_DATA_BYTES = 16 * 2**20  # the data JSON of a locomotion policy is ~20 KB
MAX_UNCOMPRESSED_BYTES = 2 * 2**30  # refuse zip bombs before reading any member
MAX_SPACE_ENTRIES = 2**20

# where the classes and functions that SB3's own pickles reference live
_PICKLE_MODULES = ("gymnasium.spaces", "numpy", "stable_baselines3", "torch.nn", "torch.optim", "collections",
                   "copyreg")
_PICKLE_BUILTINS = {"bool", "int", "float", "complex", "str", "bytes", "bytearray", "tuple", "list", "dict", "set",
                    "frozenset", "slice", "range", "object", "type", "NoneType"}
# classes a policy_kwargs entry may name, by module prefix
_CLASS_MODULES = ("torch.nn.modules", "torch.optim", "stable_baselines3")
_SCHEDULES = ("lr_schedule", "clip_range", "clip_range_vf")


class UnsafeModelError(ValueError):
    """The zip holds something this loader will not rebuild without unpickling it."""


def load_sb3_zip(path: str, device: str = "cpu"):
    """Open an SB3 model zip (SAC, TD3, DDPG, PPO, A2C) with no unpickling; see the module docstring."""
    import stable_baselines3 as sb3

    data = read_data_json(path)
    algo = algorithm_of(data, path)
    custom = rebuild_serialized(data, path)
    return getattr(sb3, algo.upper()).load(path, device=device, custom_objects=custom)


def read_data_json(path: str) -> dict:
    """The ``data`` entry of an SB3 zip as a dict, after checking the archive's sizes."""
    try:
        with zipfile.ZipFile(path) as zf:
            infos = zf.infolist()
            total = sum(i.file_size for i in infos)
            if total > MAX_UNCOMPRESSED_BYTES:
                raise UnsafeModelError(f"{path}: the zip would unpack to {total / 2**30:.1f} GiB "
                                       f"(limit {MAX_UNCOMPRESSED_BYTES / 2**30:.0f} GiB); not an SB3 policy")
            info = next((i for i in infos if i.filename == "data"), None)
            if info is None:
                raise ValueError(f"{path} is not a Stable-Baselines3 model zip (no 'data' entry)")
            if info.file_size > MAX_DATA_BYTES:
                raise UnsafeModelError(f"{path}: its 'data' entry is {info.file_size / 2**20:.1f} MiB "
                                       f"(limit {MAX_DATA_BYTES / 2**20:.0f} MiB); not an SB3 policy")
            raw = zf.read(info)
    except zipfile.BadZipFile as exc:
        raise ValueError(f"{path} is not a Stable-Baselines3 model zip ({exc})") from None
    try:
        data = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: its 'data' entry is not valid JSON ({exc})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: its 'data' entry is not a JSON object")
    return data


def algorithm_of(data: dict, path: str) -> str:
    """'sac', 'td3', ... from the module of the zip's policy class."""
    pc = data.get("policy_class")
    module = str(pc.get("__module__", "")) if isinstance(pc, dict) else ""
    for name in ALGORITHMS:
        if module.startswith(f"stable_baselines3.{name}."):
            return name
    if module == "stable_baselines3.common.policies":  # PPO and A2C share ActorCriticPolicy
        return "ppo" if "clip_range" in data else "a2c"
    raise ValueError(f"{path}: cannot tell which SB3 algorithm saved it (policy module {module!r}); load it yourself "
                     "and pass it to odrl_envs.evaluation.evaluate")


def rebuild_serialized(data: dict, path: str) -> dict[str, Any]:
    """custom_objects for every pickled field of ``data``; refuses the fields it cannot rebuild."""
    out: dict[str, Any] = {}
    for key, value in data.items():
        if not (isinstance(value, dict) and ":serialized:" in value):
            continue
        where = f"{path}: field {key!r}"
        if key in _SCHEDULES:
            out[key] = _schedule(value, data, where)
            continue
        _check_pickle(value[":serialized:"], where)
        if key in ("observation_space", "action_space"):
            out[key] = _space(value, where)
        elif key in ("policy_class", "replay_buffer_class", "rollout_buffer_class"):
            out[key] = _sb3_class(value, where)
        elif key == "policy_kwargs":
            out[key] = _kwargs(value, where)
        elif key == "train_freq":
            from stable_baselines3.common.type_aliases import TrainFreq, TrainFrequencyUnit

            out[key] = TrainFreq(1, TrainFrequencyUnit.STEP)
        else:
            raise UnsafeModelError(f"{where} is a pickled {value.get(':type:', 'object')} that this loader does not "
                                   "rebuild, and it never unpickles; re-save the model without it, or load it "
                                   "yourself if you trust its author")
    return out


def pickle_globals(blob: bytes) -> list[tuple[str | None, str | None]]:
    """(module, name) of every global a pickle references, read from its opcodes without running it.
    A name that cannot be determined statically comes back as None."""
    found: list[tuple[str | None, str | None]] = []
    stack: list[Any] = []  # the string pushed by each op, None for anything else
    memo: dict[int, Any] = {}
    for op, arg, _ in pickletools.genops(blob):
        name = op.name
        if name in ("SHORT_BINUNICODE", "BINUNICODE", "BINUNICODE8", "UNICODE", "SHORT_BINSTRING", "BINSTRING",
                    "STRING"):
            stack.append(arg)
        elif name == "MEMOIZE":
            memo[len(memo)] = stack[-1] if stack else None
        elif name in ("PUT", "BINPUT", "LONG_BINPUT"):
            memo[arg] = stack[-1] if stack else None
        elif name in ("GET", "BINGET", "LONG_BINGET"):
            stack.append(memo.get(arg))
        elif name == "STACK_GLOBAL":
            module, attr = (stack[-2], stack[-1]) if len(stack) >= 2 else (None, None)
            found.append((module if isinstance(module, str) else None, attr if isinstance(attr, str) else None))
            stack.append(None)
        elif name in ("GLOBAL", "INST"):
            module, _, attr = str(arg).partition(" ")
            found.append((module, attr))
            stack.append(None)
        else:
            stack.append(None)
    return found


def _check_pickle(b64: Any, where: str) -> None:
    try:
        blob = base64.b64decode(str(b64), validate=True)
        refs = pickle_globals(blob)
    except (binascii.Error, ValueError) as exc:
        raise UnsafeModelError(f"{where}: its pickle is malformed ({exc}); the zip is damaged") from None
    for module, attr in refs:
        ok = module is not None and attr is not None and (
            any(module == m or module.startswith(m + ".") for m in _PICKLE_MODULES)
            or (module == "builtins" and attr in _PICKLE_BUILTINS))
        if not ok:
            raise UnsafeModelError(f"{where}: its pickle references {module}.{attr}, which SB3 never pickles there; "
                                   "the zip has been tampered with and is refused (nothing was unpickled)")


def _space(value: dict, where: str):
    import gymnasium as gym

    kind = str(value.get(":type:", ""))
    if kind.endswith(".Discrete'>"):
        n, start = value.get("n"), value.get("start", 0)
        if not isinstance(n, int) or not isinstance(start, int) or n <= 0:
            raise UnsafeModelError(f"{where}: a Discrete space needs a positive integer n, got {n!r}")
        return gym.spaces.Discrete(n, start=start)
    if not kind.endswith(".Box'>"):
        raise UnsafeModelError(f"{where}: a pickled {kind or 'object'}; only Box and Discrete spaces are rebuilt")
    shape = value.get("_shape")
    if not (isinstance(shape, list) and all(isinstance(s, int) and s >= 0 for s in shape)):
        raise UnsafeModelError(f"{where}: Box shape {shape!r} is not a list of non-negative integers")
    size = math.prod(shape)
    if size > MAX_SPACE_ENTRIES:
        raise UnsafeModelError(f"{where}: Box of {size} entries (limit {MAX_SPACE_ENTRIES})")
    dtype = str(value.get("dtype", ""))
    if dtype not in ("float16", "float32", "float64", "int8", "int16", "int32", "int64", "uint8"):
        raise UnsafeModelError(f"{where}: Box dtype {dtype!r} is not a numeric dtype")
    low = _bounds(value.get("low"), size, shape, where, "low")
    high = _bounds(value.get("high"), size, shape, where, "high")
    return gym.spaces.Box(low=low.astype(dtype), high=high.astype(dtype), shape=tuple(shape), dtype=np.dtype(dtype))


def _bounds(text: Any, size: int, shape: list[int], where: str, name: str) -> np.ndarray:
    """A numpy array's str() (as SB3 writes it: '[-inf -inf\\n 1.]', or one number) back to an array."""
    if isinstance(text, (int, float)):
        return np.full(shape, float(text))
    if not isinstance(text, str) or len(text) > 64 * (size + 1):
        raise UnsafeModelError(f"{where}: Box {name} bound {str(text)[:40]!r} is not a stated array")
    tokens = text.replace("[", " ").replace("]", " ").replace(",", " ").split()
    try:
        values = np.array([float(t) for t in tokens], dtype=np.float64)
    except ValueError:
        raise UnsafeModelError(f"{where}: Box {name} bound {text[:40]!r} does not parse as numbers "
                               "(SB3 abbreviates arrays over 1,000 entries)") from None
    if values.size == 1:
        return np.full(shape, values[0])
    if values.size != size or np.isnan(values).any():
        raise UnsafeModelError(f"{where}: Box {name} bound has {values.size} numbers for a shape of {size}")
    return values.reshape(shape)


def _resolve_class(module: str, qualname: str, where: str, prefixes: tuple[str, ...]):
    if not any(module == p or module.startswith(p + ".") for p in prefixes):
        raise UnsafeModelError(f"{where}: names {module}.{qualname}, outside {', '.join(prefixes)}")
    if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", qualname):
        raise UnsafeModelError(f"{where}: {qualname!r} is not a class name")
    try:
        obj = getattr(importlib.import_module(module), qualname)
    except (ImportError, AttributeError):
        raise UnsafeModelError(f"{where}: {module}.{qualname} does not exist in this installation") from None
    if not isinstance(obj, type):
        raise UnsafeModelError(f"{where}: {module}.{qualname} is not a class")
    return obj


def _sb3_class(value: dict, where: str):
    module = str(value.get("__module__", ""))
    # the class's own name, from the qualified names of the methods SB3 lists beside it
    names = {m.group(1) for v in value.values() if isinstance(v, str)
             for m in [re.match(r"<function ([A-Za-z_][A-Za-z0-9_]*)\.[A-Za-z_][A-Za-z0-9_]* at ", v)] if m}
    if len(names) != 1:
        raise UnsafeModelError(f"{where}: cannot tell which class it is from its stated methods ({sorted(names)})")
    return _resolve_class(module, names.pop(), where, ("stable_baselines3",))


def _kwargs(value: dict, where: str) -> dict:
    out = {}
    for k, v in value.items():
        if k.startswith(":"):
            continue
        if isinstance(v, str) and (m := re.fullmatch(r"<class '([A-Za-z0-9_.]+)\.([A-Za-z_][A-Za-z0-9_]*)'>", v)):
            out[k] = _resolve_class(m.group(1), m.group(2), f"{where}[{k!r}]", _CLASS_MODULES)
        elif isinstance(v, str) and v.startswith("<"):
            raise UnsafeModelError(f"{where}[{k!r}] holds {v[:60]!r}, which can only be rebuilt by unpickling")
        else:
            out[k] = v
    return out


def _schedule(value: dict, data: dict, where: str):
    stated = str(value.get("value_schedule", ""))
    m = re.fullmatch(r"ConstantSchedule\(val=([-+0-9.eE]+|inf|nan)\)", stated)
    if m:
        val = float(m.group(1))
    elif where.endswith("'lr_schedule'") and isinstance(data.get("learning_rate"), (int, float)):
        val = float(data["learning_rate"])
    else:
        val = 0.0  # a clip range or schedule whose value is not stated: inference never reads it
    if not math.isfinite(val):
        raise UnsafeModelError(f"{where}: schedule value {val} is not finite")
    try:  # SB3 >= 2.6 pickles schedules as these classes
        from stable_baselines3.common.utils import ConstantSchedule, FloatSchedule

        return FloatSchedule(ConstantSchedule(val))
    except ImportError:
        from stable_baselines3.common.utils import get_schedule_fn

        return get_schedule_fn(val)
