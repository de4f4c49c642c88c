"""Every setting checked before any work; crafted or damaged files refused before allocation; shared
caches resumable by any run that needs them."""

from __future__ import annotations

import dataclasses
import json
import os

import pytest
import torch
from helpers import rollout_dataset, smoke_planner

import train
from cedge_agent import CEDGEPlanner
from cedge_agent.experiments.configs import apply_overrides
from cedge_agent.experiments.presets import RunSpec, resolve_config
from cedge_agent.models.diffusion import TrajectoryPrior
from cedge_agent.models.energies import train_energies
from cedge_agent.training import prior as prior_training
from cedge_agent.training.prior import train_prior

pytestmark = pytest.mark.usefixtures("single_thread")


@pytest.mark.parametrize("override, field", [
    ("cedge.prior.base_channels=4000", "base_channels"),
    ("cedge.prior.steps=0", "steps"),
    ("cedge.prior.batch_size=-3", "batch_size"),
    ("cedge.prior.n_timesteps=-1", "n_timesteps"),
    ("cedge.prior.dtype=float16", "dtype"),
    ("cedge.energy.return_target=episode", "return_target"),
    ("cedge.energy.steps=-10", "steps"),
    ("cedge.guidance.n_candidates=100000000", "n_candidates"),
    ("cedge.guidance.guidance_scale=nan", "guidance_scale"),
    ("cedge.guidance.temperature=inf", "temperature"),
    ("cedge.guidance.temperature=-0.5", "temperature"),
    ("cedge.guidance.form=gradient", "form"),
    ("eval.max_episode_steps=-5", "max_episode_steps"),
    ("eval.episodes=0", "episodes"),
    ("planner_replan_every=0", "planner_replan_every"),
    ("planner_replan_every=9", "planner_replan_every"),  # longer than the H = 4 plan
    ("iql.lr=inf", "lr"),
    ("iql.max_steps=0", "max_steps"),
    ("synthetic.keep_domain=nan", "keep_domain"),
    ("reward.steps=0", "steps"),
    ("data.source_transitions=0", "source_transitions"),
    ("iql.hidden_dim=32.5", "hidden_dim"),
    ("iql.seed=-1", "seed"),
    ("td3bc.policy_freq=0", "policy_freq"),
    ("td3bc.batch_size=0", "batch_size"),
    ("bosa.ensemble=0", "ensemble"),
    ("mobody.rollout_horizon=0", "rollout_horizon"),
])
def test_bad_settings_are_refused_naming_the_field(override, field):
    config = resolve_config(RunSpec(task="HalfCheetah-gravity-0.5", method="cedge-planner", preset="smoke"))
    with pytest.raises(ValueError, match=rf"override '{override.split('=')[0]}'.*{field}"):
        apply_overrides(config, [override])


def test_none_overrides_an_optional_field_that_holds_a_value_and_not_a_required_one():
    # cpu preset: guidance_clip holds 0.1 and an overridden warmup_steps a number; "none" turns
    # them off; a required int refuses it
    config = resolve_config(RunSpec(task="HalfCheetah-gravity-0.5", method="cedge-policy", preset="cpu"))
    config = apply_overrides(config, ["cedge.energy.warmup_steps=50"])
    assert config.cedge.guidance.guidance_clip == 0.1 and config.cedge.energy.warmup_steps == 50
    out = apply_overrides(config, ["cedge.guidance.guidance_clip=none", "cedge.energy.warmup_steps=null"])
    assert out.cedge.guidance.guidance_clip is None and out.cedge.energy.warmup_steps is None
    with pytest.raises(ValueError, match=r"override 'cedge.energy.steps'.*cannot use 'none'"):
        apply_overrides(config, ["cedge.energy.steps=none"])


@pytest.mark.parametrize("section, values", [
    ("iql", {"hidden_dim": 32.5}), ("iql", {"batch_size": True}), ("iql", {"compile": "no"}),
    ("td3bc", {"max_steps": 1.5}), ("bosa", {"hidden_dim": "256"}), ("mobody", {"policy_freq": 1.5}),
])
def test_learner_config_files_with_wrong_types_are_refused(section, values, tmp_path):
    from cedge_agent.experiments.configs import apply_config_dict

    config = resolve_config(RunSpec(task="HalfCheetah-gravity-0.5", method="iql", preset="smoke"))
    with pytest.raises(ValueError, match=f"wrong type for {next(iter(values))}"):
        apply_config_dict(config, {section: values}, "test.json")


def test_a_robot_that_contradicts_the_task_is_refused():
    with pytest.raises(ValueError, match="cedge.robot='Hopper' contradicts the task HalfCheetah-gravity-0.5"):
        resolve_config(RunSpec(task="HalfCheetah-gravity-0.5", method="cedge-planner", preset="smoke"),
                       ["cedge.robot=Hopper"])


