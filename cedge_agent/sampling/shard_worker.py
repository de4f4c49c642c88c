"""A sampling shard's process: ``python -m cedge_agent.sampling.shard_worker PLANNER_DIR FLUSH``,
started by :class:`cedge_agent.sampling.shards.ShardedSampling`."""

from __future__ import annotations

import os
import sys

import torch

from cedge_agent.runtime.memory import keep_freed_memory
from cedge_agent.sampling.planner import CEDGEPlanner
from cedge_agent.sampling.shards import receive_message, send_message


def worker_main(planner_dir: str, flush_denormal: bool) -> None:
    """A worker process (``python -m cedge_agent.sampling.shard_worker DIR``): load the planner once, then answer
    sample requests on stdin / stdout until stdin closes."""
    out = os.fdopen(os.dup(1), "wb")  # messages only: anything else printed goes to stderr
    os.dup2(2, 1)
    inp = os.fdopen(os.dup(0), "rb")
    torch.set_num_threads(1)
    torch.set_flush_denormal(flush_denormal)
    keep_freed_memory()
    try:
        sampler = CEDGEPlanner.load(planner_dir).sampler
    except Exception as exc:  # reported to the caller, which then samples alone
        send_message(out, {"kind": "error", "why": f"{type(exc).__name__}: {exc}"})
        return
    send_message(out, {"kind": "ready"})
    while True:
        try:
            header, (first, state) = receive_message(inp)
        except EOFError:
            return
        try:
            gen = torch.Generator(device=sampler.device)
            gen.set_state(torch.from_numpy(state))
            traj = sampler.sample(first_obs=torch.from_numpy(first), generator=gen,
                                  shard=(int(header["lo"]), int(header["total"]))).trajectories
            send_message(out, {"kind": "ok"}, [traj.cpu().float().numpy()])
        except Exception as exc:
            send_message(out, {"kind": "error", "why": f"{type(exc).__name__}: {exc}"})


if __name__ == "__main__":
    worker_main(sys.argv[1], sys.argv[2] == "1")
