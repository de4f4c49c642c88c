"""Collection end to end with a real SAC behaviour policy, determinism, and the data store."""

import os

import gymnasium
import numpy as np
import pytest
from safetensors.torch import save_file

import odrl_envs  # noqa: F401
from odrl_envs import collect
from odrl_envs.datasets import DatasetError, dataset_path, iter_episodes, load, read_dataset
from odrl_envs.datasets import behaviour as B
from odrl_envs.datasets import shipped as S
from odrl_envs.datasets.collection import BatchedActor, collect_source, collect_target, rollout
from odrl_envs.scores import normalized_score

ROBOT = "HalfCheetah"
SHIPPED = os.path.join(S.POLICY_DIR, ROBOT, S.WEIGHTS_FILE)


@pytest.fixture(scope="module")
def policy_dir(tmp_path_factory):
    """The shipped HalfCheetah policy once it exists; until then a freshly initialised SAC
    exported through the behaviour module's own checkpoint -> export path."""
    if os.path.exists(SHIPPED):
        return os.path.dirname(SHIPPED)
    root = tmp_path_factory.mktemp("policy")
    config = S.BehaviourConfig(robot=ROBOT, seed=0, buffer_size=1_000)
    run_dir = os.path.join(root, "run")
    os.makedirs(run_dir)
    model = S.build_sac(config, gymnasium.make(S.source_env_id(ROBOT)))
    state = {"wall_time_s": 0.0, "candidate": {"timesteps": 0, "score": 0.0, "returns": [0.0]}, "done": True}
    save_file(S.policy_tensors(model), os.path.join(run_dir, "candidate.safetensors"))
    B._save_checkpoint(run_dir, model, state)
    B.export_policy(config, run_dir, os.path.join(root, "export"))
    return os.path.join(root, "export")


@pytest.fixture(scope="module")
def source_2000(policy_dir):
    return collect_source(ROBOT, 2_000, seed=3, n_envs=2, policy_dir=policy_dir, progress=False)


def test_source_collection_end_to_end(source_2000, policy_dir, tmp_path):
    ds = source_2000
    assert ds.n_transitions == 2_000 and ds["observations"].shape == (2_000, 17) and ds["actions"].shape == (2_000, 6)
    # HalfCheetah never terminates: two envs give two whole 1000-step episodes ending in timeouts.
    episodes = list(iter_episodes(ds))
    assert [len(e["rewards"]) for e in episodes] == [1_000, 1_000]
    assert not ds["terminals"].any() and ds["timeouts"].sum() == 2
    # Successors inside an episode are the next stored observation.
    for e in episodes:
        np.testing.assert_array_equal(e["next_observations"][:-1], e["observations"][1:])
    meta = ds.metadata
    import mujoco

    assert meta["software"]["mujoco"] == mujoco.__version__ and set(meta["software"]) >= {"gymnasium", "numpy", "torch"}
    returns = [e["rewards"].astype(np.float64).sum() for e in episodes]
    assert meta["return_mean"] == pytest.approx(np.mean(returns), rel=1e-5)
    assert meta["normalized_score"] == pytest.approx(normalized_score("HalfCheetah-source", np.mean(returns)), rel=1e-5)
    assert meta["behaviour_sha256"] == S.file_sha256(os.path.join(policy_dir, S.WEIGHTS_FILE))
    assert meta["kind"] == "source" and meta["seed"] == 3 and meta["n_complete_episodes"] == 2
    # Actions are stochastic: not the policy's deterministic (tanh(mean)) actions.
    model, _ = S.load_behaviour_policy(ROBOT, policy_dir=policy_dir)
    mean_actions = BatchedActor(model, deterministic=True)(ds["observations"][:50])
    assert np.abs(mean_actions - ds["actions"][:50]).max() > 1e-2
    # Rewards and successors are the simulator's: replay the first steps of episode 0.
    env = gymnasium.make("HalfCheetah-source")
    obs, _ = env.reset(seed=3)
    np.testing.assert_allclose(obs, ds["observations"][0], atol=1e-6)
    for t in range(20):
        obs, reward, *_ = env.step(ds["actions"][t])
        np.testing.assert_allclose(obs, ds["next_observations"][t], atol=1e-4)
        assert reward == pytest.approx(ds["rewards"][t], rel=1e-4, abs=1e-5)
    # And it writes and reads back validated.
    path = str(tmp_path / "s.hdf5")
    from odrl_envs.datasets import write_dataset

    write_dataset(path, ds, ds.metadata)
    assert read_dataset(path, task="HalfCheetah-source").n_transitions == 2_000


