"""SB3 zips open without unpickling: rebuilt fields act like SB3's own load, tampered zips are refused."""

import base64
import json
import os
import pickle
import zipfile

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3 import PPO, SAC, TD3

import evaluate
from cedge_agent.learners.sb3_zip import UnsafeModelError, load_sb3_zip, pickle_globals


class _TouchMarker:
    """Unpickling this creates a file: the stand-in for an attacker's payload."""

    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        return (open, (self.path, "w"))


def _save(cls, path, **kw):
    model = cls("MlpPolicy", gym.make("Pendulum-v1"), policy_kwargs=dict(net_arch=[8, 8]), device="cpu", seed=0, **kw)
    model.save(path)
    return model


def _rewrite_data(src, dst, edit):
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for item in zin.infolist():
            raw = zin.read(item)
            if item.filename == "data":
                data = json.loads(raw)
                edit(data)
                raw = json.dumps(data).encode()
            zout.writestr(item, raw)


@pytest.mark.parametrize("cls", [SAC, TD3, PPO])
def test_rebuilt_model_acts_like_sb3_load(tmp_path, cls):
    path = str(tmp_path / "m.zip")
    _save(cls, path)
    ours, theirs = load_sb3_zip(path), cls.load(path, device="cpu")
    assert type(ours) is cls
    assert ours.observation_space == theirs.observation_space and ours.action_space == theirs.action_space
    obs = np.random.default_rng(0).standard_normal((5, 3)).astype(np.float32)
    np.testing.assert_array_equal(ours.predict(obs, deterministic=True)[0], theirs.predict(obs, deterministic=True)[0])
    assert ours.lr_schedule(0.5) == pytest.approx(theirs.lr_schedule(0.5))


def test_observation_space_payload_is_refused_and_never_runs(tmp_path):
    src, bad = str(tmp_path / "m.zip"), str(tmp_path / "bad.zip")
    marker = str(tmp_path / "marker")
    _save(SAC, src)
    payload = base64.b64encode(pickle.dumps(_TouchMarker(marker))).decode()
    _rewrite_data(src, bad, lambda d: d["observation_space"].__setitem__(":serialized:", payload))

    # the control: SB3's own loader runs the payload
    try:
        SAC.load(bad, device="cpu")
    except Exception:
        pass
    assert os.path.exists(marker)
    os.remove(marker)

    with pytest.raises(UnsafeModelError, match="observation_space.*io.open"):
        load_sb3_zip(bad)
    assert not os.path.exists(marker)
    # and through the CLI: one line, exit status 2, nothing run
    assert evaluate.main(["--model", bad, "--task", "HalfCheetah-gravity-0.5", "--episodes", "1", "--seeds", "0"]) == 2
    assert not os.path.exists(marker)


def test_unknown_pickled_field_is_refused_by_name(tmp_path):
    src, bad = str(tmp_path / "m.zip"), str(tmp_path / "bad.zip")
    _save(SAC, src)
    blob = base64.b64encode(pickle.dumps({"a": 1})).decode()
    _rewrite_data(src, bad, lambda d: d.__setitem__("author_extra", {":type:": "<class 'dict'>", ":serialized:": blob}))
    with pytest.raises(UnsafeModelError, match="'author_extra'"):
        load_sb3_zip(bad)


def test_policy_kwargs_class_outside_allowed_packages_is_refused(tmp_path):
    src, bad = str(tmp_path / "m.zip"), str(tmp_path / "bad.zip")
    _save(SAC, src)
    blob = base64.b64encode(pickle.dumps({"net_arch": [8, 8]})).decode()
    kwargs = {":type:": "<class 'dict'>", ":serialized:": blob, "net_arch": [8, 8],
              "activation_fn": "<class 'os.system'>"}
    _rewrite_data(src, bad, lambda d: d.__setitem__("policy_kwargs", kwargs))
    with pytest.raises(UnsafeModelError, match="os.system"):
        load_sb3_zip(bad)


def test_pickle_globals_reads_opcodes_without_running_them(tmp_path):
    marker = str(tmp_path / "never")
    refs = pickle_globals(pickle.dumps(_TouchMarker(marker)))
    assert ("io", "open") in refs and not os.path.exists(marker)
    assert ("gymnasium.spaces.box", "Box") in pickle_globals(pickle.dumps(gym.spaces.Box(-1, 1, (2,))))


def test_zip_bomb_and_garbage_are_refused_with_one_line(tmp_path):
    junk = tmp_path / "junk.zip"
    junk.write_bytes(b"not a zip at all")
    with pytest.raises(ValueError, match="not a Stable-Baselines3 model zip"):
        load_sb3_zip(str(junk))
    big = tmp_path / "big.zip"
    with zipfile.ZipFile(big, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("data", b" " * (17 * 2**20))  # compresses to a few KB, unpacks past the limit
    with pytest.raises(UnsafeModelError, match="'data' entry is 17.0 MiB"):
        load_sb3_zip(str(big))
