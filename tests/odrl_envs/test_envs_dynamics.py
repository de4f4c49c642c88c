"""The true-simulator yardstick: (obs, action) -> next obs, and per-transition errors."""

from __future__ import annotations

import numpy as np
import pytest

import odrl_envs
from odrl_envs.dynamics import TrueDynamics, next_observations, transition_errors


def _trajectories(task: str, steps: int, seed: int, **make_kwargs):
    env = odrl_envs.make(task, **make_kwargs)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    O, A, N = [], [], []
    for t in range(steps):
        a = rng.uniform(-1, 1, env.action_space.shape)
        nxt, _, term, trunc, _ = env.step(a)
        O.append(obs), A.append(a), N.append(nxt)
        obs = nxt
        if term or trunc:
            obs, _ = env.reset(seed=seed + t + 1)
    return np.array(O), np.array(A), np.array(N)


@pytest.mark.parametrize(
    "task", ["HalfCheetah-source", "HalfCheetah-morph-thigh-hard", "Ant-source", "Ant-kinematic-anklejnt-medium"]
)
def test_reproduces_env_step(task):
    O, A, N = _trajectories(task, steps=150, seed=0)
    pred, exact = TrueDynamics(task).next_observations(O, A)
    assert exact.all()
    np.testing.assert_allclose(pred, N, atol=1e-9, rtol=0)


def test_ant_odrl_layout_round_trip():
    O, A, N = _trajectories("Ant-gravity-2.0", steps=40, seed=1, ant_obs_dim=111)
    pred, _ = next_observations("ant-gravity-2.0", O, A)
    assert pred.shape == (40, 111)
    np.testing.assert_allclose(pred, N, atol=1e-9, rtol=0)


def test_dynamics_differ_between_worlds():
    O, A, _ = _trajectories("HalfCheetah-source", steps=30, seed=2)
    a, _ = next_observations("HalfCheetah-source", O, A)
    b, _ = next_observations("HalfCheetah-gravity-5.0", O, A)
    assert np.abs(a - b).max() > 1e-3


@pytest.mark.parametrize("task", ["Hopper-source", "Walker2d-morph-torso-hard"])
def test_clipped_velocities_are_flagged(task):
    O, A, N = _trajectories(task, steps=200, seed=3)
    dyn = TrueDynamics(task)
    pred, exact = dyn.next_observations(O, A)
    nq = dyn.nq - 1
    clipped = np.any(np.abs(O[:, nq:]) >= 10.0, axis=1)
    np.testing.assert_array_equal(exact, ~clipped)
    np.testing.assert_allclose(pred[exact], N[exact], atol=1e-9, rtol=0)
    # a state with a velocity at the clip bound is never called exact
    O2 = O[:1].copy()
    O2[0, nq] = 10.0
    assert not dyn.exact_inputs(O2)[0]


def test_transition_errors_measure_the_perturbation():
    O, A, N = _trajectories("HalfCheetah-friction-0.5", steps=20, seed=4)
    delta = np.zeros_like(N)
    delta[:, 3] = np.linspace(0.0, 1.0, len(N))
    err = transition_errors("HalfCheetah-friction-0.5", O, A, N + delta)
    np.testing.assert_allclose(err.max_abs, delta[:, 3], atol=1e-9)
    np.testing.assert_allclose(err.rmse, delta[:, 3] / np.sqrt(17), atol=1e-9)
    np.testing.assert_allclose(err.true_next_obs, N, atol=1e-9)


def test_input_validation():
    dyn = TrueDynamics("Hopper-gravity-0.5")
    with pytest.raises(ValueError, match=r"obs must have shape \(N, 11\)"):
        dyn.next_observations(np.zeros((3, 12)), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="NaN"):
        dyn.next_observations(np.full((2, 11), np.nan), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="rows"):
        dyn.next_observations(np.zeros((2, 11)), np.zeros((3, 3)))
    with pytest.raises(KeyError):
        TrueDynamics("Hopper-gravity-0.3")


def test_custom_shift_world():
    shift = odrl_envs.make_shift("Walker2d", gravity=0.75, friction=2.0)
    dyn = TrueDynamics("Walker2d", shift=shift)
    env = odrl_envs.make_shifted("Walker2d", gravity=0.75, friction=2.0)
    obs, _ = env.reset(seed=0)
    a = np.full(6, 0.3)
    nxt, *_ = env.step(a)
    pred, exact = dyn.next_observations(obs, a)
    assert exact[0]
    np.testing.assert_allclose(pred[0], nxt, atol=1e-9)
