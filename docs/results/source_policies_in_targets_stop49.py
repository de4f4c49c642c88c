"""The shipped source policy of a robot in each of its target worlds: the ODRL-normalized score of
8,000 sampled-action transitions (8 envs, seed 0), the figures of
docs/results/source_policies_in_targets_stop49.txt.

    python docs/results/source_policies_in_targets_stop49.py Hopper   # one robot; 20 worlds, about a minute
"""

import sys

import gymnasium
import torch

from odrl_envs.datasets.behaviour import load_behaviour_policy
from odrl_envs.datasets.collection import BatchedActor, _return_metadata, rollout
from odrl_envs.tasks import task_ids

torch.set_num_threads(1)
robot = sys.argv[1]
for task in sorted(t for t in task_ids(include_sources=False) if t.startswith(robot + "-")):
    model, _ = load_behaviour_policy(robot, env=gymnasium.make(task))
    arrays, stats = rollout(BatchedActor(model, seed=0), task, 8000, n_envs=8, seed=0, progress=False)
    meta = _return_metadata(task, arrays, stats)
    print(f"{task:40s} {meta['normalized_score']:7.1f}  return {meta['return_mean']:8.1f}", flush=True)