def test_collection_is_deterministic_under_a_seed(source_2000, policy_dir):
    again = collect_source(ROBOT, 2_000, seed=3, n_envs=2, policy_dir=policy_dir, progress=False)
    for key in source_2000:
        np.testing.assert_array_equal(again[key], source_2000[key])
    other = collect_source(ROBOT, 2_000, seed=4, n_envs=2, policy_dir=policy_dir, progress=False)
    assert not np.array_equal(other["observations"], source_2000["observations"])


def test_budget_cut_mid_episode_is_marked_timeout():
    env = gymnasium.make("Hopper-source")
    low, high = env.action_space.low, env.action_space.high
    rng = np.random.default_rng(0)

    def random_policy(obs):  # Hopper falls within ~20-60 steps under random actions
        return rng.uniform(low, high, (len(obs), len(low))).astype(np.float32)

    arrays, stats = rollout(random_policy, "Hopper-source", 333, n_envs=3, seed=0, progress=False)
    assert len(arrays["rewards"]) == 333
    ends = arrays["terminals"] | arrays["timeouts"]
    assert ends[-1] and arrays["terminals"].sum() == len(stats["returns"])
    # Every episode ends with exactly one flag; the ones cut by the budget end as timeouts.
    for e in iter_episodes(arrays):
        assert (e["terminals"] | e["timeouts"]).sum() == 1 and (e["terminals"][-1] or e["timeouts"][-1])
    assert stats["n_cut_episodes"] >= 1
    assert arrays["timeouts"].sum() == stats["n_cut_episodes"]  # no time limit reached in 333 steps


def test_worker_processes_collect_exactly_what_one_process_does():
    # Hopper falls often, so episodes end at different steps in different workers; three workers
    # over seven envs split them unevenly. The merged data and the actor's generator afterwards
    # must equal the single-process ones bit for bit.
    model, _ = S.load_behaviour_policy("Hopper")
    one_actor, many_actor = BatchedActor(model, seed=5), BatchedActor(model, seed=5)
    one, one_stats = rollout(one_actor, "Hopper-source", 6_001, n_envs=7, seed=2, progress=False, workers=1)
    many, many_stats = rollout(many_actor, "Hopper-source", 6_001, n_envs=7, seed=2, progress=False, workers=3)
    assert one["terminals"].sum() >= 3  # the world ended episodes inside the budget
    for key in one:
        np.testing.assert_array_equal(many[key], one[key])
    np.testing.assert_array_equal(many_stats["returns"], one_stats["returns"])
    assert many_stats["n_cut_episodes"] == one_stats["n_cut_episodes"]
    assert np.array_equal(many_actor.generator.get_state().numpy(), one_actor.generator.get_state().numpy())


def test_worker_processes_pass_a_plain_row_wise_policy_what_one_process_passes():
    # A policy with its own numpy RNG and float64 arithmetic: each worker calls it on the full
    # batch, in the observations' own dtype, so its draws and rounding match one process.
    def make_policy():
        rng = np.random.default_rng(0)
        return lambda obs: np.clip(0.5 * rng.normal(size=(len(obs), 3)) + np.sin(obs[:, :3] * 1e6), -1, 1)

    one, _ = rollout(make_policy(), "Hopper-source", 1_001, n_envs=5, seed=1, progress=False, workers=1)
    many, _ = rollout(make_policy(), "Hopper-source", 1_001, n_envs=5, seed=1, progress=False, workers=2)
    assert one["terminals"].sum() >= 5
    for key in one:
        np.testing.assert_array_equal(many[key], one[key])


def test_a_failing_worker_is_reported_with_its_error():
    def broken_policy(obs):
        raise ValueError("policy exploded")

    with pytest.raises(RuntimeError, match="collection worker for Hopper-source failed(.|\n)*policy exploded"):
        rollout(broken_policy, "Hopper-source", 100, n_envs=2, progress=False, workers=2)


def test_a_worker_that_dies_without_sending_is_reported():
    def dying_policy(obs):  # runs in the worker process: it exits without a result or a traceback
        os._exit(3)

    with pytest.raises(RuntimeError, match="died before sending its data \\(exit code 3\\)"):
        rollout(dying_policy, "Hopper-source", 100, n_envs=2, progress=False, workers=2)


