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
  continued online training);
- ``_last_obs``, ``_last_episode_starts``, ``_last_original_obs``, ``ep_info_buffer``,
  ``ep_success_buffer`` (where online training left off): ``None``, from which SB3 starts afresh;
- ``action_noise``: a ``NormalActionNoise`` from its stated mean and scale.

Any other pickled field is refused, naming it. As a tamper check, the opcodes of every rebuilt
field's pickle are scanned (not run): a pickle that reaches beyond the libraries SB3 itself pickles
from is not what SB3 writes, and the zip is refused.

The zip itself is read once, by :func:`read_model_zip`: entries with duplicate names (zip readers
disagree on which one counts), names that would leave a folder if unpacked (``..``, absolute paths)
and symlink or other non-file members are refused, and SB3 is handed an archive rebuilt in memory
from exactly the entries that were checked. Every size the zip declares (network widths and depth,
space sizes, buffer capacity) is bounded before anything is allocated; every ``.pth`` entry must be
a PyTorch tensor archive whose pickle references tensor types only, and holds finite numbers. Any
failure inside SB3's own load is one ``ValueError`` naming the zip.
"""

from __future__ import annotations

import base64
import binascii
import importlib
import inspect
import io
import json
import math
import os
import pickle
import pickletools
import re
import stat
import zipfile
import zlib
from dataclasses import dataclass
from typing import Any

import numpy as np

from cedge_agent.checkpoints import check_json_depth, torch_load_reason

ALGORITHMS = ("sac", "td3", "ddpg", "ppo", "a2c")
MAX_DATA_BYTES = 16 * 2**20  # the data JSON of a locomotion policy is ~20 KB
MAX_UNCOMPRESSED_BYTES = 2 * 2**30  # refuse zip bombs before reading any member
MAX_ENTRIES = 64  # SB3 writes eight
MAX_SPACE_ENTRIES = 100_000  # a Box's entries or a Discrete's n; locomotion has < 400, an 84x84 RGB image 21,168
MAX_LAYER_WIDTH = 4096  # net_arch widths; SB3's defaults are 64 and 256
MAX_LAYERS = 16  # hidden layers of one network in net_arch
MAX_NETWORK_PARAMETERS = 2**26  # one MLP's weights as declared (256 MiB of float32); a 256x256 policy has ~0.1M
MAX_CRITICS = 16  # policy_kwargs.n_critics; SB3's default is 2
MAX_ENVS = 1024  # the stored n_envs, which sizes the buffers SB3 builds on load
MAX_BUFFER_BYTES = 2**37  # the replay or rollout buffer SB3 builds on load (np.zeros: address space, not RAM)

# where the classes and functions that SB3's own pickles reference live
_PICKLE_MODULES = ("gymnasium.spaces", "numpy", "stable_baselines3", "torch.nn", "torch.optim", "collections",
                   "copyreg")
_PICKLE_BUILTINS = {"bool", "int", "float", "complex", "str", "bytes", "bytearray", "tuple", "list", "dict", "set",
                    "frozenset", "slice", "range", "object", "type", "NoneType"}
# classes a policy_kwargs entry may name, by module prefix
_CLASS_MODULES = ("torch.nn.modules", "torch.optim", "stable_baselines3")
_SCHEDULES = ("lr_schedule", "clip_range", "clip_range_vf")
# where online training left off (last observations, episode logs): inference never reads them
_TRAINING_STATE = ("_last_obs", "_last_episode_starts", "_last_original_obs", "ep_info_buffer", "ep_success_buffer")
# attributes SB3 never saves (BaseAlgorithm._excluded_save_params): from a zip they would steer the load,
# "env" above all, which SB3 hands to gymnasium.make (and a "module:Env" id imports that module)
_NEVER_SAVED = ("env", "policy", "device", "replay_buffer", "rollout_buffer", "_vec_normalize_env", "_logger",
                "_custom_logger", "_episode_storage")
_FIELD_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
# an attribute path SB3 loads a .pth into (policy, actor.optimizer, pytorch_variables); no dunders
_PTH_NAME = re.compile(r"[A-Za-z][A-Za-z0-9_]*(?:\.[A-Za-z][A-Za-z0-9_]*)*\.pth")
_VARIABLE_NAME = re.compile(r"[A-Za-z][A-Za-z0-9_]*(?:\.[A-Za-z][A-Za-z0-9_]*)*")
# what torch.save's pickle of a state dict references: tensors, their storages, ordered dicts
_TENSOR_GLOBALS = {("collections", "OrderedDict"), ("torch._utils", "_rebuild_tensor_v2"),
                   ("torch._utils", "_rebuild_parameter"), ("torch", "Size"), ("torch", "device")}
_STORAGE_NAME = re.compile(r"(?:Untyped|Typed|Float|Double|Half|BFloat16|Long|Int|Short|Char|Byte|Bool)Storage")
_INT_TEXT = re.compile(r"[+-]?[0-9]{1,18}")


class UnsafeModelError(ValueError):
    """The zip holds something this loader will not rebuild without unpickling it."""


def load_sb3_zip(path: str, device: str = "cpu"):
    """Open an SB3 model zip (SAC, TD3, DDPG, PPO, A2C) with no unpickling; see the module docstring."""
    import stable_baselines3 as sb3

    checked = read_model_zip(path)
    data = checked.data
    algo = algorithm_of(data, path)
    cls = getattr(sb3, algo.upper())
    check_fields(data, cls, path)
    check_declared_sizes(data, path)
    custom = rebuild_serialized(data, path)
    try:
        return cls.load(io.BytesIO(checked.archive), device=device, custom_objects=custom)
    except (ValueError, KeyError, TypeError, AttributeError, IndexError, RuntimeError, zipfile.BadZipFile, EOFError,
            pickle.UnpicklingError) as exc:  # what a zip SB3 cannot build raises; device and memory errors pass
        reason = (str(exc).strip().splitlines() or [""])[0][:200]
        raise ValueError(f"{path}: Stable-Baselines3 could not build the model it holds ({type(exc).__name__}: "
                         f"{reason}); the zip is damaged or was saved by an incompatible SB3 version") from None


@dataclass
class ModelZip:
    """An SB3 zip after its checks: its ``data`` JSON, and an archive of exactly the checked entries."""

    data: dict
    archive: bytes


def read_model_zip(path: str) -> ModelZip:
    """Read an SB3 zip once, refusing what two zip readers could read differently (duplicate names),
    what could leave a folder if unpacked (``..``, absolute paths, symlinks) and anything too large;
    the ``data`` entry is parsed and every ``.pth`` entry checked. The archive handed back holds the
    parsed ``data`` and the checked ``.pth`` bytes only, so whoever loads it sees what was checked."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)  # a FIFO opened so does not block; it is refused below
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such file; pass an SB3 model zip") from None
    except OSError as exc:
        raise OSError(f"{path}: cannot be read ({exc.strerror}); pass an SB3 model zip") from None
    out = io.BytesIO()
    data = None
    try:
        with os.fdopen(fd, "rb") as f:
            if not stat.S_ISREG(os.fstat(f.fileno()).st_mode):
                raise ValueError(f"{path}: not a regular file; pass an SB3 model zip")
            with zipfile.ZipFile(f) as zf, zipfile.ZipFile(out, "w", zipfile.ZIP_STORED) as clean:
                infos = zf.infolist()
                if len(infos) > MAX_ENTRIES:
                    raise UnsafeModelError(f"{path}: {len(infos)} entries (limit {MAX_ENTRIES}); not an SB3 policy")
                total = sum(i.file_size for i in infos)
                if total > MAX_UNCOMPRESSED_BYTES:
                    raise UnsafeModelError(f"{path}: the zip would unpack to {total / 2**30:.1f} GiB "
                                           f"(limit {MAX_UNCOMPRESSED_BYTES / 2**30:.0f} GiB); not an SB3 policy")
                seen: set[str] = set()
                for info in infos:
                    _check_entry(info, path, seen)
                names = [i.filename for i in infos]
                if "data" not in names:
                    raise ValueError(f"{path} is not a Stable-Baselines3 model zip (no 'data' entry)")
                for info in infos:
                    if info.filename == "data":
                        if info.file_size > MAX_DATA_BYTES:
                            raise UnsafeModelError(f"{path}: its 'data' entry is {info.file_size / 2**20:.1f} MiB "
                                                   f"(limit {MAX_DATA_BYTES / 2**20:.0f} MiB); not an SB3 policy")
                        data = _parse_data(_read_entry(zf, info, path), path)
                        # written back from the parsed object: SB3 reads the very values checked here
                        clean.writestr("data", json.dumps(data))
                    elif info.filename.endswith(".pth"):
                        if not _PTH_NAME.fullmatch(info.filename):  # SB3 loads each into the attribute it names
                            raise UnsafeModelError(f"{path}: entry {info.filename!r} does not name an attribute of an "
                                                   "SB3 model (like policy.pth or actor.optimizer.pth); refused")
                        raw = _read_entry(zf, info, path)
                        check_tensor_archive(raw, f"{path}: entry {info.filename!r}")
                        clean.writestr(info.filename, raw)
    except zipfile.BadZipFile as exc:
        raise ValueError(f"{path} is not a Stable-Baselines3 model zip ({exc})") from None
    except OSError as exc:
        raise ValueError(f"{path}: cannot be read as a zip ({exc.strerror or exc}); pass an SB3 model zip") from None
    return ModelZip(data, out.getvalue())


