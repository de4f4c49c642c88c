"""Crafted SB3 zips, as a hostile or careless sharer would make them: each is refused with one line
naming the zip (nothing unpickled, nothing large allocated), and genuine zips still load."""

import base64
import io
import json
import os
import pickle
import stat
import sys
import threading
import warnings
import zipfile

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3 import PPO, SAC, TD3
from stable_baselines3.common.noise import NormalActionNoise

import evaluate
from cedge_agent.experiments.pipeline import load_agent
from cedge_agent.learners.sb3_zip import MAX_SPACE_ENTRIES, UnsafeModelError, load_sb3_zip


class _TouchMarker:
    """Unpickling this creates a file: the stand-in for an attacker's payload."""

    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        return (open, (self.path, "w"))


@pytest.fixture(scope="module")
def sac_zip(tmp_path_factory):
    path = str(tmp_path_factory.mktemp("sac") / "sac.zip")
    SAC("MlpPolicy", gym.make("Pendulum-v1"), policy_kwargs={"net_arch": [8]}, device="cpu", seed=0).save(path)
    return path


@pytest.fixture
def no_big_layers(monkeypatch):
    """Fail instead of allocating: a network layer of more than 10M weights is what a bound must stop."""
    init = torch.nn.Linear.__init__

    def guarded(self, in_features, out_features, *args, **kw):
        assert in_features * out_features <= 10**7, f"allocated a {in_features}x{out_features} layer"
        init(self, in_features, out_features, *args, **kw)

    monkeypatch.setattr(torch.nn.Linear, "__init__", guarded)


def _entries(path):
    with zipfile.ZipFile(path) as zf:
        return [(info.filename, zf.read(info)) for info in zf.infolist()]


