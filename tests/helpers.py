"""Shared builders for the cedge tests (no tests here): small real and synthetic datasets."""

from __future__ import annotations

import os

import gymnasium
import numpy as np

import odrl_envs  # noqa: F401  (registers the worlds)


def rollout_dataset(env_id: str = "HalfCheetah-source", n_episodes: int = 3, ep_len: int = 40, seed: int = 0,
                    action_scale: float = 1.0, **env_kwargs) -> dict[str, np.ndarray]:
    """D4RL-layout dict from uniformly random actions, episodes cut by a timeout at ``ep_len``."""
    env = gymnasium.make(env_id, **env_kwargs)
    rng = np.random.default_rng(seed)
    keys = ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")
    out: dict[str, list] = {k: [] for k in keys}
    for ep in range(n_episodes):
        obs, _ = env.reset(seed=seed + ep)
        for t in range(ep_len):
            a = (rng.uniform(-1, 1, env.action_space.shape) * action_scale).astype(np.float32)
            nxt, r, term, trunc, _ = env.step(a)
            end = t == ep_len - 1
            for k, v in zip(keys, (obs, a, r, nxt, term, (end or trunc) and not term)):
                out[k].append(v)
            obs = nxt
            if term or trunc:
                break
    env.close()
    return {k: np.asarray(v, dtype=bool if k in ("terminals", "timeouts") else np.float32) for k, v in out.items()}


def toy_dynamics_dataset(shift: float, n: int = 2000, ep_len: int = 20, seed: int = 0) -> dict[str, np.ndarray]:
    """1-D obs, 1-D action: s' = s + 0.1 a + shift + small noise; reward = -s^2."""
    rng = np.random.default_rng(seed)
    obs, act, nxt, rew = [], [], [], []
    s = 0.0
    for i in range(n):
        if i % ep_len == 0:
            s = rng.normal()
        a = rng.uniform(-1, 1)
        s2 = s + 0.1 * a + shift + 0.01 * rng.normal()
        obs.append([s]); act.append([a]); nxt.append([s2]); rew.append(-s * s)
        s = s2
    timeouts = np.zeros(n, bool)
    timeouts[ep_len - 1 :: ep_len] = True
    f = lambda v: np.asarray(v, np.float32)  # noqa: E731
    return {"observations": f(obs), "actions": f(act), "rewards": f(rew), "next_observations": f(nxt),
            "terminals": np.zeros(n, bool), "timeouts": timeouts}


def smoke_models(run_dir: str):
    """The smoke-preset prior and energies of HalfCheetah trained on small random-action data:
    (source, target, config, prior, energies), written to ``run_dir``."""
    from cedge_agent.experiments.presets import make_config
    from cedge_agent.models.energies import train_energies
    from cedge_agent.training.prior import train_prior

    src = rollout_dataset(n_episodes=3, ep_len=40, seed=0)
    trg = rollout_dataset(n_episodes=2, ep_len=40, seed=10)
    cfg = make_config("smoke", "HalfCheetah")
    prior = train_prior(src, cfg, run_dir, progress=False)
    return src, trg, cfg, prior, train_energies(src, trg, prior, cfg, run_dir, progress=False)


def smoke_planner(run_dir: str):
    """A CEDGE planner (seed 3) on the models of :func:`smoke_models`: (planner, source, config)."""
    from cedge_agent import CEDGEPlanner

    src, _, cfg, prior, es = smoke_models(run_dir)
    env = gymnasium.make("HalfCheetah-source")
    planner = CEDGEPlanner(prior, es, cfg.guidance, env.action_space, seed=3)
    env.close()
    return planner, src, cfg


REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))  # the repository's root
TEST_DATA = os.path.join(os.path.dirname(os.path.abspath(__file__)), "data")


def bandit(n: int, seed: int) -> dict[str, np.ndarray]:
    """One-step problem: actions are +-0.5 at random; +0.5 pays 1 when s0 > 0, -0.5 pays 1 when s0 < 0."""
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, 3)).astype(np.float32) * np.array([1.0, 5.0, 0.1], np.float32) + 2.0
    obs[:, 0] -= 2.0
    act = rng.choice([-0.5, 0.5], size=(n, 1)).astype(np.float32)
    rew = (np.sign(act[:, 0]) == np.sign(obs[:, 0])).astype(np.float32)
    return {
        "observations": obs,
        "actions": act,
        "rewards": rew,
        "next_observations": rng.normal(size=(n, 3)).astype(np.float32) * 3 + 5,
        "terminals": np.ones(n, bool),
        "timeouts": np.zeros(n, bool),
    }
