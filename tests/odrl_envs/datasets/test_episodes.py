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


def test_split_episodes_holds_out_whole_final_episodes():
    import pytest

    from odrl_envs.datasets.episodes import split_episodes

    n = 10  # episodes [0, 3), [3, 5), [5, 9), [9, 10)
    data = {"observations": np.arange(n * 2).reshape(n, 2), "rewards": np.arange(n, dtype=float),
            "terminals": np.array([0, 0, 1, 0, 1, 0, 0, 0, 1, 0], bool), "timeouts": np.zeros(n, bool)}
    kept, held = split_episodes(data, 0.5)  # the first episode start at or past 5 transitions
    np.testing.assert_array_equal(kept["rewards"], np.arange(5.0))
    np.testing.assert_array_equal(held["observations"], data["observations"][5:])
    assert set(kept) == set(held) == set(data)
    kept, held = split_episodes(data, 0.01)  # tiny fraction: still the last whole episode
    assert len(held["rewards"]) == 1 and len(kept["rewards"]) == 9
    kept, held = split_episodes(data, 0.99)  # huge fraction: the first episode stays
    assert len(kept["rewards"]) == 3
    with pytest.raises(ValueError, match="holdout_fraction"):
        split_episodes(data, 1.0)
    one = {k: v[:3] for k, v in data.items()}
    with pytest.raises(ValueError, match="1 episode"):
        split_episodes(one, 0.5)