def _write(dst, entries):
    """A zip of (name or ZipInfo, bytes), duplicates and all."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # zipfile warns on a duplicate name, which is the point
        with zipfile.ZipFile(dst, "w") as zf:
            for name, raw in entries:
                zf.writestr(name, raw)
    return str(dst)


def _with_data(src, dst, edit):
    out = []
    for name, raw in _entries(src):
        if name == "data":
            data = json.loads(raw)
            edit(data)
            raw = json.dumps(data).encode()
        out.append((name, raw))
    return _write(dst, out)


def _with_entry(src, dst, name, raw):
    return _write(dst, [(n, raw if n == name else r) for n, r in _entries(src)])


def test_a_second_data_entry_is_refused_and_its_payload_never_runs(sac_zip, tmp_path):
    marker = str(tmp_path / "marker")
    entries = _entries(sac_zip)
    data = json.loads(dict(entries)["data"])
    data["observation_space"][":serialized:"] = base64.b64encode(pickle.dumps(_TouchMarker(marker))).decode()
    bad = _write(tmp_path / "bad.zip", [*entries, ("data", json.dumps(data).encode())])

    # the control: SB3 reads the last 'data' entry, and runs the payload
    try:
        SAC.load(bad, device="cpu")
    except Exception:
        pass
    assert os.path.exists(marker)
    os.remove(marker)

    with pytest.raises(UnsafeModelError, match="two entries are named 'data'"):
        load_sb3_zip(bad)
    assert not os.path.exists(marker)
    assert evaluate.main(["--model", bad, "--task", "HalfCheetah-gravity-0.5", "--episodes", "1", "--seeds", "0"]) == 2
    assert not os.path.exists(marker)


@pytest.mark.parametrize("name, words", [
    ("../escape.txt", "climbs out"),
    ("/etc/cron.d/job", "absolute path"),
    ("C:evil.pth", "absolute path"),
    ("..\\escape.txt", "climbs out"),
    ("sub/policy.pth", "flat entry names"),
    ("__class__.pth", "does not name an attribute"),
])
def test_entry_names_that_leave_a_folder_or_steer_the_load_are_refused(sac_zip, tmp_path, name, words):
    bad = _write(tmp_path / "bad.zip", [*_entries(sac_zip), (name, b"x")])
    with pytest.raises(UnsafeModelError, match=words):
        load_sb3_zip(bad)


@pytest.mark.parametrize("kind, words", [(stat.S_IFLNK, "is a symlink"), (stat.S_IFDIR, "not a regular file")])
def test_symlink_and_other_non_file_members_are_refused(sac_zip, tmp_path, kind, words):
    info = zipfile.ZipInfo("link")
    info.create_system = 3  # unix: the mode bits below are read
    info.external_attr = (kind | 0o777) << 16
    bad = _write(tmp_path / "bad.zip", [*_entries(sac_zip), (info, b"/etc/passwd")])
    with pytest.raises(UnsafeModelError, match=words):
        load_sb3_zip(bad)


@pytest.mark.parametrize("edit, words", [
    (lambda d: d["policy_kwargs"].update(net_arch=[40000, 40000]), "layer width 40000"),
    (lambda d: d["policy_kwargs"].update(net_arch={"pi": [8], "qf": [50000]}), "layer width 50000"),
    (lambda d: d["policy_kwargs"].update(net_arch=[8] * 17), "17 hidden layers"),
    (lambda d: d["policy_kwargs"].update(net_arch=[4096] * 8), "parameters"),
    (lambda d: d["policy_kwargs"].update(n_critics=10_000), "n_critics"),
    (lambda d: d["observation_space"].update(_shape=[2**17], low="-1.0", high="1.0") or d.update(buffer_size=10),
     "Box of 131,072 entries"),
    (lambda d: d["action_space"].update(_shape=[1000, 1000], low="-1.0", high="1.0"), "Box of 1,000,000 entries"),
    (lambda d: d["observation_space"].update(_shape=[2**40, 0], low="-1.0", high="1.0"), "Box of 0 entries"),
    (lambda d: d.update(buffer_size=10**12), "buffer"),
    (lambda d: d.update(n_envs=10**6), "n_envs"),
])
def test_declared_sizes_are_bounded_before_anything_is_allocated(sac_zip, tmp_path, no_big_layers, edit, words):
    bad = _with_data(sac_zip, tmp_path / "bad.zip", edit)
    with pytest.raises(UnsafeModelError, match=words):
        load_sb3_zip(bad)


def test_a_discrete_space_as_sb3_writes_it_loads(tmp_path):
    path = str(tmp_path / "ppo.zip")
    PPO("MlpPolicy", gym.make("CartPole-v1"), policy_kwargs={"net_arch": [8]}, n_steps=64, device="cpu", seed=0).save(path)
    with zipfile.ZipFile(path) as zf:
        assert json.loads(zf.read("data"))["action_space"]["n"] == "2"  # SB3 writes n as a string
    ours, theirs = load_sb3_zip(path), PPO.load(path, device="cpu")
    assert ours.action_space == theirs.action_space == gym.spaces.Discrete(2)
    obs = np.random.default_rng(0).standard_normal((6, 4)).astype(np.float32)
    np.testing.assert_array_equal(ours.predict(obs, deterministic=True)[0], theirs.predict(obs, deterministic=True)[0])
    # a Discrete n beyond the bound is refused by name
    bad = _with_data(path, tmp_path / "bad.zip", lambda d: d["action_space"].update(n=str(10 * MAX_SPACE_ENTRIES)))
    with pytest.raises(UnsafeModelError, match="Discrete n"):
        load_sb3_zip(bad)


@pytest.mark.parametrize("cls, kw", [
    (SAC, {"learning_starts": 10}),
    (TD3, {"learning_starts": 10, "action_noise": NormalActionNoise(np.zeros(1), 0.1 * np.ones(1))}),
])
def test_a_trained_zip_loads_and_trains_on(tmp_path, cls, kw):
    """After learn(), SB3 also pickles where training left off (last observations, episode logs) and
    the exploration noise: inference never reads the first, the second is stated beside its pickle."""
    path = str(tmp_path / "m.zip")
    model = cls("MlpPolicy", gym.make("Pendulum-v1"), policy_kwargs={"net_arch": [8]}, device="cpu", seed=0, **kw)
    model.learn(40)
    model.save(path)
    ours, theirs = load_sb3_zip(path), cls.load(path, device="cpu")
    obs = np.random.default_rng(0).standard_normal((5, 3)).astype(np.float32)
    np.testing.assert_array_equal(ours.predict(obs, deterministic=True)[0], theirs.predict(obs, deterministic=True)[0])
    if "action_noise" in kw:
        np.testing.assert_array_equal(ours.action_noise._sigma, kw["action_noise"]._sigma)
    ours.set_env(gym.make("Pendulum-v1"))
    ours.learn(20, reset_num_timesteps=False)


def test_deeply_nested_data_json_is_refused_with_one_line(sac_zip, tmp_path):
    deep = "[" * 20_000 + "]" * 20_000
    raw = dict(_entries(sac_zip))["data"].decode()
    bad = _with_entry(sac_zip, tmp_path / "bad.zip", "data", ('{"deep": ' + deep + ", " + raw[1:]).encode())
    with pytest.raises(ValueError, match="'data' entry: JSON nested 20001 levels deep"):
        load_sb3_zip(bad)


def _pth(obj):
    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


def _policy_state(sac_zip):
    return torch.load(io.BytesIO(dict(_entries(sac_zip))["policy.pth"]), weights_only=True)


def _inner_duplicate(sac_zip):
    """policy.pth with a second data.pkl: torch's reader and zipfile could each take another one."""
    raw = dict(_entries(sac_zip))["policy.pth"]
    inner = _entries(io.BytesIO(raw))
    pkl = next(n for n, _ in inner if n.endswith("/data.pkl"))
    buf = io.BytesIO()
    _write(buf, [*inner, (pkl, pickle.dumps({}, protocol=2))])
    return buf.getvalue()


