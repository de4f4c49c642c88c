"""Minari round trip: export a dataset, then a fresh process with only minari and odrl_envs reads the
same arrays and recovers a working environment; the store reads minari:// paths."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest

pytest.importorskip("minari")

from helpers import rollout_dataset  # noqa: E402

from odrl_envs import datasets  # noqa: E402


@pytest.fixture
def exported(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    arrays = rollout_dataset("Walker2d-gravity-0.5", n_episodes=3, ep_len=30, seed=0)
    path = str(tmp_path / "d.hdf5")
    datasets.write_dataset(path, arrays, {"task": "Walker2d-gravity-0.5", "kind": "target", "quality": "random"})
    ds = datasets.read_dataset(path)
    datasets.to_minari(ds)
    return ds, tmp_path


def test_a_fresh_process_reads_the_same_arrays_and_recovers_the_world(exported):
    ds, tmp_path = exported
    dataset_id = datasets.minari_id("Walker2d-gravity-0.5", "random")
    assert dataset_id == "odrl/walker2d-gravity-0_5/random-v0"
    np.savez(tmp_path / "expected.npz", **{k: ds[k] for k in ds})
    script = textwrap.dedent(f"""
        import json, numpy as np, minari, odrl_envs
        d = minari.load_dataset({dataset_id!r})
        eps = list(d.iterate_episodes())
        exp = np.load({str(tmp_path / "expected.npz")!r})
        obs = np.concatenate([e.observations[:-1] for e in eps])
        nxt = np.concatenate([e.observations[1:] for e in eps])
        same = all(np.array_equal(a, exp[k]) for a, k in (
            (obs, "observations"), (nxt, "next_observations"), (np.concatenate([e.actions for e in eps]), "actions"),
            (np.concatenate([e.rewards for e in eps]).astype(np.float32), "rewards"),
            (np.concatenate([e.terminations for e in eps]), "terminals"),
            (np.concatenate([e.truncations for e in eps]), "timeouts")))
        env = d.recover_environment()
        env.reset(seed=0)
        _, r, *_ = env.step(env.action_space.sample())
        print(json.dumps({{"same": bool(same), "reward": float(r), "spec": str(d.spec.env_spec.kwargs),
                          "min": d.storage.metadata["ref_min_score"]}}))
    """)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120,
                         env={**__import__("os").environ})
    assert out.returncode == 0, out.stderr[-2000:]
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["same"] and np.isfinite(result["reward"])
    assert "/" not in result["spec"]  # no absolute XML path in the spec: portable


def test_from_minari_and_the_store_give_the_dataset_back_and_check_the_task(exported):
    ds, _ = exported
    dataset_id = datasets.minari_id("Walker2d-gravity-0.5", "random")
    back = datasets.load("Walker2d-gravity-0.5", kind="target", path=f"minari://{dataset_id}")
    for k in ds:
        np.testing.assert_array_equal(back[k], ds[k])
    assert back.metadata["content_sha256"] == ds.metadata["content_sha256"]
    with pytest.raises(datasets.DatasetError, match="holds data of Walker2d-gravity-0.5, not of Walker2d-gravity-2.0"):
        datasets.from_minari(dataset_id, task="Walker2d-gravity-2.0")
    with pytest.raises(datasets.DatasetError, match="exists"):
        datasets.to_minari(ds)  # never overwritten silently
    with pytest.raises(FileNotFoundError, match="nothing is downloaded"):
        datasets.from_minari("odrl/walker2d-gravity-0_5/expert-v0")


def test_a_failed_export_leaves_no_directory_that_breaks_listing(exported, monkeypatch):
    import minari

    ds, _ = exported
    with monkeypatch.context() as m:
        m.setattr(minari, "create_dataset_from_buffers", _failing_create)
        with pytest.raises(RuntimeError, match="disk full"):
            datasets.to_minari(ds, dataset_id="odrl/walker2d-gravity-0_5/broken-v0")
    assert "odrl/walker2d-gravity-0_5/broken-v0" not in minari.list_local_datasets()
    assert datasets.minari_id("Walker2d-gravity-0.5", "random") in minari.list_local_datasets()


def _failing_create(dataset_id, *args, **kwargs):
    """Minari's create writes its directory, then fails (as on a full disk)."""
    import os

    from minari.storage import get_dataset_path

    os.makedirs(os.path.join(str(get_dataset_path()), *dataset_id.split("/"), "data"), exist_ok=True)
    raise RuntimeError("disk full")
