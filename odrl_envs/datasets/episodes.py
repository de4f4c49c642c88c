"""Split a D4RL-layout transition dataset into episodes."""

from __future__ import annotations

from collections.abc import Iterator, Mapping

import numpy as np

TRANSITION_KEYS = ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")


def episode_bounds(terminals: np.ndarray, timeouts: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) index pairs of the episodes; an episode ends at a terminal or a timeout.

    Transitions after the last end flag form a final, unfinished episode (as in a dataset cut at
    a transition budget).
    """
    ends = np.flatnonzero(np.asarray(terminals, bool) | np.asarray(timeouts, bool))
    bounds, start = [], 0
    for end in ends:
        bounds.append((start, int(end) + 1))
        start = int(end) + 1
    if start < len(terminals):
        bounds.append((start, len(terminals)))
    return bounds


def iter_episodes(data: Mapping[str, np.ndarray]) -> Iterator[dict[str, np.ndarray]]:
    """Yield each episode as a dict of the dataset's per-transition arrays, sliced to it.

    `data` must hold `terminals` and `timeouts`; every other key of length N is sliced too.
    """
    terminals = np.asarray(data["terminals"])
    n = len(terminals)
    keys = [k for k, v in data.items() if hasattr(v, "__len__") and len(v) == n]
    for start, stop in episode_bounds(terminals, data["timeouts"]):
        yield {k: np.asarray(data[k][start:stop]) for k in keys}


def split_episodes(data: Mapping[str, np.ndarray], holdout_fraction: float) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """(kept, held out): whole episodes, the last ones held out, about ``holdout_fraction`` of the
    transitions and at least one episode on each side (a validation split that shares no episode)."""
    if not 0.0 < holdout_fraction < 1.0:
        raise ValueError(f"holdout_fraction must lie in (0, 1), got {holdout_fraction}")
    bounds = episode_bounds(data["terminals"], data["timeouts"])
    if len(bounds) < 2:
        raise ValueError(f"cannot hold out whole episodes: the dataset has {len(bounds)} episode(s); need 2 or more")
    n = bounds[-1][1]
    cut = next((lo for lo, _ in bounds[1:] if lo >= n * (1.0 - holdout_fraction)), bounds[-1][0])
    keys = [k for k in TRANSITION_KEYS if k in data]
    return ({k: np.asarray(data[k])[:cut] for k in keys}, {k: np.asarray(data[k])[cut:n] for k in keys})
