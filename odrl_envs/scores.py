"""Reference returns and normalized scores (ODRL's table for targets, D4RL's for sources)."""

from __future__ import annotations

import json
import os
from functools import lru_cache

import numpy as np

from odrl_envs.tasks import resolve_task_id


@lru_cache(maxsize=1)
def reference_scores() -> dict[str, tuple[float, float]]:
    """Canonical task id -> (reference min return, reference max return)."""
    path = os.path.join(os.path.dirname(__file__), "reference_scores.json")
    with open(path, encoding="utf-8") as f:
        table = json.load(f)["scores"]
    return {task: (float(v["min"]), float(v["max"])) for task, v in table.items()}


def _canonical(task: str) -> str:
    return resolve_task_id(task)


def normalized_score(task: str, episode_return):
    """100 * (J - min) / (max - min) with the task's reference returns.

    `task` may be a canonical id (`HalfCheetah-gravity-0.5`) or ODRL's spelling
    (`halfcheetah-gravity-0.5`). `episode_return` may be a scalar or an array; the result has
    the same shape (a Python float for a scalar).

    Raises:
        odrl_envs.UnknownTaskError (a KeyError and a ValueError): `task` is not a task id; the
            message lists the closest valid ids.
    """
    table = reference_scores()
    key = _canonical(task)
    if key not in table:
        raise KeyError(
            f"task {task!r} has no reference score; tasks with one: {', '.join(sorted(table))}"
        )
    lo, hi = table[key]
    score = 100.0 * (np.asarray(episode_return, dtype=np.float64) - lo) / (hi - lo)
    return float(score) if score.ndim == 0 else score
