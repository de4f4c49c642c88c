"""Thread counts that follow the machine's load, for short repeated compute bursts (planner decisions).

On a machine whose cores are shared with other busy processes, an intra-op thread pool as wide as
the machine stalls: each parallel region waits for the thread that the scheduler parked behind the
other process, so one thread fewer per busy core runs faster than the full pool.

:class:`LoadAwareThreads` measures, during each burst, how many cores OTHER processes kept busy
(Linux ``/proc/stat`` minus this process's own CPU time) and runs the next burst on the caller's
thread count less those cores (never below one); before the first burst it measures for 0.2 s
while sleeping, so a first burst does not start on every core beside a busy process. Elsewhere
(no ``/proc/stat``) it keeps the caller's count. The caller's setting is restored after every burst.
"""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Iterator

import torch

_PROC_STAT = "/proc/stat"


def _busy_cpu_seconds(path: str = _PROC_STAT) -> float | None:
    """Machine-wide busy CPU seconds so far (all cores; everything but idle and iowait), or None."""
    try:
        with open(path, encoding="ascii") as f:
            fields = f.readline().split()
        if not fields or fields[0] != "cpu":
            return None
        ticks = [int(v) for v in fields[1:9]]  # user nice system idle iowait irq softirq steal
    except (OSError, ValueError):
        return None
    return (sum(ticks) - ticks[3] - ticks[4]) / os.sysconf("SC_CLK_TCK")


def _own_cpu_seconds() -> float:
    t = os.times()
    return t.user + t.system


class LoadAwareThreads:
    """Context for one compute burst: ``with threads.burst(): ...``.

    Args:
        min_burst_s: bursts shorter than this are not measured (the kernel's tick counters are too
            coarse for them); the earlier estimate stands.
        cores: cores of this machine (default: the ones this process may run on).
        enabled: False keeps the caller's thread count for every burst.
        probe_first: measure the load for 0.2 s before the first burst (:meth:`probe`).
    """

    def __init__(self, min_burst_s: float = 0.05, cores: int | None = None, enabled: bool = True,
                 probe_first: bool = True) -> None:
        # enabled=False: every burst runs on the caller's count (bitwise-repeatable numerics: a
        # matmul or reduction may round differently on another thread count)
        self.enabled = bool(enabled)
        self.min_burst_s = float(min_burst_s)
        if cores is None:
            cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        self.cores = int(cores)
        # cores other processes kept busy during recent bursts (see record)
        self.others_busy = 0.0
        self._probed = not probe_first  # whether the first burst's probe ran (or is not wanted)

    def record(self, others_busy: float) -> None:
        """Take one burst's measurement of the cores other processes kept busy.

        A rise is taken at once (one burst on every core beside a busy process costs several
        normal ones), a fall at half weight (one short burst's tick counts are coarse)."""
        m = max(0.0, float(others_busy))
        self.others_busy = m if m > self.others_busy else 0.5 * (self.others_busy + m)

    def choose(self, ceiling: int) -> int:
        """Threads for the next burst under the caller's ``ceiling``."""
        if not self.enabled:
            return int(ceiling)
        # a core counts as taken from 0.35 busy: one busy process beside a burst on all c cores
        # gets only about c / (c + 1) of a core (0.67 on 2 cores), so the measured share understates it
        free = self.cores - int(self.others_busy + 0.65)
        return max(1, min(int(ceiling), free))

    @contextlib.contextmanager
    def _measured(self, min_s: float) -> Iterator[None]:
        """Record the cores other processes kept busy during the block, if it lasted ``min_s`` or more."""
        busy0, own0, t0 = _busy_cpu_seconds(), _own_cpu_seconds(), time.perf_counter()
        try:
            yield
        finally:
            busy1, wall = _busy_cpu_seconds(), time.perf_counter() - t0
            if busy0 is not None and busy1 is not None and wall >= min_s:
                self.record(((busy1 - busy0) - (_own_cpu_seconds() - own0)) / wall)

    def probe(self, seconds: float = 0.2) -> None:
        """Measure other processes' load while this one sleeps ``seconds`` (the first burst does it:
        a first burst on every core beside a busy process can take ten times its normal length)."""
        self._probed = True
        if _busy_cpu_seconds() is not None:
            with self._measured(0.0):
                time.sleep(seconds)

    @contextlib.contextmanager
    def burst(self, measure: bool = True) -> Iterator[int]:
        """Run the burst on ``choose()`` of the caller's thread count; ``measure=False``: do not take
        this burst's load measurement (one whose own helper processes ran, such as compilation)."""
        if self.enabled and not self._probed and self.cores > 1:
            self.probe()
        current = torch.get_num_threads()
        n = self.choose(current)
        if n != current:
            torch.set_num_threads(n)
        try:
            with self._measured(self.min_burst_s) if measure else contextlib.nullcontext():
                yield n
        finally:
            if n != current:
                torch.set_num_threads(current)
