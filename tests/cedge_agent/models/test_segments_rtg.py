"""The return-to-go targets of segments: time-limit cuts are filled, terminations are not."""

from __future__ import annotations

import numpy as np
import pytest

from cedge_agent.models.data import SegmentDataset


def _episodes(lengths, ends_terminal, reward=2.0):
    n = sum(lengths)
    term, tout = np.zeros(n, bool), np.zeros(n, bool)
    i = 0
    for L, terminal in zip(lengths, ends_terminal):
        i += L
        (term if terminal else tout)[i - 1] = True
    obs = np.arange(n, dtype=np.float32)[:, None]
    return {"observations": obs, "actions": np.zeros((n, 1), np.float32), "rewards": np.full(n, reward, np.float32),
            "next_observations": obs + 1, "terminals": term, "timeouts": tout}


def test_rtg_of_a_time_limited_episode_is_the_infinite_horizon_value_and_a_terminated_one_is_finite():
    gamma, r = 0.9, 2.0
    data = _episodes([10, 8], [False, True], reward=r)
    seg = SegmentDataset(data, horizon=2, gamma=gamma)
    starts = seg.starts.numpy()
    rtg = seg.rtg.numpy()
    cut = starts < 10
    np.testing.assert_allclose(rtg[cut], r / (1 - gamma), rtol=1e-5)  # constant reward, filled tail
    steps_left = 18 - starts[~cut]
    np.testing.assert_allclose(rtg[~cut], r * (1 - gamma**steps_left) / (1 - gamma), rtol=1e-5)
    assert seg.seg_return.numpy() == pytest.approx(np.full(len(starts), r * (1 + gamma)))
