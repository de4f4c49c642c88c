"""Ground truth for generated data: what the true simulator of a task does from an observation.

An observation of these robots is the full MuJoCo state except the horizontal position of the
root (x; x and y for Ant), which the dynamics do not depend on (the floor is an infinite plane).
So ``(obs, action) -> next obs`` is a function, evaluated here by setting qpos/qvel from the
observation (the left-out position = 0) and calling ``mujoco.mj_step`` ``frame_skip`` times on one
reused MjModel/MjData, exactly as the gymnasium v5 env's ``step`` does.

Exceptions, reported per transition as ``exact = False``:

* Hopper and Walker2d clip qvel to [-10, 10] in the observation, so an observation with a
  velocity at +-10 does not say the true velocity.

The solver's warm start (the previous step's accelerations) is not in the observation either;
it changes results only at the constraint solver's tolerance (measured: <= 1e-9 on HalfCheetah
and Ant trajectories, see tests/odrl_envs/test_envs_dynamics.py).

Example::

    dyn = TrueDynamics("HalfCheetah-gravity-0.5")
    nxt, exact = dyn.next_observations(obs, actions)          # (N, 17), (N,)
    err = dyn.transition_errors(obs, actions, generated_next)  # per-transition errors
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from odrl_envs.envs import ANT_ODRL_OBS_DIM, OBS_DIMS, build_env
from odrl_envs.tasks import Shift, check_robot, get_task

#: Robots whose observation clips qvel, and the bound.
VELOCITY_CLIP = {"Hopper": 10.0, "Walker2d": 10.0}
#: How many leading qpos entries the observation leaves out.
_SKIPPED_QPOS = {"HalfCheetah": 1, "Hopper": 1, "Walker2d": 1, "Ant": 2}


@dataclass(frozen=True)
class TransitionErrors:
    """Per-transition disagreement of a given next observation with the true simulator.

    Attributes:
        max_abs: (N,) largest absolute difference over the observation dims.
        rmse: (N,) root mean squared difference over the observation dims.
        exact: (N,) False where the true next observation is not exactly known (clipped input).
        true_next_obs: (N, obs_dim) the simulator's next observations.
    """

    max_abs: np.ndarray
    rmse: np.ndarray
    exact: np.ndarray
    true_next_obs: np.ndarray


class TrueDynamics:
    """The true simulator of one task (or any robot + Shift), batched over transitions.

    Args:
        task: a task id (canonical or ODRL spelling), or a robot name when `shift` is given.
        shift: optional Shift for a world outside the catalogue (with `task` = the robot).
    """

    def __init__(self, task: str, shift: Shift | None = None):
        if shift is None:
            spec = get_task(task)
            robot, shift = spec.robot, spec.shift
        else:
            robot = check_robot(task)
        env = build_env(robot, shift)  # the env's own compiled model and frame_skip
        self.robot = robot
        self.shift = shift
        self.model: mujoco.MjModel = env.unwrapped.model
        self.frame_skip: int = int(env.unwrapped.frame_skip)
        env.close()
        self.data = mujoco.MjData(self.model)
        self.nq, self.nv, self.nu = self.model.nq, self.model.nv, self.model.nu
        self._skip = _SKIPPED_QPOS[robot]
        self.obs_dim = OBS_DIMS[robot]
        self._clip = VELOCITY_CLIP.get(robot)

    # -- validation ----------------------------------------------------------------------

    def _check(self, name: str, x, width: tuple[int, ...]) -> np.ndarray:
        a = np.asarray(x, dtype=np.float64)
        if a.ndim == 1:
            a = a[None]
        if a.ndim != 2 or a.shape[1] not in width:
            raise ValueError(
                f"{name} must have shape (N, {' or '.join(map(str, width))}) for {self.robot}, "
                f"got {np.shape(x)}"
            )
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name} contains NaN or inf (first bad row: {int(np.argmax(~np.isfinite(a).all(1)))})")
        return a

    def _obs_widths(self) -> tuple[int, ...]:
        return (self.obs_dim, ANT_ODRL_OBS_DIM) if self.robot == "Ant" else (self.obs_dim,)

    # -- the map -------------------------------------------------------------------------

    def state_from_obs(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, obs_dim) observations -> qpos (N, nq), qvel (N, nv); the left-out position is 0."""
        obs = self._check("obs", obs, self._obs_widths())
        n = obs.shape[0]
        npos = self.nq - self._skip
        qpos = np.zeros((n, self.nq))
        qpos[:, self._skip:] = obs[:, :npos]
        qvel = obs[:, npos:npos + self.nv].copy()
        return qpos, qvel

    def obs_from_state(self, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
        """qpos (N, nq), qvel (N, nv) -> (N, obs_dim) observations, as the v5 env makes them."""
        v = np.clip(qvel, -self._clip, self._clip) if self._clip is not None else qvel
        return np.concatenate([qpos[:, self._skip:], v], axis=1)

    def exact_inputs(self, obs: np.ndarray) -> np.ndarray:
        """(N,) bool: True where the observation determines the state exactly (no clipped qvel)."""
        obs = self._check("obs", obs, self._obs_widths())
        if self._clip is None:
            return np.ones(obs.shape[0], dtype=bool)
        v = obs[:, self.nq - self._skip:self.nq - self._skip + self.nv]
        return np.all(np.abs(v) < self._clip, axis=1)

    def next_observations(self, obs, actions) -> tuple[np.ndarray, np.ndarray]:
        """True next observations.

        Args:
            obs: (N, obs_dim) or (obs_dim,) observations (Ant: 27 or 111 columns).
            actions: (N, nu) or (nu,) actions (clamped to the control range by MuJoCo).

        Returns:
            next_obs: (N, obs_dim) float64, with the same number of columns as `obs`.
            exact: (N,) bool, False where `obs` had a clipped velocity (Hopper, Walker2d).
        """
        obs = self._check("obs", obs, self._obs_widths())
        actions = self._check("actions", actions, (self.nu,))
        if actions.shape[0] != obs.shape[0]:
            raise ValueError(f"obs has {obs.shape[0]} rows but actions has {actions.shape[0]}")
        qpos, qvel = self.state_from_obs(obs)
        m, d, fs = self.model, self.data, self.frame_skip
        out_q = np.empty_like(qpos)
        out_v = np.empty_like(qvel)
        for i in range(obs.shape[0]):
            mujoco.mj_resetData(m, d)  # no history: zero warm start, time 0
            d.qpos[:] = qpos[i]
            d.qvel[:] = qvel[i]
            d.ctrl[:] = actions[i]
            mujoco.mj_step(m, d, nstep=fs)
            out_q[i] = d.qpos
            out_v[i] = d.qvel
        nxt = self.obs_from_state(out_q, out_v)
        if obs.shape[1] == ANT_ODRL_OBS_DIM:
            nxt = np.concatenate([nxt, np.zeros((nxt.shape[0], ANT_ODRL_OBS_DIM - nxt.shape[1]))], 1)
        return nxt, self.exact_inputs(obs)

    def transition_errors(self, obs, actions, next_obs) -> TransitionErrors:
        """Per-transition errors of `next_obs` (N, obs_dim) against the true next observations."""
        true_next, exact = self.next_observations(obs, actions)
        given = self._check("next_obs", next_obs, self._obs_widths())
        if given.shape != true_next.shape:
            raise ValueError(f"next_obs has shape {given.shape}, expected {true_next.shape}")
        diff = given - true_next
        return TransitionErrors(
            max_abs=np.max(np.abs(diff), axis=1),
            rmse=np.sqrt(np.mean(diff**2, axis=1)),
            exact=exact,
            true_next_obs=true_next,
        )


def next_observations(task: str, obs, actions) -> tuple[np.ndarray, np.ndarray]:
    """Shortcut for ``TrueDynamics(task).next_observations(obs, actions)``."""
    return TrueDynamics(task).next_observations(obs, actions)


def transition_errors(task: str, obs, actions, next_obs) -> TransitionErrors:
    """Shortcut for ``TrueDynamics(task).transition_errors(obs, actions, next_obs)``."""
    return TrueDynamics(task).transition_errors(obs, actions, next_obs)
