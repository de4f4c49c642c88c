"""Process shards of a planner's decisions, and the sampler's shard rows they rest on."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from helpers import smoke_planner

from cedge_agent import CEDGEPlanner
from cedge_agent.sampling.shards import ShardedSampling, receive_message, send_message, split_rows

pytestmark = pytest.mark.usefixtures("single_thread")


@pytest.fixture(scope="module")
def planner(tmp_path_factory):
    p, src, _ = smoke_planner(str(tmp_path_factory.mktemp("shards") / "run"))
    return p, src


def test_split_rows_covers_every_row_once_in_order():
    assert split_rows(7, 3) == [(0, 3), (3, 5), (5, 7)]
    assert split_rows(128, 2) == [(0, 64), (64, 128)]
    for total, parts in [(1, 1), (5, 5), (640, 3)]:
        b = split_rows(total, parts)
        assert b[0][0] == 0 and b[-1][1] == total and all(b[i][1] == b[i + 1][0] for i in range(parts - 1))


def test_shards_of_one_call_are_that_calls_samples_and_advance_the_generator_alike(planner):
    p, src = planner
    s = p.sampler
    first = p.prior.normalizer.normalize(torch.as_tensor(src["observations"][:6]))
    g = torch.Generator().manual_seed(11)
    whole = s.sample(first_obs=first, generator=g).trajectories
    after_whole = torch.randn(3, generator=g)
    parts = []
    for lo, hi in split_rows(6, 3):
        g = torch.Generator().manual_seed(11)
        parts.append(s.sample(first_obs=first[lo:hi], generator=g, shard=(lo, 6)).trajectories)
        np.testing.assert_array_equal(torch.randn(3, generator=g), after_whole)
    torch.testing.assert_close(torch.cat(parts), whole, atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="not inside a call of 6 rows"):
        s.sample(first_obs=first[:4], generator=g, shard=(3, 6))


def test_a_two_process_planner_acts_as_the_one_process_planner(planner):
    p, src = planner
    q = CEDGEPlanner(p.prior, p.energies, p.guidance, p.action_space, seed=3, processes=2)
    try:
        obs = src["observations"][:3]
        p.set_seed(4); q.set_seed(4)
        for _ in range(2):  # the generator advances alike: the second decision matches too
            np.testing.assert_allclose(q.predict(obs)[0], p.predict(obs)[0], atol=1e-4)
        np.testing.assert_allclose(q.predict(obs, deterministic=True)[0], p.predict(obs, deterministic=True)[0], atol=1e-4)
        assert q._shards is not None and q._shards.started and not q._shards.failed
    finally:
        q.close()
    assert q._shards is None


def test_a_worker_that_cannot_load_warns_once_and_the_planner_samples_alone(planner, tmp_path, monkeypatch):
    p, src = planner
    obs = src["observations"][:2]
    q = CEDGEPlanner(p.prior, p.energies, p.guidance, p.action_space, seed=3, processes=2)
    real_save = CEDGEPlanner.save
    # the workers find a damaged planner.json in the directory they load
    monkeypatch.setattr(CEDGEPlanner, "save", lambda self, path: (real_save(self, path),
                                                                   open(f"{path}/planner.json", "w").write("{")))
    try:
        p.set_seed(2); q.set_seed(2)
        with pytest.warns(RuntimeWarning, match="failed to load the planner"):
            a = q.predict(obs)[0]
        np.testing.assert_array_equal(a, p.predict(obs)[0])  # in-process: the very same call
        assert q._shards.failed
        np.testing.assert_array_equal(q.predict(obs)[0], p.predict(obs)[0])  # no second warning needed
    finally:
        q.close()


def test_messages_round_trip_numbers_only(tmp_path):
    path = tmp_path / "msg"
    a, b = np.arange(12, dtype=np.float32).reshape(3, 4), np.frombuffer(b"state", dtype=np.uint8)
    with open(path, "wb") as f:
        send_message(f, {"lo": 3, "total": 9}, [a, b])
    with open(path, "rb") as f:
        header, (a2, b2) = receive_message(f)
    assert header == {"lo": 3, "total": 9}
    np.testing.assert_array_equal(a2, a)
    np.testing.assert_array_equal(b2, b)
    with open(path, "rb") as f:
        f.read(4)
        with pytest.raises((EOFError, ValueError)):
            receive_message(f)


def test_shards_refuse_one_process(planner):
    with pytest.raises(ValueError, match="processes >= 2"):
        ShardedSampling(planner[0], 1)
    with pytest.raises(ValueError, match="processes must be >= 1"):
        CEDGEPlanner(planner[0].prior, planner[0].energies, planner[0].guidance, processes=0)
