"""Range, type and enum checks of config fields, run when a config is built.

Every config dataclass calls :func:`check_fields` in its ``__post_init__``, so a bad value is
refused wherever the config comes from (a preset, ``--set``, a ``run.json`` or a ``prior.json``
read back) before any work or allocation, with the field and the valid range named. The upper
bounds are sanity limits far above any published setting: they exist so that a crafted or mistyped
file cannot make a loader allocate gigabytes.
"""

from __future__ import annotations

import dataclasses
import errno
import math
from collections.abc import Callable
from typing import Any

from odrl_envs.argtypes import cli_int  # noqa: F401  (re-exported for train.py / evaluate.py)
from odrl_envs.atomic import DiskFullError

Rule = Callable[[Any], "str | None"]  # the problem with a value, or None


def integer(lo: int, hi: int) -> Rule:
    def rule(v):
        if isinstance(v, bool) or not isinstance(v, int):
            return f"must be an integer in [{lo}, {hi}], got {v!r}"
        return None if lo <= v <= hi else f"must be in [{lo}, {hi}], got {v}"
    return rule


def number(lo: float = -math.inf, hi: float = math.inf, lo_open: bool = False, hi_open: bool = False) -> Rule:
    """A finite real number in the interval (open at a side when asked)."""
    def rule(v):
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            return f"must be a number, got {v!r}"
        if not math.isfinite(v):
            return f"must be finite, got {v}"
        below = v <= lo if lo_open else v < lo
        above = v >= hi if hi_open else v > hi
        if below or above:
            return f"must be in {'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}, got {v:g}"
        return None
    return rule


def one_of(*choices: Any) -> Rule:
    def rule(v):
        return None if v in choices else f"must be one of {', '.join(map(repr, choices))}, got {v!r}"
    return rule


def boolean(v: Any) -> str | None:
    return None if isinstance(v, bool) else f"must be true or false, got {v!r}"


def optional(inner: Rule) -> Rule:
    def rule(v):
        return None if v is None else inner(v)
    return rule


def int_tuple(lo: int, hi: int, min_len: int = 1, max_len: int = 8) -> Rule:
    item = integer(lo, hi)

    def rule(v):
        if not isinstance(v, (tuple, list)) or not min_len <= len(v) <= max_len:
            return f"must be a list of {min_len}-{max_len} integers in [{lo}, {hi}], got {v!r}"
        return next((f"entry {i} {p}" for i, x in enumerate(v) if (p := item(x))), None)
    return rule


def number_tuple(n: int, lo: float, hi: float, hi_open: bool = False) -> Rule:
    item = number(lo, hi, hi_open=hi_open)

    def rule(v):
        if not isinstance(v, (tuple, list)) or len(v) != n:
            return f"must be a list of {n} numbers, got {v!r}"
        return next((f"entry {i} {p}" for i, x in enumerate(v) if (p := item(x))), None)
    return rule


STEPS = integer(1, 100_000_000)
INTERVAL = integer(1, 100_000_000)
SEED = integer(0, 2**63 - 1)
DTYPE = one_of("float32", "bfloat16")


def check_fields(obj: Any, rules: dict[str, Rule]) -> None:
    """Raise ValueError naming every field of ``obj`` that breaks its rule. Float fields without a
    rule must still be finite (None allowed where the field's default is None)."""
    name = type(obj).__name__
    problems = []
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        rule = rules.get(f.name)
        if rule is None and isinstance(v, float) and not math.isfinite(v):
            problems.append(f"{f.name} must be finite, got {v}")
        elif rule is not None and (p := rule(v)):
            problems.append(f"{f.name} {p}")
    if problems:
        raise ValueError(f"{name}: " + "; ".join(problems))


def cli_error_line(exc: BaseException) -> str:
    """The one line a CLI prints for an error: a disk-full one names the file, a KeyError its message."""
    if isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT) and not isinstance(exc, DiskFullError):
        return f"no space left on device: {exc.filename or '(the disk being written)'}; free some space and rerun"
    return exc.args[0] if isinstance(exc, KeyError) and exc.args else str(exc)