def _check_entry(info: zipfile.ZipInfo, path: str, seen: set[str]) -> None:
    name = info.filename
    where = f"{path}: entry {name!r}"
    if name in seen:
        raise UnsafeModelError(f"{path}: two entries are named {name!r}; zip readers disagree on which one counts "
                               "(SB3 reads the last), so the zip has been tampered with and is refused")
    seen.add(name)
    parts = re.split(r"[/\\]", name)
    if name.startswith(("/", "\\")) or re.match(r"[A-Za-z]:", name):
        raise UnsafeModelError(f"{where} is an absolute path, which would be written outside any folder it is "
                               "unpacked into; not an SB3 zip, refused")
    if ".." in parts:
        raise UnsafeModelError(f"{where} climbs out of the folder it would be unpacked into ('..'); not an SB3 zip, "
                               "refused")
    if len(parts) > 1 or not name or name == ".":
        raise UnsafeModelError(f"{where}: SB3 writes flat entry names only; the zip was not written by SB3, refused")
    kind = stat.S_IFMT(info.external_attr >> 16)
    if kind == stat.S_IFLNK:
        raise UnsafeModelError(f"{where} is a symlink, which SB3 never writes (unpacked, it would point anywhere); "
                               "refused")
    if kind not in (0, stat.S_IFREG):
        raise UnsafeModelError(f"{where} is not a regular file (mode {oct(kind)}); not an SB3 zip, refused")
    if info.flag_bits & 0x1:
        raise ValueError(f"{where} is encrypted; SB3 zips are not, re-save the model without a password")