def _flipped(sac_zip):
    """policy.pth with one byte of a tensor record changed (the record's checksum no longer holds)."""
    raw = bytearray(dict(_entries(sac_zip))["policy.pth"])
    with zipfile.ZipFile(io.BytesIO(bytes(raw))) as zf:
        info = next(i for i in zf.infolist() if "/data/" in i.filename and i.file_size >= 8)
        local = raw[info.header_offset + 26:info.header_offset + 30]  # the local header's name and extra lengths
        start = info.header_offset + 30 + int.from_bytes(local[:2], "little") + int.from_bytes(local[2:], "little")
    raw[start + 2] ^= 0xFF
    return bytes(raw)


@pytest.mark.parametrize("make, words", [
    (lambda z, m: pickle.dumps(_TouchMarker(m)), "not a PyTorch tensor archive"),
    (lambda z, m: _pth({"actor.latent_pi.0.weight": _TouchMarker(m)}), "references .*open"),
    (lambda z, m: dict(_entries(z))["policy.pth"][:2000], "not a PyTorch tensor archive"),
    (lambda z, m: _flipped(z), "fails its checksum"),
    (lambda z, m: _inner_duplicate(z), "duplicate entry names"),
    (lambda z, m: _pth({k: torch.zeros(v.shape[::-1] + (2,)) for k, v in _policy_state(z).items()}), "could not build"),
])
def test_bad_pth_entries_are_one_line_errors_and_never_run(sac_zip, tmp_path, make, words):
    marker = str(tmp_path / "marker")
    bad = _with_entry(sac_zip, tmp_path / "bad.zip", "policy.pth", make(sac_zip, marker))
    with pytest.raises(ValueError, match=words):
        load_sb3_zip(bad)
    assert not os.path.exists(marker)


@pytest.mark.parametrize("kwargs", [{"optimizer_kwargs": {"lr": "fast"}}, {"optimizer_kwargs": {"no_such": 1}},
                                    {"no_such_policy_kwarg": 1}])
def test_odd_policy_kwargs_are_one_line_errors(sac_zip, tmp_path, kwargs):
    bad = _with_data(sac_zip, tmp_path / "bad.zip", lambda d: d["policy_kwargs"].update(kwargs))
    with pytest.raises(ValueError, match=f"{bad}: Stable-Baselines3 could not build"):
        load_sb3_zip(bad)


def test_non_finite_weights_are_refused_at_load_naming_the_tensor(sac_zip, tmp_path):
    state = _policy_state(sac_zip)
    state["actor.mu.weight"][0, 0] = float("nan")
    bad = _with_entry(sac_zip, tmp_path / "bad.zip", "policy.pth", _pth(state))
    with pytest.raises(ValueError, match="'policy.pth'.*tensor 'actor.mu.weight' holds non-finite"):
        load_sb3_zip(bad)
    variables = _with_entry(sac_zip, tmp_path / "inf.zip", "pytorch_variables.pth",
                            _pth({"log_ent_coef": torch.tensor([float("inf")])}))
    with pytest.raises(ValueError, match="tensor 'log_ent_coef' holds non-finite"):
        load_sb3_zip(variables)


def test_fields_sb3_never_saves_are_refused(sac_zip, tmp_path, monkeypatch):
    """SB3 hands a stored 'env' to gymnasium.make, which imports the module a 'module:Env' id names."""
    marker = tmp_path / "imported"
    (tmp_path / "cedge_campaign_env.py").write_text(f"open({str(marker)!r}, 'w').close()\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    bad = _with_data(sac_zip, tmp_path / "bad.zip", lambda d: d.update(env="cedge_campaign_env:Nothing-v0"))
    try:  # the control: SB3 imports it
        SAC.load(bad, device="cpu")
    except Exception:
        pass
    assert marker.exists()
    marker.unlink()
    sys.modules.pop("cedge_campaign_env", None)
    with pytest.raises(UnsafeModelError, match="field 'env' is never saved"):
        load_sb3_zip(bad)
    assert not marker.exists()
    shadow = _with_data(sac_zip, tmp_path / "shadow.zip", lambda d: d.update(predict=1))
    with pytest.raises(UnsafeModelError, match="would replace the model's method predict"):
        load_sb3_zip(shadow)


def test_a_fifo_is_refused_without_blocking(tmp_path):
    fifo = str(tmp_path / "model.zip")
    os.mkfifo(fifo)
    errors = []

    def load():
        for fn in (load_sb3_zip, load_agent):
            try:
                fn(fifo)
            except ValueError as exc:
                errors.append(str(exc))

    t = threading.Thread(target=load, daemon=True)
    t.start()
    t.join(10)
    if t.is_alive():  # a reader blocked in open(): a writer end lets it go, then the test fails
        os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))
        t.join(10)
        pytest.fail("opening a FIFO as a model zip blocked")
    assert len(errors) == 2 and all("not a regular file" in e for e in errors)
