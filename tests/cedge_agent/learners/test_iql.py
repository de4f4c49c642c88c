"""IQL learner: learns the known best action, masks terminals, mixes datasets, resumes exactly."""

from __future__ import annotations

import csv
import dataclasses
import shutil

import numpy as np
import pytest
import torch
from helpers import bandit

from cedge_agent.learners.iql import IQL, IQLConfig, train_iql
from cedge_agent.learners.offline_rl import MixedSampler, fit_normalizer, validate_dataset

pytestmark = pytest.mark.usefixtures("single_thread")


SMALL = IQLConfig(hidden_dim=64, max_steps=1500, eval_every=0, log_every=500, checkpoint_every=500, batch_size=128)


@pytest.fixture(scope="module", params=["float32", "bfloat16"])
def trained(request, tmp_path_factory):
    run = tmp_path_factory.mktemp("iql")
    cfg = dataclasses.replace(SMALL, matmul_dtype=request.param)
    learner = train_iql([bandit(4000, 0)], run, cfg, progress=False, export=False)
    return learner, run


def test_learns_the_better_action(trained):
    learner, _ = trained
    test = bandit(500, 1)["observations"]
    test = test[np.abs(test[:, 0]) > 0.2]
    actions = learner.predict(test, deterministic=True)[0][:, 0]
    assert np.mean(np.sign(actions) == np.sign(test[:, 0])) > 0.97
    # the AWR optimum for expectile 0.7 / beta 3 sits near +-0.46 (the better action is +-0.5)
    assert np.median(np.abs(actions)) == pytest.approx(0.46, abs=0.08)


def test_terminal_transitions_have_q_equal_reward(trained):
    """Every transition is terminal, so Q must regress on r alone (a masking bug adds gamma * V(s'))."""
    learner, _ = trained
    data = bandit(400, 2)
    packed = learner.pack_transitions(data)
    o, a = learner.obs_dim, learner.act_dim
    with torch.no_grad():
        q = learner.q(torch.cat((packed[:, :o], packed[:, o : o + a]), 1)).mean(0).numpy()
    far = np.abs(data["observations"][:, 0]) > 0.3
    assert np.abs(q[far] - data["rewards"][far]).mean() < 0.1


def test_run_dir_contents(trained):
    _, run = trained
    assert (run / "config.json").exists() and (run / "iql_final.pt").exists() and (run / "checkpoint.pt").exists()
    rows = list(csv.DictReader(open(run / "log.csv")))
    assert [int(r["step"]) for r in rows] == [500, 1000, 1500]
    assert all(np.isfinite(float(r["q_loss"])) for r in rows)
    loaded = IQL.load(run / "iql_final.pt")
    obs = bandit(10, 3)["observations"]
    np.testing.assert_array_equal(loaded.predict(obs)[0], trained[0].predict(obs)[0])


def test_resume_continues_exactly(tmp_path):
    cfg = dataclasses.replace(SMALL, max_steps=60, log_every=20, checkpoint_every=30)
    data = [bandit(500, 0), bandit(300, 5)]
    straight = train_iql(data, tmp_path / "a", cfg, batch_sizes=[32, 16], progress=False, export=False)
    # first half, then a second call resumes from the step-30 checkpoint
    half = dataclasses.replace(cfg, max_steps=30)
    train_iql(data, tmp_path / "b", half, batch_sizes=[32, 16], progress=False, export=False)
    # the checkpoint of a max_steps=30 run is refused by a max_steps=60 config ...
    with pytest.raises(ValueError, match="other data, config"):
        train_iql(data, tmp_path / "b", cfg, batch_sizes=[32, 16], progress=False, export=False)
    # ... so resume from the straight run's own step-30 state instead: rerun it and stop at 30
    state = torch.load(tmp_path / "a" / "checkpoint.pt", weights_only=True)
    assert state["step"] == 60
    mid = tmp_path / "c"
    partial = train_iql(data, mid, cfg, batch_sizes=[32, 16], progress=False, export=False, stop_at_step=30)
    assert partial.step == 30
    resumed = train_iql(data, mid, cfg, batch_sizes=[32, 16], progress=False, export=False)
    for p, q in zip(straight.actor.parameters(), resumed.actor.parameters()):
        torch.testing.assert_close(p, q, rtol=0, atol=1e-6)
    for p, q in zip(straight.q_target.parameters(), resumed.q_target.parameters()):
        torch.testing.assert_close(p, q, rtol=0, atol=1e-6)
    steps = [int(r["step"]) for r in csv.DictReader(open(mid / "log.csv"))]
    assert steps == [20, 40, 60]