def _read_entry(zf: zipfile.ZipFile, info: zipfile.ZipInfo, path: str) -> bytes:
    try:
        return zf.read(info)  # zipfile stops at the declared size and checks the CRC
    except (zipfile.BadZipFile, zlib.error, EOFError, NotImplementedError, RuntimeError) as exc:
        raise ValueError(f"{path}: entry {info.filename!r} cannot be read ({exc}); the zip is damaged, re-save or "
                         "re-download it") from None


def _parse_data(raw: bytes, path: str) -> dict:
    check_json_depth(raw, f"{path}: its 'data' entry")
    try:
        data = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: its 'data' entry is not valid JSON ({exc})") from None
    except RecursionError:  # the depth count makes this unreachable for well-formed JSON; kept as a net
        raise ValueError(f"{path}: its 'data' entry is nested too deeply; not an SB3 policy") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: its 'data' entry is a JSON {type(data).__name__}, not an object; not an SB3 "
                         "policy")
    return data


def read_data_json(path: str) -> dict:
    """The ``data`` entry of an SB3 zip as a dict, after every check of :func:`read_model_zip`."""
    return read_model_zip(path).data


def check_tensor_archive(raw: bytes, where: str) -> None:
    """A ``.pth`` entry must be what ``torch.save`` writes: a zip with one ``data.pkl`` whose pickle
    references tensor types only (scanned, not run), then loadable with ``weights_only`` into tensors
    that are all finite. A legacy or plain pickle is refused."""
    import torch

    try:
        with zipfile.ZipFile(io.BytesIO(raw)) as inner:
            names = inner.namelist()
            if len(set(names)) != len(names):
                raise UnsafeModelError(f"{where}: its tensor archive has duplicate entry names; tampered with, "
                                       "refused")
            pkl = [n for n in names if n.endswith("/data.pkl") and n.count("/") == 1]
            if len(pkl) != 1 or len({n.split("/", 1)[0] for n in names if "/" in n}) != 1:
                raise ValueError(f"{where}: not the tensor archive torch.save writes (one data.pkl expected, "
                                 f"found {len(pkl)}); the zip is damaged")
            bad = inner.testzip()
            if bad is not None:
                raise ValueError(f"{where}: its record {bad!r} fails its checksum; the zip is damaged, re-save or "
                                 "re-download it")
            blob = inner.read(pkl[0])
    except zipfile.BadZipFile:
        raise ValueError(f"{where}: not a PyTorch tensor archive (SB3 writes each .pth with torch.save; this one is "
                         "a plain pickle or damaged); refused, nothing was unpickled") from None
    except (zlib.error, EOFError, NotImplementedError, RuntimeError) as exc:
        raise ValueError(f"{where}: its tensor archive cannot be read ({exc}); the zip is damaged") from None
    try:
        refs = pickle_globals(blob)
    except ValueError as exc:
        raise ValueError(f"{where}: its pickle is malformed ({exc}); the zip is damaged") from None
    for module, attr in refs:
        ok = (module, attr) in _TENSOR_GLOBALS or (module == "torch" and attr is not None and (
            _STORAGE_NAME.fullmatch(attr) or isinstance(getattr(torch, attr, None), torch.dtype)))
        if not ok:
            raise UnsafeModelError(f"{where}: its pickle references {module}.{attr}, which a tensor file never does; "
                                   "the zip has been tampered with and is refused (nothing was unpickled)")
    try:
        obj = torch.load(io.BytesIO(raw), map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError, TypeError) as exc:
        raise ValueError(f"{where}: its tensors cannot be read ({torch_load_reason(exc)}); the zip is damaged") from None
    if not isinstance(obj, dict):
        raise ValueError(f"{where}: holds a {type(obj).__name__}, not the dict of tensors SB3 writes; the zip is "
                         "damaged")
    if where.endswith("'pytorch_variables.pth'") or where.endswith("'tensors.pth'"):
        for key in obj:  # SB3 sets NAME.data on the model for each: an attribute path, nothing else
            if not (isinstance(key, str) and _VARIABLE_NAME.fullmatch(key)):
                raise UnsafeModelError(f"{where}: variable name {str(key)[:60]!r} is not an attribute of an SB3 "
                                       "model; tampered with, refused")
    bad_tensor = _nonfinite(obj, "")
    if bad_tensor is not None:
        raise ValueError(f"{where}: tensor {bad_tensor!r} holds non-finite values (NaN or inf); the policy is "
                         "corrupt or diverged in training, retrain or re-export it")