def test_default_workers_use_one_process_for_small_collections():
    from odrl_envs.datasets.collection import PARALLEL_MIN_TRANSITIONS, default_workers

    assert default_workers(5_000, 8) == 1
    assert default_workers(PARALLEL_MIN_TRANSITIONS, 1) == 1  # never more workers than envs
    assert 1 <= default_workers(1_000_000, 16) <= 16


@pytest.mark.skipif("HalfCheetah-gravity-0.5" not in gymnasium.registry, reason="target worlds not registered")
def test_target_collection_without_finetuning_acts_in_the_target_world(policy_dir):
    ds = collect_target("HalfCheetah-gravity-0.5", 1_000, finetune_steps=0, seed=0, policy_dir=policy_dir, progress=False)
    meta = ds.metadata
    assert meta["kind"] == "target" and meta["task"] == "HalfCheetah-gravity-0.5" and meta["finetune_steps"] == 0
    assert meta["quality_detail"]["finetune_steps"] == 0
    # The source policy as is: its weights hash equals the hash of the shipped tensors.
    model, _ = S.load_behaviour_policy(ROBOT, policy_dir=policy_dir)
    from odrl_envs.datasets.collection import _tensors_sha256

    assert meta["collecting_policy_sha256"] == _tensors_sha256(model)
    # Dynamics are the target's: replaying in the source world diverges, in the target it matches.
    target, source = gymnasium.make("HalfCheetah-gravity-0.5"), gymnasium.make("HalfCheetah-source")
    obs_t, _ = target.reset(seed=0)
    source.reset(seed=0)
    np.testing.assert_allclose(obs_t, ds["observations"][0], atol=1e-6)
    for t in range(30):
        o_t, *_ = target.step(ds["actions"][t])
        o_s, *_ = source.step(ds["actions"][t])
    np.testing.assert_allclose(o_t, ds["next_observations"][29], atol=1e-4)
    assert np.abs(o_s - ds["next_observations"][29]).max() > 1e-3


