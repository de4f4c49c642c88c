"""A planner's sampler calls split across processes: each of P single-thread processes samples a
contiguous share of the rows (envs x candidates).

Processes synchronise once per decision, threads at the end of every kernel. Planners default
to one process: process shards are no faster than threads on small machines (docs/performance.md);
the option stays for machines where threads scale worse.

Every process draws the noise of the whole call from a copy of the caller's generator and keeps
its own rows (``GuidedSampler.sample(shard=...)``), so the shards make up the samples of one
unsharded call, to the rounding of matmuls at another batch size, and the caller's generator
advances as it would without shards. A worker that cannot start or dies is reported once with a
warning and the calls run in the calling process: a run is never lost to it.
"""

from __future__ import annotations

import json
import os
import shutil
import struct
import subprocess
import sys
import tempfile
import warnings
from typing import Any, BinaryIO

import numpy as np
import torch

from cedge_agent.sampling.sampler import GuidedSampler, SampleOutput

_DTYPES = {"float32": np.float32, "uint8": np.uint8}
MAX_HEADER_BYTES = 1 << 16


def send_message(f: BinaryIO, header: dict, arrays: list[np.ndarray] = ()) -> None:
    """One message: a length-prefixed JSON header naming each array's dtype and shape, then their
    bytes (no pickle: a worker and its caller exchange only numbers)."""
    arrays = [np.ascontiguousarray(a) for a in arrays]
    head = json.dumps({**header, "arrays": [[str(a.dtype), list(a.shape)] for a in arrays]}).encode()
    f.write(struct.pack("<Q", len(head)) + head)
    for a in arrays:
        f.write(a.tobytes())
    f.flush()


def _read_exact(f: BinaryIO, n: int) -> bytes:
    data = f.read(n)
    if data is None or len(data) != n:
        raise EOFError("the other process closed the pipe")
    return data


def receive_message(f: BinaryIO) -> tuple[dict, list[np.ndarray]]:
    """The header and arrays of one :func:`send_message`."""
    (n,) = struct.unpack("<Q", _read_exact(f, 8))
    if n > MAX_HEADER_BYTES:  # a header is a few hundred bytes: the stream is out of step
        raise ValueError(f"shard message: a header of {n} bytes; the stream between the processes is corrupt")
    header = json.loads(_read_exact(f, n))
    arrays = []
    for dtype, shape in header.pop("arrays"):
        if dtype not in _DTYPES:
            raise ValueError(f"shard message: unexpected array dtype {dtype!r}")
        dt = np.dtype(_DTYPES[dtype])
        count = int(np.prod(shape, dtype=np.int64))
        arrays.append(np.frombuffer(_read_exact(f, count * dt.itemsize), dtype=dt).reshape(shape).copy())
    return header, arrays


def split_rows(total: int, parts: int) -> list[tuple[int, int]]:
    """Contiguous (start, stop) rows of ``parts`` nearly equal shares of ``total`` (earlier shares larger)."""
    base, extra = divmod(total, parts)
    bounds, start = [], 0
    for i in range(parts):
        stop = start + base + (i < extra)
        bounds.append((start, stop))
        start = stop
    return bounds