def _nonfinite(obj: Any, name: str) -> str | None:
    """The name of the first floating tensor in ``obj`` holding NaN or inf, or None."""
    import torch

    if isinstance(obj, torch.Tensor):
        return name if obj.is_floating_point() and not bool(torch.isfinite(obj).all()) else None
    items = obj.items() if isinstance(obj, dict) else enumerate(obj) if isinstance(obj, (list, tuple)) else ()
    for k, v in items:
        found = _nonfinite(v, f"{name}.{k}" if name else str(k))
        if found is not None:
            return found
    return None


def check_fields(data: dict, cls: type, path: str) -> None:
    """Refuse fields SB3 never saves: they would be set on the model as it is built."""
    for key in data:
        if key in _NEVER_SAVED:
            raise UnsafeModelError(f"{path}: field {key!r} is never saved by SB3 (from a zip it would steer the "
                                   "load); the zip has been tampered with and is refused")
        if not _FIELD_NAME.fullmatch(key) or key.startswith("__"):
            raise UnsafeModelError(f"{path}: field {key[:60]!r} is not an attribute name SB3 saves; refused")
        member = inspect.getattr_static(cls, key, None)
        if isinstance(member, (staticmethod, classmethod, property)) or inspect.isfunction(member):
            raise UnsafeModelError(f"{path}: field {key!r} would replace the model's method {key}; SB3 never saves "
                                   "one, the zip has been tampered with and is refused")