def test_resume_is_bit_exact_with_the_pipelines_numpy_reward_scale(tmp_path):
    # the pipeline passes episode_return_scale's value; a resumed run reads it back from JSON as a
    # Python float. Rewards scaled in float32 by one and float64 by the other used to drift apart.
    data = [bandit(500, 0), bandit(300, 5)]
    for i, d in enumerate(data):  # continuous rewards: float32 and float64 scaling round differently
        d["rewards"] = d["rewards"] + np.random.default_rng(i).normal(0, 0.3, len(d["rewards"])).astype(np.float32)
    cfg = dataclasses.replace(SMALL, max_steps=40, log_every=10, checkpoint_every=20,
                              reward_scale=np.float64(1000.0 / 3.7))
    straight = train_iql(data, tmp_path / "a", cfg, batch_sizes=[32, 16], progress=False, export=False)
    train_iql(data, tmp_path / "b", cfg, batch_sizes=[32, 16], progress=False, export=False, stop_at_step=20)
    resumed = train_iql(data, tmp_path / "b", cfg, batch_sizes=[32, 16], progress=False, export=False)
    for p, q in zip([*straight.actor.parameters(), *straight.q.parameters(), *straight.v.parameters()],
                    [*resumed.actor.parameters(), *resumed.q.parameters(), *resumed.v.parameters()]):
        assert torch.equal(p, q)


def test_mixed_sampler_draws_the_stated_batch_per_dataset():
    a = torch.zeros(100, 4)
    b = torch.ones(7, 4)
    s = MixedSampler([a, b], [10, 5], seed=0)
    batch = s.sample()
    assert batch.shape == (15, 4)
    assert torch.all(batch[:10] == 0) and torch.all(batch[10:] == 1)


def test_normalizer_is_the_batch_mixture():
    d1 = {"observations": np.zeros((10, 2), np.float32)}
    d2 = {"observations": np.full((1000, 2), 2.0, np.float32)}
    mean, std = fit_normalizer([d1, d2], [256, 256])
    np.testing.assert_allclose(mean, [1.0, 1.0], atol=1e-6)  # equal batch shares, whatever the sizes
    np.testing.assert_allclose(std, [1.0, 1.0], atol=1e-6)
    _, std = fit_normalizer([d1], [1], std_min=1e-3)
    assert np.all(std == np.float32(1e-3))


def test_bad_input_is_named():
    data = bandit(10, 0)
    del data["next_observations"]
    with pytest.raises(KeyError, match="next_observations"):
        validate_dataset(data, "target")
    data = bandit(10, 0)
    data["rewards"][3] = np.nan
    with pytest.raises(ValueError, match="rewards holds non-finite"):
        validate_dataset(data, "target")
    with pytest.raises(ValueError, match="expectile"):
        IQLConfig(expectile=1.5)
    learner = IQL(3, 1, SMALL)
    with pytest.raises(ValueError, match="observation shape"):
        learner.predict(np.zeros(4, np.float32))
    with pytest.raises(ValueError, match="observation shape"):
        learner.predict(np.float32(0.0))  # a scalar observation: a clear error, not an IndexError


