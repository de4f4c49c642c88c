import numpy as np

from odrl_envs.datasets.episodes import episode_bounds, iter_episodes


def test_bounds_split_on_terminals_and_timeouts_and_keep_unfinished_tail():
    terminals = np.array([0, 0, 1, 0, 0, 0, 0, 0], bool)
    timeouts = np.array([0, 0, 0, 0, 1, 0, 0, 0], bool)
    assert episode_bounds(terminals, timeouts) == [(0, 3), (3, 5), (5, 8)]


def test_iter_episodes_slices_every_per_transition_key():
    n = 6
    data = {
        "observations": np.arange(n * 2).reshape(n, 2),
        "rewards": np.arange(n, dtype=float),
        "terminals": np.array([0, 1, 0, 0, 0, 1], bool),
        "timeouts": np.zeros(n, bool),
    }
    eps = list(iter_episodes(data))
    assert [len(e["rewards"]) for e in eps] == [2, 4]
    np.testing.assert_array_equal(eps[1]["observations"], data["observations"][2:])
    assert eps[0]["terminals"][-1] and not eps[1]["terminals"][:-1].any()