def check_declared_sizes(data: dict, path: str) -> None:
    """Bound every size the zip declares (space sizes, network widths and depth, buffer capacity)
    before SB3 allocates anything from it."""
    sizes = {}
    for key in ("observation_space", "action_space"):
        value = data.get(key)
        if not (isinstance(value, dict) and ":serialized:" in value):
            raise ValueError(f"{path}: no readable {key} (SB3 stores one in every zip); not an SB3 model zip")
        sizes[key] = _space_size(value, f"{path}: field {key!r}")
    obs, act = sizes["observation_space"], sizes["action_space"]
    kwargs = data.get("policy_kwargs") or {}
    where = f"{path}: field 'policy_kwargs'"
    if not isinstance(kwargs, dict):
        raise ValueError(f"{where} is a JSON {type(kwargs).__name__}, not an object; the zip is damaged")
    for layers in _layer_lists(kwargs.get("net_arch"), f"{where}['net_arch']"):
        dims = [obs + act, *layers, max(act, 1)]  # obs + act: a critic's input, the larger of the two
        params = sum((a + 1) * b for a, b in zip(dims[:-1], dims[1:]))
        if params > MAX_NETWORK_PARAMETERS:
            raise UnsafeModelError(f"{where}['net_arch']: {layers} on {obs} inputs declares a network of {params:,} "
                                   f"parameters (limit {MAX_NETWORK_PARAMETERS:,}); not a policy this loader builds")
    if "n_critics" in kwargs:
        _declared_int(kwargs["n_critics"], f"{where}['n_critics']", 1, MAX_CRITICS)
    fe = kwargs.get("features_extractor_kwargs") or {}
    if not isinstance(fe, dict):
        raise ValueError(f"{where}['features_extractor_kwargs'] is not an object; the zip is damaged")
    for k, v in fe.items():
        if k.endswith("_dim"):
            _declared_int(v, f"{where}['features_extractor_kwargs'][{k!r}]", 1, MAX_LAYER_WIDTH)
    n_envs = _declared_int(data.get("n_envs", 1), f"{path}: field 'n_envs'", 1, MAX_ENVS)
    for key in ("buffer_size", "n_steps"):  # a replay buffer's capacity, a rollout buffer's length
        if key in data:
            capacity = _declared_int(data[key], f"{path}: field {key!r}", 1, 2**62)
            size = capacity * n_envs * (2 * obs + act + 4) * 8  # observations twice, float64 at most
            if size > MAX_BUFFER_BYTES:
                raise UnsafeModelError(f"{path}: field {key!r} = {capacity:,} with {obs}-entry observations declares a "
                                       f"{size / 2**30:,.0f} GiB buffer (limit {MAX_BUFFER_BYTES / 2**30:.0f} GiB); "
                                       "not a policy this loader builds")


def _declared_int(value: Any, where: str, lo: int, hi: int) -> int:
    """An integer the zip declares (SB3 writes some as strings, e.g. a Discrete's n as '2'), in [lo, hi]."""
    if isinstance(value, str) and _INT_TEXT.fullmatch(value.strip()):
        value = int(value)
    if isinstance(value, bool) or not isinstance(value, int):
        raise UnsafeModelError(f"{where}: {str(value)[:40]!r} is not an integer; the zip is damaged")
    if not lo <= value <= hi:
        raise UnsafeModelError(f"{where} = {value:,} is outside [{lo:,}, {hi:,}]; not a policy this loader builds")
    return value


