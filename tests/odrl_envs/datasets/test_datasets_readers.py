"""Readers of real D4RL and ODRL files, on small fixtures written in their layouts."""

import h5py
import numpy as np
import pytest

from odrl_envs.datasets import (
    DatasetError,
    iter_episodes,
    odrl_filename,
    parse_odrl_filename,
    read_any,
    read_d4rl,
    read_odrl,
)


def chain_episodes(lengths, obs_dim, act_dim, terminal_last, seed=0, start=0.0):
    """Episodes whose observations encode (episode, step) so successors can be checked exactly."""
    rng = np.random.default_rng(seed)
    obs, nxt, act, rew, term, tout = [], [], [], [], [], []
    for e, (length, is_terminal) in enumerate(zip(lengths, terminal_last)):
        states = np.zeros((length + 1, obs_dim), np.float32)
        states[:, 0] = e
        states[:, 1] = np.arange(length + 1)
        states[:, 2:] = rng.normal(size=(length + 1, obs_dim - 2))
        obs.append(states[:-1])
        nxt.append(states[1:])
        act.append(rng.uniform(-1, 1, (length, act_dim)))
        rew.append(rng.normal(size=length))
        t = np.zeros(length, bool)
        o = np.zeros(length, bool)
        (t if is_terminal else o)[-1] = True
        term.append(t)
        tout.append(o)
    cat = np.concatenate
    return cat(obs), cat(nxt), cat(act), cat(rew), cat(term), cat(tout)


def write_h5(path, **arrays):
    with h5py.File(path, "w") as f:
        for key, arr in arrays.items():
            f[key] = arr
        f.create_group("infos")["qpos"] = np.zeros((3, 2))  # extra keys as in real D4RL files


def test_d4rl_file_with_stored_next_observations_and_timeouts(tmp_path):
    obs, nxt, act, rew, term, tout = chain_episodes([5, 7, 4], 17, 6, [False, True, False])
    path = tmp_path / "halfcheetah-medium-v2.hdf5"
    write_h5(path, observations=obs, next_observations=nxt, actions=act, rewards=rew,
             terminals=term.astype(np.float32), timeouts=tout)
    ds = read_d4rl(str(path))
    assert ds.metadata["task"] == "HalfCheetah-source" and ds.metadata["kind"] == "source"
    assert ds.metadata["origin"] == "d4rl" and len(ds.metadata["source_file_sha256"]) == 64
    np.testing.assert_array_equal(ds["next_observations"], nxt)
    np.testing.assert_array_equal(ds["terminals"], term)
    assert ds["rewards"].dtype == np.float32 and ds["terminals"].dtype == np.bool_
    assert [len(e["rewards"]) for e in iter_episodes(ds)] == [5, 7, 4]


def test_ant_111_columns_reduced_to_27_when_contacts_are_zero(tmp_path):
    obs, nxt, act, rew, term, tout = chain_episodes([6, 6], 27, 8, [True, False])
    pad = np.zeros((len(obs), 84), np.float32)
    path = tmp_path / "ant-medium-v2.hdf5"
    write_h5(path, observations=np.hstack([obs, pad]), next_observations=np.hstack([nxt, pad]),
             actions=act, rewards=rew.reshape(-1, 1), terminals=term, timeouts=tout)
    ds = read_any(str(path))
    assert ds.metadata["task"] == "Ant-source"
    assert ds["observations"].shape == (12, 27) and ds["next_observations"].shape == (12, 27)
    np.testing.assert_array_equal(ds["observations"], obs)
    np.testing.assert_array_equal(ds["next_observations"], nxt)
    assert "111 -> 27" in ds.metadata["ant_obs_reduced"]


def test_ant_with_live_contact_forces_is_refused(tmp_path):
    obs, nxt, act, rew, term, tout = chain_episodes([6], 27, 8, [False])
    pad = np.zeros((len(obs), 84), np.float32)
    pad[2, 10] = 0.5
    path = tmp_path / "ant-medium-v2.hdf5"
    write_h5(path, observations=np.hstack([obs, pad]), next_observations=np.hstack([nxt, np.zeros_like(pad)]),
             actions=act, rewards=rew, terminals=term, timeouts=tout)
    with pytest.raises(DatasetError, match=r"'observations'.*columns 37 .*not all zero"):
        read_d4rl(str(path))


def test_odrl_file_without_timeouts_or_next_observations(tmp_path):
    # Episodes: 1000 steps (time limit), 300 steps ending terminal, 1000 steps, then 200 steps
    # cut by the file's end. ODRL stores no timeouts: ends are inferred every 1000 steps.
    lengths, terminal = [1000, 300, 1000, 200], [False, True, False, False]
    obs, nxt, act, rew, term, _ = chain_episodes(lengths, 11, 3, terminal)
    path = tmp_path / "hopper_kinematic_legjnt_medium_medium.hdf5"
    write_h5(path, observations=obs, actions=act, rewards=rew.reshape(-1, 1), terminals=term.astype(np.float32))
    ds = read_any(str(path))
    meta = ds.metadata
    assert meta["task"] == "Hopper-kinematic-legjnt-medium" and meta["kind"] == "target"
    assert meta["quality"] == "medium" and meta["origin"] == "odrl"
    # Each non-terminal episode loses its last transition (no recorded successor).
    episodes = list(iter_episodes(ds))
    assert [len(e["rewards"]) for e in episodes] == [999, 300, 999, 199]
    assert [bool(e["terminals"][-1]) for e in episodes] == [False, True, False, False]
    assert [bool(e["timeouts"][-1]) for e in episodes] == [True, False, True, True]
    assert meta["dropped_timeout_transitions"] == 3
    # Successors stay inside their episode (column 0 is the episode index) and are exact.
    for e in episodes:
        same = e["next_observations"][:, 0] == e["observations"][:, 0]
        assert same.all()
    non_terminal = ~ds["terminals"]
    np.testing.assert_array_equal(ds["next_observations"][non_terminal, 1], ds["observations"][non_terminal, 1] + 1)
    # The terminal transition is kept, its flag intact.
    assert ds["terminals"].sum() == 1