class ShardedSampling:
    """Samples a planner's calls on the calling process and ``processes - 1`` worker processes.

    Args:
        planner: the CEDGEPlanner whose sampler's calls are split (saved once to a temporary
            directory that the workers load, through the planner's own validated loader).
        processes: P >= 2; every process runs one thread.
        flush_denormal: the workers' ``torch.set_flush_denormal`` (torch has no getter to copy the
            caller's; train.py and evaluate.py set it, as trained weights hold denormal floats).
    """

    def __init__(self, planner: Any, processes: int, flush_denormal: bool = True) -> None:
        if int(processes) < 2:
            raise ValueError(f"ShardedSampling needs processes >= 2, got {processes}; sample in-process instead")
        if planner.device.type != "cpu":
            raise ValueError(f"process shards are for CPU planners; this planner runs on {planner.device}")
        self.processes = int(processes)
        self.sampler: GuidedSampler = planner.sampler
        self.failed = False  # set when a worker failed: every later call samples in-process
        self.started = False  # whether every worker has said it is ready
        self._workers: list[subprocess.Popen] = []
        self._dir: str | None = tempfile.mkdtemp(prefix="cedge-shards-")
        try:
            planner.save(self._dir)
            # a fresh interpreter (not multiprocessing's spawn, which re-runs the caller's main module)
            cmd = [sys.executable, "-m", "cedge_agent.sampling.shard_worker", self._dir, "1" if flush_denormal else "0"]
            env = {**os.environ, "OMP_NUM_THREADS": "1"}
            for _ in range(self.processes - 1):
                self._workers.append(subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env))
        except Exception as exc:
            self._fail(f"could not start its worker processes ({type(exc).__name__}: {exc})")

    def _fail(self, why: str) -> None:
        if not self.failed:
            warnings.warn(f"ShardedSampling: {why}; sampling in the calling process from now on",
                          RuntimeWarning, stacklevel=3)
        self.failed = True
        self.close()

    @staticmethod
    def _receive(proc: subprocess.Popen) -> tuple[dict, list[np.ndarray]]:
        try:
            return receive_message(proc.stdout)
        except (EOFError, OSError, ValueError) as exc:
            code = proc.poll()
            return {"kind": "error", "why": f"lost the worker ({type(exc).__name__}; exit code {code})"}, []

    def _alone(self, first_obs: torch.Tensor, generator: torch.Generator) -> SampleOutput:
        return self.sampler.sample(first_obs=first_obs, generator=generator)

    def sample(self, first_obs: torch.Tensor, generator: torch.Generator) -> SampleOutput:
        """The sampler's call on (N, obs_dim) normalized first states, split over the processes
        (this one samples the first share)."""
        n = first_obs.shape[0]
        if self.failed or n < self.processes:
            return self._alone(first_obs, generator)
        if not self.started:
            for proc in self._workers:
                header, _ = self._receive(proc)
                if header.get("kind") != "ready":
                    self._fail(f"a worker failed to load the planner ({header.get('why')})")
                    return self._alone(first_obs, generator)
            self.started = True
        bounds = split_rows(n, self.processes)
        state = generator.get_state()
        first = first_obs.detach().cpu().float().numpy()
        try:
            for (lo, hi), proc in zip(bounds[1:], self._workers):
                send_message(proc.stdin, {"lo": lo, "total": n}, [first[lo:hi], state.numpy()])
        except (OSError, ValueError) as exc:
            self._fail(f"could not reach a worker ({type(exc).__name__}: {exc})")
            return self._alone(first_obs, generator)
        lo, hi = bounds[0]
        own = self.sampler.sample(first_obs=first_obs[lo:hi], generator=generator, shard=(lo, n)).trajectories
        parts = [own]
        for (lo, hi), proc in zip(bounds[1:], self._workers):
            header, arrays = self._receive(proc)
            if header.get("kind") != "ok" or not arrays or arrays[0].shape[0] != hi - lo:
                self._fail(f"a worker failed ({header.get('why', 'a reply of the wrong size')})")
                generator.set_state(state)  # this call's noise is drawn again from its start
                return self._alone(first_obs, generator)
            parts.append(torch.from_numpy(arrays[0]).to(own.device))
        return SampleOutput(torch.cat(parts))

    def close(self) -> None:
        """Stop the workers and remove the temporary planner copy (also at garbage collection)."""
        for proc in getattr(self, "_workers", []):
            try:
                proc.stdin.close()  # the worker's loop ends at end of input
                proc.wait(timeout=10)
            except (OSError, ValueError, subprocess.TimeoutExpired):
                proc.kill()
                proc.wait()
            if proc.stdout is not None:
                proc.stdout.close()
        self._workers = []
        if getattr(self, "_dir", None):
            shutil.rmtree(self._dir, ignore_errors=True)
            self._dir = None

    def __del__(self) -> None:
        self.close()
