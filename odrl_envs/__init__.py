"""The ODRL off-dynamics MuJoCo worlds for gymnasium, and the datasets of the field.

``import odrl_envs`` registers every task id with gymnasium::

    import gymnasium, odrl_envs
    env = gymnasium.make("HalfCheetah-gravity-0.5")
    env = odrl_envs.make("hopper-kinematic-legjnt-easy")        # ODRL's spelling
    env = odrl_envs.make_shifted("Walker2d", gravity=0.75, friction=2.0)
    odrl_envs.normalized_score("HalfCheetah-gravity-0.5", 4500.0)
    [t.id for t in odrl_envs.tasks(robot="Ant", kind="morph")]
"""

__version__ = "0.1.0"

from odrl_envs import tasks  # callable module: odrl_envs.tasks(robot=None, kind=None) -> [TaskSpec]
from odrl_envs.envs import ROBOTS, AntODRLObservation, make, make_shifted  # noqa: E402  (importing envs registers every id with gymnasium)
from odrl_envs.scores import normalized_score, reference_scores  # noqa: E402
from odrl_envs.tasks import Shift, TaskSpec, UnknownTaskError, get_task, make_shift, resolve_task_id, task_ids  # noqa: E402

__all__ = [
    "ROBOTS",
    "AntODRLObservation",
    "Shift",
    "TaskSpec",
    "UnknownTaskError",
    "get_task",
    "make",
    "make_shift",
    "make_shifted",
    "normalized_score",
    "reference_scores",
    "resolve_task_id",
    "task_ids",
    "tasks",
]
