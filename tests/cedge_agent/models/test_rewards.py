"""Reward model: fits a known reward function of (s, a, s'), round-trips through its file."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cedge_agent.models.rewards import RewardConfig, RewardModel, train_reward_model

pytestmark = pytest.mark.usefixtures("single_thread")


def known_reward(obs, act, nxt):
    # a velocity read from s' minus a control cost (as the locomotion rewards), plus a nonlinear term of s
    return nxt[:, 1] - 0.1 * np.square(act).sum(1) + 0.5 * np.sin(obs[:, 2])


def transitions(n: int, seed: int, scale: float = 1.0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, 5)).astype(np.float32) * scale
    act = rng.uniform(-1, 1, size=(n, 2)).astype(np.float32)
    nxt = (obs + 0.05 * rng.normal(size=(n, 5))).astype(np.float32)
    return {"observations": obs, "actions": act, "next_observations": nxt,
            "rewards": known_reward(obs, act, nxt).astype(np.float32)}


def test_fits_known_reward(tmp_path):
    cfg = RewardConfig(hidden_dim=128, steps=3000, batch_size=64, log_every=1000, checkpoint_every=1000)
    model = train_reward_model([transitions(4000, 0), transitions(1000, 1, scale=2.0)], cfg, tmp_path, progress=False)
    test = transitions(2000, 2)
    pred = model.predict(test["observations"], test["actions"], test["next_observations"])
    r2 = 1 - np.mean((pred - test["rewards"]) ** 2) / np.var(test["rewards"])
    assert pred.shape == (2000,) and pred.dtype == np.float32
    assert r2 > 0.95, r2
    assert model.metrics["holdout_r2"] > 0.9
    loaded = RewardModel.load(tmp_path / "reward_model.pt")
    np.testing.assert_array_equal(loaded.predict(test["observations"], test["actions"], test["next_observations"]), pred)
    assert (tmp_path / "reward_log.csv").read_text().count("\n") == 4  # header + 3 rows


def test_resume_matches_straight_run(tmp_path):
    data = [transitions(500, 0)]
    cfg = RewardConfig(hidden_dim=32, steps=40, checkpoint_every=20, log_every=20)
    straight = train_reward_model(data, cfg, tmp_path / "a", progress=False)
    state = torch.load(tmp_path / "a" / "reward_checkpoint.pt", weights_only=True)
    assert state["step"] == 40
    import shutil

    # a 20-step run's checkpoint, resumed under the 40-step config, must end identical to the straight run
    cfg20 = RewardConfig(hidden_dim=32, steps=20, checkpoint_every=20, log_every=20)
    train_reward_model(data, cfg20, tmp_path / "c", progress=False)
    s20 = torch.load(tmp_path / "c" / "reward_checkpoint.pt", weights_only=True)
    s20["config"] = state["config"]  # same method, only the step budget differs
    (tmp_path / "d").mkdir()
    torch.save(s20, tmp_path / "d" / "reward_checkpoint.pt")
    shutil.copy(tmp_path / "c" / "reward_log.csv", tmp_path / "d" / "reward_log.csv")
    resumed = train_reward_model(data, cfg, tmp_path / "d", progress=False)
    for p, q in zip(straight.parameters(), resumed.parameters()):
        torch.testing.assert_close(p, q, rtol=0, atol=1e-6)


def test_bad_input_named():
    d = transitions(10, 0)
    del d["next_observations"]
    with pytest.raises(KeyError, match="next_observations"):
        train_reward_model([d], RewardConfig(steps=1), progress=False)
    m = RewardModel(5, 2)
    with pytest.raises(ValueError, match="expected obs"):
        m.predict(np.zeros((3, 4)), np.zeros((3, 2)), np.zeros((3, 4)))


def test_resume_refuses_other_data_of_the_same_size(tmp_path):
    # a finished run's checkpoint must not be reused for other transitions that merely have the same count
    cfg = RewardConfig(hidden_dim=16, steps=10, checkpoint_every=10, log_every=10)
    train_reward_model([transitions(200, 0)], cfg, tmp_path, progress=False)
    with pytest.raises(ValueError, match="other data"):
        train_reward_model([transitions(200, 1)], cfg, tmp_path, progress=False)
    train_reward_model([transitions(200, 0)], cfg, tmp_path, progress=False)  # same data still resumes