def test_print_config_and_cli_numbers_are_validated(capsys):
    base = ["--task", "HalfCheetah-gravity-0.5", "--method", "cedge-planner", "--preset", "smoke", "--print-config"]
    assert train.main(base) == 0
    capsys.readouterr()
    assert train.main([*base, "--set", "eval.max_episode_steps=-1"]) == 2
    assert "max_episode_steps" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        train.main([*base, "--threads", "0"])
    assert "--threads" in capsys.readouterr().err


@pytest.fixture(scope="module")
def saved_planner(tmp_path_factory):
    d = tmp_path_factory.mktemp("validation")
    planner, src, cfg = smoke_planner(str(d / "run"))
    planner.save(str(d / "planner"))
    return d, src, cfg


def _edit_json(path, edit):
    with open(path) as f:
        meta = json.load(f)
    edit(meta)
    with open(path, "w") as f:
        json.dump(meta, f)


def test_crafted_sizes_in_prior_and_planner_files_are_refused(saved_planner, tmp_path):
    import shutil

    d, _, _ = saved_planner
    bad = tmp_path / "planner"
    shutil.copytree(d / "planner", bad)
    _edit_json(bad / "planner.json", lambda m: m["guidance"].__setitem__("n_candidates", 100_000_000))
    with pytest.raises(ValueError, match="planner.json.*n_candidates must be in"):
        CEDGEPlanner.load(str(bad))
    shutil.rmtree(bad)
    shutil.copytree(d / "planner", bad)
    _edit_json(bad / "prior" / "prior.json", lambda m: m["config"].__setitem__("base_channels", 4000))
    with pytest.raises(ValueError, match="prior.json.*base_channels must be in"):
        CEDGEPlanner.load(str(bad))
    _edit_json(bad / "prior" / "prior.json", lambda m: (m["config"].__setitem__("base_channels", 8),
                                                         m.__setitem__("obs_dim", 10**9)))
    with pytest.raises(ValueError, match="prior.json.*obs_dim"):
        TrajectoryPrior.load(str(bad / "prior"))


def test_damaged_json_and_safetensors_give_one_line_naming_the_file(saved_planner, tmp_path):
    import shutil

    d, _, _ = saved_planner
    bad = tmp_path / "planner"
    shutil.copytree(d / "planner", bad)
    (bad / "planner.json").write_text('{"kind": "cedge-planner", ')
    with pytest.raises(ValueError, match=r"planner\.json: not valid JSON"):
        CEDGEPlanner.load(str(bad))
    tensors = bad / "prior" / "prior.safetensors"
    tensors.write_bytes(tensors.read_bytes()[:100])
    with pytest.raises(ValueError, match=r"prior\.safetensors: not a readable safetensors file"):
        TrajectoryPrior.load(str(bad / "prior"))


def test_a_killed_prior_resumes_under_any_guidance_and_equals_an_uninterrupted_one(saved_planner, tmp_path,
                                                                                   monkeypatch):
    d, src, cfg = saved_planner
    uninterrupted = TrajectoryPrior.load(str(d / "run" / "prior"))
    real_loss, calls = prior_training.prior_loss, {"n": 0}

    def killed_after_the_first_checkpoint(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] > cfg.prior.ckpt_every:
            raise KeyboardInterrupt  # the process dies here
        return real_loss(*args, **kwargs)

    monkeypatch.setattr(prior_training, "prior_loss", killed_after_the_first_checkpoint)
    with pytest.raises(KeyboardInterrupt):
        train_prior(src, cfg, str(tmp_path), progress=False)
    assert os.path.exists(tmp_path / "prior_ckpt.pt") and not os.path.exists(tmp_path / "prior" / "prior.json")
    monkeypatch.setattr(prior_training, "prior_loss", real_loss)
    # the next run has other guidance and energy settings: they do not change the prior, so it resumes
    other = dataclasses.replace(cfg, guidance=dataclasses.replace(cfg.guidance, n_candidates=4, guidance_scale=0.3),
                                energy=dataclasses.replace(cfg.energy, steps=7))
    resumed = train_prior(src, other, str(tmp_path), progress=False)
    assert resumed.content_hash() == uninterrupted.content_hash()


def test_non_finite_energy_loss_stops_before_anything_is_saved(saved_planner, tmp_path):
    d, src, cfg = saved_planner
    prior = TrajectoryPrior.load(str(d / "run" / "prior"))
    trg = rollout_dataset(n_episodes=2, ep_len=40, seed=10)
    trg["rewards"] = trg["rewards"] * 1e37  # finite, but its returns overflow float32
    with pytest.raises(FloatingPointError, match="energy training"):
        train_energies(src, trg, prior, cfg, str(tmp_path), progress=False)
    assert not os.path.exists(tmp_path / "energies_ckpt.pt") and not os.path.exists(tmp_path / "energies")
    assert torch.isfinite(prior.norm_mean).all()


