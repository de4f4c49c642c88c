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
