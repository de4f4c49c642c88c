"""The ODRL off-dynamics MuJoCo worlds for gymnasium, and the datasets of the field."""

__version__ = "0.1.0"

from odrl_envs import envs as _envs  # noqa: F401  (registers every task id with gymnasium)
