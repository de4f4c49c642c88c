"""Gymnasium construction and registration of the ODRL worlds.

Minimal first version: the four source worlds. Target worlds are added by the XML shift engine.
"""

from __future__ import annotations

import os

import gymnasium

ROBOTS = ("HalfCheetah", "Hopper", "Walker2d", "Ant")
MAX_EPISODE_STEPS = 1000

_ASSETS = os.path.join(os.path.dirname(gymnasium.__file__), "envs", "mujoco", "assets")

# The gymnasium v5 class and the kwargs that reproduce ODRL's / D4RL's source world.
SOURCE_ENTRY_POINTS = {
    "HalfCheetah": "gymnasium.envs.mujoco.half_cheetah_v5:HalfCheetahEnv",
    "Hopper": "gymnasium.envs.mujoco.hopper_v5:HopperEnv",
    "Walker2d": "gymnasium.envs.mujoco.walker2d_v5:Walker2dEnv",
    "Ant": "gymnasium.envs.mujoco.ant_v5:AntEnv",
}
SOURCE_KWARGS = {
    "HalfCheetah": {},
    "Hopper": {},
    # Walker2d-v5's default walker2d_v5.xml changes the right foot's friction; ODRL used walker2d.xml.
    "Walker2d": {"xml_file": os.path.join(_ASSETS, "walker2d.xml")},
    # ODRL's Ant-v3 never computed contact forces: no contact cost, 27 live observation dims.
    "Ant": {"include_cfrc_ext_in_observation": False, "contact_cost_weight": 0.0},
}


def _register_sources() -> None:
    for robot in ROBOTS:
        env_id = f"{robot}-source"
        if env_id in gymnasium.registry:
            continue
        gymnasium.register(
            id=env_id,
            entry_point=SOURCE_ENTRY_POINTS[robot],
            max_episode_steps=MAX_EPISODE_STEPS,
            kwargs=dict(SOURCE_KWARGS[robot]),
        )


_register_sources()