def test_extreme_inputs_give_a_clear_error_or_finite_clipped_actions(saved_planner):
    import numpy as np

    from odrl_envs import make_shifted

    d, src, _ = saved_planner
    planner = CEDGEPlanner.load(str(d / "planner"))
    with pytest.raises(ValueError, match="batch is empty"):
        planner.predict(np.zeros((0, 17), np.float32))
    with pytest.raises(ValueError, match="NaN/inf"):
        planner.predict(np.full(17, np.nan))
    far = np.full((2, 17), 1e30, np.float32)  # finite, absurdly far from the data
    act, _ = planner.predict(far, deterministic=True)
    assert np.isfinite(act).all() and (act >= -1).all() and (act <= 1).all()
    for factor in (1e9, 1e-9, float("nan"), -2.0):
        with pytest.raises(ValueError, match="gravity"):
            make_shifted("HalfCheetah", gravity=factor)


def test_offline_learners_refuse_empty_and_non_finite_observations():
    import numpy as np

    from cedge_agent.learners.iql import IQL
    from cedge_agent.learners.td3bc import TD3BC

    for learner in (IQL(3, 1), TD3BC(3, 1)):
        with pytest.raises(ValueError, match="batch is empty"):
            learner.predict(np.zeros((0, 3), np.float32))
        with pytest.raises(ValueError, match="NaN/inf"):
            learner.predict(np.array([1.0, np.inf, 0.0]))
        assert np.isfinite(learner.predict(np.full(3, 1e30, np.float32))[0]).all()


def test_config_files_round_trip_overlay_the_preset_and_refuse_unknown_fields(tmp_path, capsys):
    base = ["--task", "HalfCheetah-gravity-0.5", "--method", "cedge-planner", "--print-config"]
    assert train.main([*base, "--preset", "cpu"]) == 0
    printed = capsys.readouterr().out
    (tmp_path / "cpu.json").write_text(printed)
    # the cpu config printed, then read on top of another preset, is the cpu config again
    assert train.main([*base, "--preset", "smoke", "--config", str(tmp_path / "cpu.json")]) == 0
    assert json.loads(capsys.readouterr().out) == json.loads(printed)
    (tmp_path / "c.toml").write_text("[cedge.prior]\nsteps = 1234\ndim_mults = [1, 2, 2]\n[eval]\nepisodes = 3\n")
    assert train.main([*base, "--preset", "smoke", "--config", str(tmp_path / "c.toml"),
                       "--set", "eval.episodes=4"]) == 0
    cfg = json.loads(capsys.readouterr().out)
    assert cfg["cedge"]["prior"]["steps"] == 1234 and cfg["cedge"]["prior"]["dim_mults"] == [1, 2, 2]
    assert cfg["eval"]["episodes"] == 4  # --set applies on top of the file
    (tmp_path / "bad.toml").write_text("[iql]\nfoo = 1\n")
    assert train.main([*base, "--config", str(tmp_path / "bad.toml")]) == 2
    assert "unknown field 'iql.foo'" in capsys.readouterr().err
    (tmp_path / "range.json").write_text('{"cedge": {"guidance": {"n_candidates": 100000000}}}')
    assert train.main([*base, "--config", str(tmp_path / "range.json")]) == 2
    assert "n_candidates must be in" in capsys.readouterr().err


def test_training_scalars_are_mirrored_to_tensorboard(tmp_path):
    pytest.importorskip("tensorboard")
    import shutil

    import numpy as np
    from helpers import bandit
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from cedge_agent.learners.iql import IQLConfig, train_iql

    cfg = IQLConfig(hidden_dim=16, batch_size=32, max_steps=30, log_every=10, checkpoint_every=10, eval_every=0)
    train_iql([bandit(200, 0)], tmp_path, cfg, progress=False, export=False, stop_at_step=20)
    shutil.copy(tmp_path / "checkpoint.pt", tmp_path / "at20.pt")
    train_iql([bandit(200, 0)], tmp_path, cfg, progress=False, export=False)  # logs step 30
    # as if the run had died after logging step 30 but before its checkpoint: back to step 20
    shutil.copy(tmp_path / "at20.pt", tmp_path / "checkpoint.pt")
    train_iql([bandit(200, 0)], tmp_path, cfg, progress=False, export=False)  # resumed: the old step 30 purged
    acc = EventAccumulator(str(tmp_path / "tb"))
    acc.Reload()
    assert {"iql/q_loss", "iql/v_loss", "iql/actor_loss"} <= set(acc.Tags()["scalars"])
    events = acc.Scalars("iql/q_loss")
    assert [e.step for e in events] == [10, 20, 30]
    rows = list(np.genfromtxt(tmp_path / "log.csv", delimiter=",", names=True))
    assert [float(e.value) for e in events] == pytest.approx([float(r["q_loss"]) for r in rows], rel=1e-6)


def test_atomic_writes_give_files_the_mode_open_would(tmp_path):
    from odrl_envs.atomic import atomic_write_text

    mask = os.umask(0o022)
    try:
        path = atomic_write_text(str(tmp_path / "shared.json"), "{}")
    finally:
        os.umask(mask)
    assert os.stat(path).st_mode & 0o777 == 0o666 & ~0o022  # readable by others, as a shared cache must be