def test_periodic_evaluation_in_the_target_world(tmp_path):
    import gymnasium

    import odrl_envs  # noqa: F401
    from cedge_agent.learners.offline_rl import evaluate_policy_in_env
    from odrl_envs.scores import normalized_score

    task = "HalfCheetah-gravity-0.5"
    rng = np.random.default_rng(0)
    n = 300
    data = {
        "observations": rng.normal(size=(n, 17)).astype(np.float32), "actions": rng.uniform(-1, 1, (n, 6)).astype(np.float32),
        "rewards": rng.normal(size=n).astype(np.float32), "next_observations": rng.normal(size=(n, 17)).astype(np.float32),
        "terminals": np.zeros(n, bool), "timeouts": np.zeros(n, bool),
    }
    cfg = dataclasses.replace(SMALL, hidden_dim=16, max_steps=40, eval_every=20, eval_episodes=2, log_every=10)
    short = lambda: gymnasium.make(task, max_episode_steps=15)  # noqa: E731
    learner = train_iql([data], tmp_path, cfg, eval_env=short, task=task, progress=False, export=True)
    rows = list(csv.DictReader(open(tmp_path / "log.csv")))
    evaluated = [int(r["step"]) for r in rows if r["eval_return_mean"]]
    assert evaluated == [20, 40] and [int(r["step"]) for r in rows] == [10, 20, 30, 40]
    last = rows[-1]
    assert float(last["eval_normalized_score"]) == pytest.approx(normalized_score(task, float(last["eval_return_mean"])), rel=1e-6)
    again = evaluate_policy_in_env(learner, short, n_episodes=2, seed=cfg.seed + 10_000, task=task)
    assert again["eval_return_mean"] == pytest.approx(float(last["eval_return_mean"]), rel=1e-5)
    assert (tmp_path / "policy.zip").exists()


def test_twin_q_members_are_the_stated_mlps():
    """Each member of the batched twin Q is exactly Linear-ReLU-Linear-ReLU-Linear with member_state."""
    from cedge_agent.learners.offline_rl import TwinQ

    torch.manual_seed(0)
    q = TwinQ(9, 16)
    x = torch.randn(33, 9)
    out = q(x)
    assert out.shape == (2, 33)
    for i in range(2):
        mlp = torch.nn.Sequential(torch.nn.Linear(9, 16), torch.nn.ReLU(), torch.nn.Linear(16, 16), torch.nn.ReLU(),
                                  torch.nn.Linear(16, 1))
        mlp.load_state_dict(q.member_state(i))
        torch.testing.assert_close(out[i], mlp(x).squeeze(-1), rtol=1e-5, atol=1e-6)
    assert not torch.allclose(out[0], out[1])  # independent initialisation


def test_compiled_update_follows_eager(tmp_path):
    """torch.compile changes speed, not the algorithm: same losses and parameters after a few steps."""
    pytest.importorskip("torch._inductor")
    learners = []
    for compiled in (False, True):
        torch.manual_seed(0)
        learners.append(IQL(4, 2, IQLConfig(hidden_dim=32, compile=compiled, max_steps=10)))
    g = torch.Generator().manual_seed(0)
    batches = [torch.randn(64, 2 * 4 + 2 * 2 + 2, generator=g).clamp(-0.9, 0.9) for _ in range(5)]
    logs = [[learner.update(b) for b in batches] for learner in learners]
    for a, b in zip(*logs):
        for k in a:
            torch.testing.assert_close(a[k], b[k], rtol=1e-4, atol=1e-5)
    for p_eager, p_comp in zip(learners[0].actor.parameters(), learners[1].actor.parameters()):
        torch.testing.assert_close(p_eager, p_comp, rtol=1e-4, atol=1e-5)
    if shutil.which("g++") or shutil.which("c++"):
        assert not learners[1].compile_failed  # it really ran compiled (no eager fallback)


def test_checkpoint_of_another_format_is_refused_by_name(tmp_path):
    learner = IQL(3, 2, IQLConfig(hidden_dim=8))
    state = learner.state_dict()
    for fmt, expected in (("cedge-iql-v1", "another version"), ("something-else", "not an IQL checkpoint")):
        state["format"] = fmt
        with pytest.raises(ValueError, match=expected):
            IQL.from_state_dict(state)
    # and through the file loader, which resume uses
    state["format"] = "cedge-iql-v1"
    torch.save(state, tmp_path / "old.pt")
    with pytest.raises(ValueError, match="another version"):
        IQL.load(tmp_path / "old.pt")
    state["format"] = learner.state_dict()["format"]
    again = IQL.from_state_dict(state)
    torch.testing.assert_close(again.q.member_state(1)["4.weight"], learner.q.member_state(1)["4.weight"])
