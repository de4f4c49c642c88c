"""Aggregate scores across tasks as the field reports them (Agarwal et al., 2021, "Deep RL at the
edge of the statistical precipice"): the interquartile mean (IQM) and the mean of run scores over
tasks, with 95% stratified-bootstrap confidence intervals (runs resampled with replacement within
each task, the statistic recomputed, the 2.5th and 97.5th percentiles taken).

Scores are a list per task of one number per run (training seed); tasks may hold different numbers
of runs, and every task weighs the same (each run of a task with n runs weighs 1/n of it; with
equal runs per task this is rliable's run x task matrix). With one run per task the interval has no
width: the bootstrap cannot see seed noise.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np


def _weighted(scores: Sequence[float] | np.ndarray, weights: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    x = np.asarray(scores, dtype=np.float64).ravel()
    if x.size == 0:
        raise ValueError("no scores")
    w = np.full(x.size, 1.0 / x.size) if weights is None else np.asarray(weights, dtype=np.float64).ravel()
    return x, w / w.sum()


def iqm(scores: np.ndarray, weights: np.ndarray | None = None) -> float:
    """Interquartile mean: the mean of the middle 50% of the scores' (weighted) mass, the scores
    that straddle the 25% and 75% points counted by their share inside. Equal weights and a
    multiple of 4 scores give scipy.stats.trim_mean(x, 0.25)."""
    x, w = _weighted(scores, weights)
    order = np.argsort(x, kind="stable")
    x, w = x[order], w[order]
    hi = np.cumsum(w)
    lo = hi - w
    inside = np.clip(np.minimum(hi, 0.75) - np.maximum(lo, 0.25), 0.0, None)
    return float((inside * x).sum() / inside.sum())


def mean(scores: np.ndarray, weights: np.ndarray | None = None) -> float:
    x, w = _weighted(scores, weights)
    return float((w * x).sum())


STATISTICS: dict[str, Callable[..., float]] = {"IQM": iqm, "mean": mean}


def _pooled(tasks: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """All runs of all tasks and their weights: every task weighs the same, whatever its runs."""
    scores = np.concatenate(tasks)
    weights = np.concatenate([np.full(t.size, 1.0 / (len(tasks) * t.size)) for t in tasks])
    return scores, weights


def stratified_bootstrap_ci(per_task: Sequence[Sequence[float]], statistic: Callable[..., float],
                            reps: int = 2000, confidence: float = 0.95, seed: int = 0) -> tuple[float, float, float]:
    """(point estimate, low, high): ``statistic`` over the runs of all tasks, each task weighing the
    same (a task with more seeds does not count more), and its percentile interval over ``reps``
    bootstrap samples that resample each task's runs with replacement."""
    tasks = [np.asarray(t, dtype=np.float64) for t in per_task]
    if not tasks or any(t.size == 0 for t in tasks):
        raise ValueError("stratified_bootstrap_ci: every task needs at least one run score")
    point = statistic(*_pooled(tasks))
    rng = np.random.default_rng(seed)
    draws = np.empty(reps)
    for i in range(reps):
        draws[i] = statistic(*_pooled([t[rng.integers(0, t.size, t.size)] for t in tasks]))
    alpha = (1.0 - confidence) / 2.0
    low, high = np.quantile(draws, [alpha, 1.0 - alpha])
    return point, float(low), float(high)


def aggregate_scores(per_method: dict[str, Sequence[Sequence[float]]], reps: int = 2000,
                     seed: int = 0) -> dict[str, dict[str, tuple[float, float, float]]]:
    """method -> {"IQM": (point, low, high), "mean": (...)} over the tasks given for each method."""
    return {m: {name: stratified_bootstrap_ci(tasks, fn, reps=reps, seed=seed) for name, fn in STATISTICS.items()}
            for m, tasks in per_method.items()}