def _layer_lists(net_arch: Any, where: str) -> list[list[int]]:
    """Each network's hidden widths in a net_arch: [w, ...], {"pi": [...], "qf": [...]}, or SB3 < 1.8's
    [w, ..., {"pi": [...], "vf": [...]}]; every width and depth within its limit."""
    if net_arch is None:
        return []  # SB3's defaults
    if isinstance(net_arch, dict):
        shared, heads = [], [net_arch]
    elif isinstance(net_arch, list):
        shared = [w for w in net_arch if not isinstance(w, dict)]
        heads = [w for w in net_arch if isinstance(w, dict)]
    else:
        raise UnsafeModelError(f"{where}: {str(net_arch)[:60]!r} is not a list of layer widths")
    if len(heads) > 1 or any(len(h) > 8 for h in heads):
        raise UnsafeModelError(f"{where}: {str(net_arch)[:60]!r} is not a net_arch SB3 writes")
    lists = [shared + (v if isinstance(v, list) else [v]) for h in heads for v in h.values()] or [shared]
    for layers in lists:
        if len(layers) > MAX_LAYERS:
            raise UnsafeModelError(f"{where}: {len(layers)} hidden layers (limit {MAX_LAYERS}); not a policy this "
                                   "loader builds")
        for w in layers:
            if isinstance(w, bool) or not isinstance(w, int) or not 1 <= w <= MAX_LAYER_WIDTH:
                raise UnsafeModelError(f"{where}: layer width {repr(w)[:20]} is not an integer in "
                                       f"[1, {MAX_LAYER_WIDTH}]; not a policy this loader builds")
    return lists


def _space_size(value: dict, where: str) -> int:
    """The entries a stated Box holds, or a Discrete's n, within MAX_SPACE_ENTRIES."""
    kind = str(value.get(":type:", ""))
    if kind.endswith(".Discrete'>"):
        return _declared_int(value.get("n"), f"{where}: Discrete n", 1, MAX_SPACE_ENTRIES)
    if not kind.endswith(".Box'>"):
        raise UnsafeModelError(f"{where}: a pickled {kind or 'object'}; only Box and Discrete spaces are rebuilt")
    shape = value.get("_shape")
    if not (isinstance(shape, list) and len(shape) <= 8
            and all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape)):
        raise UnsafeModelError(f"{where}: Box shape {str(shape)[:60]} is not a list of at most 8 non-negative "
                               "integers")
    size = math.prod(shape)
    if not 1 <= size <= MAX_SPACE_ENTRIES:
        raise UnsafeModelError(f"{where}: Box of {size:,} entries (between 1 and {MAX_SPACE_ENTRIES:,}); not a policy "
                               "this loader builds")
    return size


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
        elif key in _TRAINING_STATE:  # SB3 starts each afresh when it is None (a reset env, empty episode logs)
            out[key] = None
        elif key == "action_noise" and str(value.get(":type:", "")).endswith(".NormalActionNoise'>"):
            out[key] = _normal_noise(value, data, where)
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

    size = _space_size(value, where)  # bounded before any array is built
    if str(value.get(":type:", "")).endswith(".Discrete'>"):
        start = _declared_int(value.get("start", 0), f"{where}: Discrete start", -2**62, 2**62)
        return gym.spaces.Discrete(size, start=start)
    shape = value["_shape"]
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


def _normal_noise(value: dict, data: dict, where: str):
    """TD3's and DDPG's usual exploration noise, from its stated mean and scale."""
    from stable_baselines3.common.noise import NormalActionNoise

    n = _space_size(data["action_space"], f"{where}: action space")
    mu, sigma = (_bounds(value.get(k), n, [n], where, k) for k in ("_mu", "_sigma"))
    if not (np.isfinite(mu).all() and np.isfinite(sigma).all() and (sigma >= 0).all()):
        raise UnsafeModelError(f"{where}: noise mean and scale must be finite, the scale non-negative")
    dtype = {"<class 'numpy.float64'>": np.float64, "<class 'numpy.float16'>": np.float16}.get(
        str(value.get("_dtype")), np.float32)
    return NormalActionNoise(mu, sigma, dtype=dtype)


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