def test_odrl_file_with_stored_next_observations_splits_at_breaks(tmp_path):
    obs, nxt, act, rew, term, _ = chain_episodes([400, 700, 50], 17, 6, [False, False, False])
    path = tmp_path / "halfcheetah_gravity_0.5_medium.hdf5"
    write_h5(path, observations=obs, next_observations=nxt, actions=act, rewards=rew, terminals=term)
    ds = read_odrl(str(path))
    assert ds.metadata["task"] == "HalfCheetah-gravity-0.5"
    assert [len(e["rewards"]) for e in iter_episodes(ds)] == [400, 700, 50]
    np.testing.assert_array_equal(ds["next_observations"], nxt)


def test_odrl_names_round_trip():
    for task, quality in [("Hopper-kinematic-legjnt-medium", "medium"), ("Ant-friction-0.5", "expert"),
                          ("Walker2d-morph-torso-hard", "medium-expert")]:
        name = odrl_filename(task, quality)
        assert parse_odrl_filename(name) == (task, quality)
    assert odrl_filename("Ant-friction-0.5", "expert") == "ant_friction_0.5_expert.hdf5"
    with pytest.raises(ValueError, match="quality"):
        parse_odrl_filename("hopper_gravity_0.5_great.hdf5")


def test_missing_key_and_wrong_width_in_a_real_layout_file(tmp_path):
    obs, nxt, act, rew, term, tout = chain_episodes([5], 11, 3, [True])
    path = tmp_path / "hopper-medium-v2.hdf5"
    write_h5(path, observations=obs, actions=act, terminals=term)
    with pytest.raises(DatasetError, match=r"hopper-medium-v2.hdf5: missing key 'rewards'"):
        read_d4rl(str(path))
    path2 = tmp_path / "walker2d-medium-v2.hdf5"  # hopper-sized columns in a walker file
    write_h5(path2, observations=obs, next_observations=nxt, actions=act, rewards=rew, terminals=term, timeouts=tout)
    with pytest.raises(DatasetError, match=r"'observations' has width 11; task 'Walker2d-source' expects 17"):
        read_d4rl(str(path2))


def test_read_any_with_a_task_keeps_a_d4rl_file_a_source_file(tmp_path):
    # the data store calls read_any(path, task=...); a D4RL file must not come back as ODRL target data
    obs, nxt, act, rew, term, tout = chain_episodes([5, 7], 17, 6, [False, True])
    path = tmp_path / "halfcheetah-medium-v2.hdf5"
    write_h5(path, observations=obs, next_observations=nxt, actions=act, rewards=rew, terminals=term, timeouts=tout)
    ds = read_any(str(path), task="HalfCheetah-source")
    assert ds.metadata["kind"] == "source" and ds.metadata["origin"] == "d4rl"
    other = tmp_path / "my_data.hdf5"
    write_h5(other, observations=obs, next_observations=nxt, actions=act, rewards=rew, terminals=term, timeouts=tout)
    ds = read_any(str(other), task="HalfCheetah-gravity-0.5")
    assert ds.metadata["kind"] == "target" and ds.metadata["origin"] == "external"


def test_a_file_named_for_another_robot_or_world_is_refused(tmp_path):
    obs, nxt, act, rew, term, tout = chain_episodes([5, 7], 17, 6, [False, False])
    d4rl = tmp_path / "halfcheetah-medium-v2.hdf5"
    write_h5(d4rl, observations=obs, next_observations=nxt, actions=act, rewards=rew, terminals=term, timeouts=tout)
    # Walker2d has HalfCheetah's 17 / 6 sizes: only the name tells them apart
    with pytest.raises(DatasetError, match="a D4RL file of HalfCheetah .by its name., not of Walker2d-source"):
        read_d4rl(str(d4rl), task="Walker2d-source")
    odrl = tmp_path / odrl_filename("HalfCheetah-gravity-0.5", "medium")
    write_h5(odrl, observations=obs, actions=act, rewards=rew, terminals=term)
    with pytest.raises(DatasetError, match="an ODRL file of HalfCheetah-gravity-0.5 .by its name., not of "
                                           "HalfCheetah-gravity-2.0"):
        read_odrl(str(odrl), task="HalfCheetah-gravity-2.0")
    assert read_odrl(str(odrl), task="HalfCheetah-gravity-0.5").metadata["task"] == "HalfCheetah-gravity-0.5"


def test_a_file_with_no_episode_end_flags_is_flagged_and_split(tmp_path):
    obs, nxt, act, rew, term, tout = chain_episodes([2500], 17, 6, [False])
    tout[:] = False  # stored flags, none set: not one 2,500-step episode, the flags were never written
    path = tmp_path / "halfcheetah-medium-v2.hdf5"
    write_h5(path, observations=obs, next_observations=nxt, actions=act, rewards=rew, terminals=term, timeouts=tout)
    with pytest.warns(UserWarning, match="no terminal and no timeout flag set"):
        ds = read_d4rl(str(path))
    assert "flags_missing" in ds.metadata
    assert [len(e["rewards"]) for e in iter_episodes(ds)] == [1000, 1000, 500]
