"""IQL -> SB3 SAC zip: SAC.load opens it without project code and acts exactly like the learner."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import gymnasium
import numpy as np
import pytest
import torch

from cedge_agent.learners.iql import IQL, IQLConfig, export_sb3


def _perturbed_learner(obs_dim: int, act_dim: int, low, high) -> IQL:
    """A learner with non-trivial weights and normalizer (fresh init alone would hide mapping bugs)."""
    rng = np.random.default_rng(0)
    learner = IQL(
        obs_dim, act_dim, IQLConfig(), obs_mean=rng.normal(size=obs_dim) * 3,
        obs_std=rng.uniform(0.1, 5.0, size=obs_dim), action_low=low, action_high=high,
    )
    torch.manual_seed(1)
    with torch.no_grad():
        for p in list(learner.actor.parameters()) + list(learner.q.parameters()):
            p.add_(0.05 * torch.randn_like(p))
    return learner


@pytest.mark.parametrize("low,high", [(-1.0, 1.0), (np.array([-2.0, 0.0, -1.0]), np.array([1.0, 3.0, 1.0]))])
def test_zip_actions_equal_learner(tmp_path, low, high):
    from stable_baselines3 import SAC

    learner = _perturbed_learner(11, 3, low, high)
    path = export_sb3(learner, tmp_path / "policy.zip")
    assert path.name == "policy.zip" and path.exists()
    model = SAC.load(path, device="cpu")
    rng = np.random.default_rng(2)
    obs = (learner.obs_mean + learner.obs_std * rng.normal(size=(64, 11))).astype(np.float32)
    batched, _ = model.predict(obs, deterministic=True)
    np.testing.assert_allclose(batched, learner.predict(obs)[0], atol=1e-5, rtol=0)
    single, _ = model.predict(obs[0], deterministic=True)
    assert single.shape == (3,)
    np.testing.assert_allclose(single, learner.predict(obs[0])[0], atol=1e-5, rtol=0)
    # the critic carries the twin Q too (normalization folded, actions in [-1, 1])
    o = torch.as_tensor(obs)
    a_sq = torch.as_tensor(np.tanh(rng.normal(size=(64, 3))).astype(np.float32))
    with torch.no_grad():
        sb3_q = torch.stack(model.policy.critic(o, a_sq)).squeeze(-1)
        ours = learner.q(torch.cat(((o - learner._mean_t) / learner._std_t, a_sq), 1))
    torch.testing.assert_close(sb3_q, ours, atol=1e-4, rtol=1e-5)


def test_zip_loads_in_fresh_process_without_project_code(tmp_path):
    learner = _perturbed_learner(17, 6, -1.0, 1.0)
    export_sb3(learner, tmp_path / "policy.zip")
    obs = (learner.obs_mean + learner.obs_std * np.random.default_rng(3).normal(size=(5, 17))).astype(np.float32)
    np.save(tmp_path / "obs.npy", obs)
    np.save(tmp_path / "want.npy", learner.predict(obs)[0])
    script = textwrap.dedent(
        """
        import json, sys
        import numpy as np
        from stable_baselines3 import SAC
        model = SAC.load("policy.zip", device="cpu")
        obs, want = np.load("obs.npy"), np.load("want.npy")
        got = model.predict(obs, deterministic=True)[0]
        one = model.predict(obs[0], deterministic=True)[0]
        project = [m for m in sys.modules if m.split(".")[0] in ("cedge_agent", "odrl_envs")]
        print(json.dumps({"err": float(np.abs(got - want).max()), "err1": float(np.abs(one - want[0]).max()),
                          "project": project}))
        """
    )
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    out = subprocess.run([sys.executable, "-c", script], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["project"] == []
    assert result["err"] < 1e-5 and result["err1"] < 1e-5


def test_evaluate_policy_runs_on_zip(tmp_path):
    from stable_baselines3 import SAC
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.monitor import Monitor

    import odrl_envs  # noqa: F401

    env = Monitor(gymnasium.make("HalfCheetah-source", max_episode_steps=25))
    learner = _perturbed_learner(17, 6, env.action_space.low, env.action_space.high)
    model = SAC.load(export_sb3(learner, tmp_path / "policy.zip"))
    mean, std = evaluate_policy(model, env, n_eval_episodes=2, deterministic=True)
    assert np.isfinite(mean) and np.isfinite(std)
    # the native learner follows the same contract
    mean2, _ = evaluate_policy(learner, env, n_eval_episodes=1, deterministic=True)
    assert np.isfinite(mean2)