def test_store_builds_once_then_reads_and_never_overwrites_a_corrupt_file(policy_dir, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("ODRL_DATA_DIR", str(tmp_path))
    with pytest.raises(FileNotFoundError, match="collect source --robot HalfCheetah --transitions 1500"):
        load("HalfCheetah-gravity-0.5", "source", n_transitions=1_500, build=False)
    ds = load("HalfCheetah-gravity-0.5", "source", n_transitions=1_500, policy_dir=policy_dir, progress=False)
    path = dataset_path("HalfCheetah", "source", 1_500, 0)
    assert path.startswith(str(tmp_path)) and os.path.exists(path)
    assert "building the source dataset" in capsys.readouterr().err
    mtime = os.path.getmtime(path)
    again = load("HalfCheetah-source", "source", n_transitions=1_500, policy_dir=policy_dir)
    assert os.path.getmtime(path) == mtime and "building" not in capsys.readouterr().err
    np.testing.assert_array_equal(again["actions"], ds["actions"])
    # A user-supplied path is read, validated against the task, and nothing is built.
    assert load("HalfCheetah-gravity-0.5", "source", path=path).n_transitions == 1_500
    with pytest.raises(DatasetError, match="holds data of HalfCheetah-source .source., not of Hopper-source"):
        load("Hopper-gravity-0.5", "source", path=path)
    # Truncate the stored file: reported, left as it is, not rebuilt.
    blob = open(path, "rb").read()
    with open(path, "wb") as f:
        f.write(blob[: len(blob) // 3])
    with pytest.raises(DatasetError, match="delete .* to rebuild"):
        load("HalfCheetah-source", "source", n_transitions=1_500, policy_dir=policy_dir)
    assert os.path.getsize(path) == len(blob) // 3


def test_cli_source_prints_what_it_wrote_and_refuses_to_overwrite(policy_dir, tmp_path, capsys):
    out = str(tmp_path / "cli.hdf5")
    argv = ["source", "--robot", ROBOT, "--transitions", "1000", "--n-envs", "1", "--policy-dir", policy_dir, "--out", out]
    assert collect.main(argv) == 0
    printed = capsys.readouterr().out
    ds = read_dataset(out)
    assert out in printed and "1000 transitions, 1 episodes" in printed
    assert f"{ds.metadata['return_mean']:.1f}" in printed and "normalized score" in printed
    assert collect.main(argv) == 2  # one line, nothing overwritten
    assert "--overwrite" in capsys.readouterr().err
    assert read_dataset(out).metadata["content_sha256"] == ds.metadata["content_sha256"]
    assert read_dataset(out).metadata["software"] == ds.metadata["software"]  # provenance survives the file


def test_killing_the_parent_ends_its_collection_workers(tmp_path):
    import signal
    import subprocess
    import sys
    import time

    script = (
        "import numpy as np\n"
        "from odrl_envs.datasets.collection import rollout\n"
        "rollout(lambda obs: np.zeros((len(obs), 3)), 'Hopper-source', 10_000_000, n_envs=2, progress=False, "
        "workers=2)\n"
    )
    parent = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        children: list[int] = []
        deadline = time.time() + 60
        while time.time() < deadline and len(children) < 2:
            out = subprocess.run(["pgrep", "-P", str(parent.pid)], capture_output=True, text=True).stdout
            children = [int(p) for p in out.split()]
            time.sleep(0.2)
        assert len(children) == 2, "the workers never started"
        time.sleep(1.0)  # the workers are stepping their envs now
        parent.send_signal(signal.SIGKILL)
        parent.wait()
        deadline = time.time() + 10
        alive = children
        while time.time() < deadline and alive:
            alive = [c for c in alive if os.path.exists(f"/proc/{c}") and
                     open(f"/proc/{c}/stat").read().split(")")[1].split()[0] != "Z"]
            time.sleep(0.2)
        assert not alive, f"workers {alive} outlived their killed parent"
    finally:
        if parent.poll() is None:
            parent.kill()


def test_store_refuses_a_file_collected_by_another_behaviour_policy(policy_dir, tmp_path, monkeypatch):
    # A new shipped policy must not be silently paired with data its predecessor collected.
    import shutil

    from safetensors.torch import load_file, save_file

    monkeypatch.setenv("ODRL_DATA_DIR", str(tmp_path / "store"))
    mine = str(tmp_path / "policy")
    shutil.copytree(policy_dir, mine)
    ds = load("HalfCheetah", "source", n_transitions=1_000, policy_dir=mine, progress=False)
    assert load("HalfCheetah", "source", n_transitions=1_000, policy_dir=policy_dir)["actions"].shape == ds["actions"].shape
    tensors = load_file(os.path.join(mine, S.WEIGHTS_FILE))
    tensors["log_ent_coef"] = tensors["log_ent_coef"] + 1.0
    save_file(tensors, os.path.join(mine, S.WEIGHTS_FILE))
    with pytest.raises(DatasetError, match="collected by behaviour policy .* but the policy in use is .* delete the file"):
        load("HalfCheetah", "source", n_transitions=1_000, policy_dir=mine)


def test_a_task_with_a_shipped_target_world_policy_gets_its_medium_data_from_it(tmp_path, monkeypatch, capsys):
    # Hopper-gravity-0.5 ships a target-world medium policy, Walker2d-gravity-0.5 does not (it keeps
    # the fine-tuned source policy): the store's default medium data differ in policy and file, an
    # explicit fine-tuning still means the source policy.
    monkeypatch.setenv("ODRL_DATA_DIR", str(tmp_path))
    task = "Hopper-gravity-0.5"
    policy = S.shipped_target_policy(task)
    assert policy == os.path.join(S.POLICY_DIR, "targets", task) and S.shipped_target_policy("Walker2d-gravity-0.5") is None
    assert os.path.basename(dataset_path(task, "target", 300)) == f"{task}_n300_target-policy_seed0.hdf5"
    assert os.path.basename(dataset_path(task, "target", 300, finetune_steps=0)) == f"{task}_n300_ft0_seed0.hdf5"
    assert os.path.basename(dataset_path("Walker2d-gravity-0.5", "target", 300)) == "Walker2d-gravity-0.5_n300_ft15000_seed0.hdf5"
    with pytest.raises(FileNotFoundError, match=f"collect target --task {task} --transitions 300 --seed 0`"):
        load(task, "target", n_transitions=300, build=False)
    ds = load(task, "target", n_transitions=300, progress=False)
    meta = ds.metadata
    assert meta["finetune_steps"] == 0 and meta["quality"] == "medium"
    assert meta["behaviour_policy"]["env_id"] == task
    assert meta["behaviour_sha256"] == S.file_sha256(os.path.join(policy, S.WEIGHTS_FILE))
    # the CLI's default writes the same file's data
    out = tmp_path / "cli.hdf5"
    assert collect.main(["target", "--task", task, "--transitions", "300", "--out", str(out)]) == 0
    np.testing.assert_array_equal(read_dataset(str(out))["actions"], ds["actions"])
    band = meta["quality_detail"]["odrl_medium_band"]
    assert band == pytest.approx([100 / 3 - 8, 100 / 3 + 8])
    capsys.readouterr()
    # a file of the source policy as it is, put where the target-world policy's data belong, is refused
    source_as_is = load(task, "target", n_transitions=300, finetune_steps=0, progress=False)
    assert source_as_is.metadata["behaviour_policy"]["env_id"] == "Hopper-source"
    detail = source_as_is.metadata["quality_detail"]
    assert detail["in_odrl_medium_band"] == (band[0] <= detail["normalized_score"] <= band[1])
    # the fine-tuned (here: unchanged) source policy's data are told when they miss the band, with the way out
    assert ("outside ODRL's medium band" in capsys.readouterr().err) == (not detail["in_odrl_medium_band"])
    os.replace(dataset_path(task, "target", 300, finetune_steps=0), dataset_path(task, "target", 300))
    with pytest.raises(DatasetError, match="behaviour_policy.env_id='Hopper-source'; expected 'Hopper-gravity-0.5'"):
        load(task, "target", n_transitions=300)


def test_a_task_with_a_shipped_expert_policy_gets_its_expert_data_from_it(tmp_path, monkeypatch, capsys):
    # Hopper-kinematic-footjnt-easy ships a target-world expert policy: the store's and the CLI's
    # default expert data are its actions as it is, in a file of their own; a task without one keeps
    # the 300,000-step fine-tune, and a fine-tuning asked for still means the source policy
    monkeypatch.setenv("ODRL_DATA_DIR", str(tmp_path))
    task = "Hopper-kinematic-footjnt-easy"
    policy = S.shipped_target_policy(task, "expert")
    assert policy == os.path.join(S.POLICY_DIR, "experts", task)
    assert S.shipped_target_policy(task) is None and S.shipped_target_policy(task, "random") is None
    assert S.shipped_target_policy("Hopper-gravity-0.5", "expert") is None
    assert os.path.basename(dataset_path(task, "target", 300, quality="expert")) == f"{task}_expert_n300_target-policy_seed0.hdf5"
    assert os.path.basename(dataset_path(task, "target", 300, finetune_steps=10, quality="expert")) == \
        f"{task}_expert_n300_ft10_seed0.hdf5"
    # each quality's default fine-tuning, as load() builds it
    assert os.path.basename(dataset_path("Hopper-gravity-0.5", "target", 300, quality="expert")) == \
        "Hopper-gravity-0.5_expert_n300_ft300000_seed0.hdf5"
    assert os.path.basename(dataset_path("Hopper-gravity-0.5", "target", 300, quality="random")) == \
        "Hopper-gravity-0.5_random_n300_ft0_seed0.hdf5"
    ds = load(task, "target", n_transitions=300, quality="expert", progress=False)
    meta = ds.metadata
    assert meta["quality"] == "expert" and meta["finetune_steps"] == 0
    assert meta["behaviour_policy"]["env_id"] == task
    assert meta["behaviour_sha256"] == S.file_sha256(os.path.join(policy, S.WEIGHTS_FILE))
    assert meta["quality_detail"]["odrl_expert_band"] == [92.0, 108.0]
    # held to the band on its 30 episodes when it was made: no note on these 300 transitions
    assert "expert band" not in capsys.readouterr().err
    out = tmp_path / "cli.hdf5"
    assert collect.main(["target", "--task", task, "--quality", "expert", "--transitions", "300", "--out", str(out)]) == 0
    np.testing.assert_array_equal(read_dataset(str(out))["actions"], ds["actions"])
    # the task's medium data stay the fine-tuned source policy's (no medium policy ships for it)
    assert os.path.basename(dataset_path(task, "target", 300)) == f"{task}_n300_ft15000_seed0.hdf5"
