"""Synthetic data: terminal rules vs gymnasium, exact two-stage filtering, segment cutting, generation."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest

import odrl_envs  # noqa: F401
from cedge_agent.sampling.synthetic import (
    SyntheticConfig,
    generate_synthetic,
    n_kept,
    segments_to_transitions,
    terminal_rule,
    two_stage_filter,
)


@pytest.mark.parametrize("task", ["Hopper-source", "Walker2d-source", "Ant-source", "HalfCheetah-source", "Hopper-gravity-2.0"])
def test_terminal_rule_matches_env_terminations(task):
    env = gymnasium.make(task)
    rule = terminal_rule(task)
    rng = np.random.default_rng(0)
    next_obs, terminated = [], []
    u = env.unwrapped
    for ep in range(12):
        obs, _ = env.reset(seed=ep)
        if ep % 2 == 1:  # start from a kicked state so that unhealthy states (and ant flips) occur
            qpos = u.data.qpos.copy() + rng.normal(0, 0.4, u.model.nq)
            qvel = u.data.qvel.copy() + rng.normal(0, 4.0, u.model.nv)
            if task.startswith("Ant"):
                qpos[2] = rng.uniform(0.1, 1.2)
            u.set_state(qpos, qvel)
        for _ in range(60):
            obs, _, term, trunc, _ = env.step(env.action_space.sample())
            next_obs.append(obs)
            terminated.append(term)
            if term or trunc:
                break
    env.close()
    got = rule(np.asarray(next_obs))
    np.testing.assert_array_equal(got, np.asarray(terminated))
    if not task.startswith("HalfCheetah"):
        assert any(terminated) and not all(terminated)  # both outcomes were exercised


def test_two_stage_filter_keeps_exact_fractions_in_energy_order():
    rng = np.random.default_rng(0)
    e1, e2 = rng.normal(size=1000), rng.normal(size=1000)
    kept = two_stage_filter(e1, e2, keep_domain=0.1, keep_return=0.5)
    assert len(kept) == 50 and len(set(kept.tolist())) == 50
    stage1 = np.argsort(e1)[:100]
    assert set(kept) <= set(stage1)  # only the 10 % lowest domain energies survive stage 1
    assert set(kept) == set(stage1[np.argsort(e2[stage1])[:50]])  # and the lower half of their E2
    assert np.all(np.diff(e2[kept]) >= 0)  # returned in return-energy order
    assert len(two_stage_filter(e1, e2, 0.3, 0.2)) == 60
    assert len(two_stage_filter(e1[:7], e2[:7], 1.0, 1.0)) == 7
    assert n_kept(3, 0.1) == 1 and n_kept(0, 0.5) == 0
    with pytest.raises(ValueError, match="fraction"):
        two_stage_filter(e1, e2, keep_domain=0.0)


def test_non_finite_energies_rank_last():
    e1 = np.array([np.nan, 1.0, 2.0, 3.0])
    e2 = np.array([-10.0, 0.0, 0.0, 0.0])
    assert 0 not in two_stage_filter(e1, e2, 0.75, 1.0)


def test_segments_to_transitions_cut_and_terminals():
    b, h = 3, 5
    obs = np.arange(b * h * 2, dtype=np.float32).reshape(b, h, 2)
    act = -np.arange(b * h, dtype=np.float32).reshape(b, h, 1)
    obs[1, 2, 0] = -100.0  # segment 1: s_2 unhealthy -> transition t=1 is terminal, t=2, 3 dropped
    t = segments_to_transitions(obs, act, rule=lambda s2: s2[:, 0] < -50)
    assert len(t["observations"]) == 4 + 2 + 4
    np.testing.assert_array_equal(t["observations"][:4], obs[0, :4])
    np.testing.assert_array_equal(t["next_observations"][:4], obs[0, 1:])
    np.testing.assert_array_equal(t["actions"][:4], act[0, :4])
    np.testing.assert_array_equal(t["terminals"], [0, 0, 0, 0, 0, 1, 0, 0, 0, 0])
    np.testing.assert_array_equal(t["timeouts"], [0, 0, 0, 1, 0, 0, 0, 0, 0, 1])
    np.testing.assert_array_equal(t["segment_index"], [0] * 4 + [1] * 2 + [2] * 4)


def _rollout_segments(task: str, n: int, h: int, seed: int):
    """Segments of true rollouts of `task` under random actions (what a perfect sampler would give)."""
    env = gymnasium.make(task)
    rng = np.random.default_rng(seed)
    obs_out, act_out = [], []
    for i in range(n):
        obs, _ = env.reset(seed=seed * 1000 + i)
        so, sa = [], []
        for _ in range(h):
            a = rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
            so.append(obs), sa.append(a)
            obs, *_ = env.step(a)
        obs_out.append(so), act_out.append(sa)
    env.close()
    return np.asarray(obs_out, np.float32), np.asarray(act_out, np.float32)


def test_generation_pipeline_writes_dataset_with_quality(tmp_path):
    from odrl_envs.datasets.hdf5io import read_dataset

    target, h = "HalfCheetah-gravity-0.5", 4
    calls = []

    def sample_fn(n, seed):  # samples from the target world itself: dynamics error must be ~0
        calls.append(n)
        return _rollout_segments(target, n, h, seed)

    def energy_fn(o, a):  # any per-segment scores; the filter's order is tested above
        return -o[:, :, 8].mean(1), -o[:, -1, 8]

    src_o, src_a = _rollout_segments("HalfCheetah-source", 20, h, 7)
    src = segments_to_transitions(src_o, src_a)
    cfg = SyntheticConfig(budget_transitions=120, batch_segments=16, keep_domain=0.5, keep_return=0.5, quality_transitions=60)
    arrays, meta = generate_synthetic(
        target, sample_fn, energy_fn, lambda s, a, s2: s2[:, 8] - 0.1 * np.square(a).sum(1), cfg,
        out_path=str(tmp_path / "syn.hdf5"), source_data=src, progress=False, verbose=False,
    )
    # full batches only (a compiled sampler never sees a new batch size); the excess is dropped
    assert calls == [16, 16, 16]
    n_seg = 120 // (h - 1)
    assert meta["stats"]["n_segments_kept"] == n_kept(n_kept(n_seg, 0.5), 0.5)
    assert arrays["observations"].shape == (meta["stats"]["n_segments_kept"] * (h - 1), 17)
    assert arrays["actions"].shape[1] == 6 and arrays["rewards"].shape == (len(arrays["observations"]),)
    assert all(np.isfinite(arrays[k]).all() for k in ("observations", "actions", "rewards", "next_observations"))
    q = meta["quality"]
    assert q["guided_filtered_dynamics_rmse"] < 1e-4 and q["guided_dynamics_rmse"] < 1e-4
    assert q["source_replayed_dynamics_rmse"] > 100 * q["guided_dynamics_rmse"]
    back = read_dataset(str(tmp_path / "syn.hdf5"))
    assert back.metadata["kind"] == "synthetic" and back.metadata["task"] == target
    assert back.metadata["stats"]["horizon"] == h
    np.testing.assert_array_equal(back["observations"], arrays["observations"])
    assert back["timeouts"].sum() == meta["stats"]["n_segments_kept"]  # one short episode per segment


def test_start_states_must_be_a_known_choice():
    assert SyntheticConfig(start_states="target").start_states == "target"
    with pytest.raises(ValueError, match="start_states='goal'"):
        SyntheticConfig(start_states="goal")


def test_smoke_generation_with_the_cedge_sampler(tmp_path):
    """A real (smoke-trained) prior + energies through sampler_fns -> generate_synthetic -> file."""
    import torch
    from helpers import rollout_dataset

    from cedge_agent.experiments.presets import make_config
    from cedge_agent.models.energies import train_energies
    from cedge_agent.models.rewards import RewardConfig, train_reward_model
    from cedge_agent.sampling.synthetic import sampler_fns
    from cedge_agent.training.prior import train_prior
    from odrl_envs.datasets.hdf5io import read_dataset

    prev = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        target = "HalfCheetah-gravity-0.5"
        src = rollout_dataset("HalfCheetah-source", n_episodes=3, ep_len=40, seed=0)
        trg = rollout_dataset(target, n_episodes=2, ep_len=40, seed=10)
        cfg = make_config("smoke", "HalfCheetah")
        prior = train_prior(src, cfg, str(tmp_path / "run"), progress=False)
        es = train_energies(src, trg, prior, cfg, str(tmp_path / "run"), progress=False, task=target)
        reward = train_reward_model([src, trg], RewardConfig(hidden_dim=32, steps=50), progress=False)
        fns = sampler_fns(prior, es, cfg.guidance)
        syn = SyntheticConfig(budget_transitions=300, batch_segments=40, keep_domain=0.5, keep_return=0.5,
                              quality_transitions=50, unguided_segments=16)
        arrays, meta = generate_synthetic(
            target, fns.sample, fns.energy, reward.predict, syn, out_path=str(tmp_path / "syn.hdf5"),
            unguided_sample_fn=fns.unguided_sample, source_data=src, progress=False, verbose=False,
        )
        # determinism: the same seed gives the same segments
        o1, a1 = fns.sample(3, 5)
        o2, _ = fns.sample(3, 5)
        np.testing.assert_array_equal(o1, o2)
        with pytest.raises(ValueError, match="cedge.energy.dynamics=true"):
            sampler_fns(prior, es, cfg.guidance, first_stage="dynamics")
        # first states drawn from a pool of real ones: each segment starts at one of them (to the
        # normalizer's round trip), the same ones for the same seed, guided and unguided alike
        pool = np.asarray(trg["observations"][:7])
        starts = sampler_fns(prior, es, cfg.guidance, start_states=pool)
        so, sa = starts.sample(12, 5)
        gap = np.abs(so[:, None, 0] - pool[None]).max(-1)  # (segment, pool row)
        assert gap.min(1).max() < 1e-4 and len(set(gap.argmin(1))) > 1
        np.testing.assert_array_equal(so, starts.sample(12, 5)[0])
        uo, _ = starts.unguided_sample(12, 5)
        np.testing.assert_allclose(uo[:, 0], so[:, 0], atol=1e-6)
        assert np.abs(o1[:, None, 0] - pool[None]).max(-1).min() > 1e-2  # unconditioned: not the pool's
        with pytest.raises(ValueError, match="start_states must be"):
            sampler_fns(prior, es, cfg.guidance, start_states=pool[:, :5])
        # with a dynamics model, stage 1 ranks by E4 and the pull guides the samples
        import dataclasses

        dyn_cfg = dataclasses.replace(cfg, energy=dataclasses.replace(cfg.energy, dynamics=True, dynamics_hidden=32))
        es4 = train_energies(src, trg, prior, dyn_cfg, str(tmp_path / "dyn"), progress=False, task=target)
        pulled = dataclasses.replace(cfg.guidance, dynamics_pull=0.5)
        fns4 = sampler_fns(prior, es4, pulled, first_stage="dynamics")
        e_stage1, e_ret = fns4.energy(o1, a1)
        x = torch.cat([prior.normalizer.normalize(torch.as_tensor(o1)), torch.as_tensor(a1)], -1)
        with torch.no_grad():
            np.testing.assert_allclose(e_stage1, es4.dynamics(x).numpy(), rtol=1e-5)
            np.testing.assert_allclose(e_ret, es4.ret(x, torch.zeros(1)).numpy(), rtol=1e-5)
        assert not np.array_equal(fns4.sample(3, 5)[0], sampler_fns(prior, es4, cfg.guidance).sample(3, 5)[0])
    finally:
        torch.set_num_threads(prev)
    h = prior.horizon
    n_seg = meta["stats"]["n_segments_generated"]
    assert h == 4 and n_seg == 40 + 40 + 20  # batches of 40 until the budget of 300 transitions (3 per segment)
    assert meta["stats"]["n_segments_kept"] == n_kept(n_kept(meta["stats"]["n_segments_valid"], 0.5), 0.5)
    assert meta["stats"]["n_segments_valid"] == n_seg - meta["stats"]["n_segments_nonfinite"]  # HalfCheetah: all healthy
    n = len(arrays["observations"])
    assert arrays["observations"].shape == (n, 17) and arrays["next_observations"].shape == (n, 17)
    assert arrays["actions"].shape == (n, 6) and np.all(np.abs(arrays["actions"]) <= 1)
    assert n == meta["stats"]["n_segments_kept"] * (h - 1)  # HalfCheetah never terminates
    assert not arrays["terminals"].any()
    assert all(np.isfinite(arrays[k]).all() for k in ("observations", "actions", "rewards", "next_observations"))
    q = meta["quality"]
    assert set(q) == {"guided_dynamics_rmse", "guided_filtered_dynamics_rmse", "unguided_dynamics_rmse",
                      "source_replayed_dynamics_rmse"}
    assert all(np.isfinite(v) for v in q.values())
    back = read_dataset(str(tmp_path / "syn.hdf5"), task=target)
    assert back.metadata["kind"] == "synthetic" and back.metadata["quality"] == q
    assert back.metadata["n_transitions"] == n


def test_hopper_generation_drops_unhealthy_starts_and_flags_terminals():
    h = 6

    def sample_fn(n, seed):
        o, a = _rollout_segments("Hopper-source", n, h, seed)
        o[::3, 0, 0] = 0.1  # every third segment starts fallen (z < 0.7): unhealthy
        o[1::3, 3, 1] = 0.5  # and some reach a tilted (terminal) s' at step 3
        return o, a

    cfg = SyntheticConfig(budget_transitions=5 * 30, batch_segments=30, keep_domain=1.0, keep_return=1.0, quality_transitions=0)
    arrays, meta = generate_synthetic(
        "Hopper-source", sample_fn, lambda o, a: (np.zeros(len(o)), np.zeros(len(o))), lambda s, a, s2: np.zeros(len(s)),
        cfg, progress=False, verbose=False,
    )
    st = meta["stats"]
    assert st["n_segments_generated"] == 30 and st["n_segments_unhealthy_start"] == 10 and st["n_segments_kept"] == 20
    rule = terminal_rule("Hopper-source")
    np.testing.assert_array_equal(arrays["terminals"], rule(arrays["next_observations"]))
    # the 10 tilted segments end in a terminal after 3 transitions; the other 10 keep all h - 1
    assert arrays["terminals"].sum() == 10 and len(arrays["observations"]) == 10 * 3 + 10 * (h - 1)
    assert (arrays["terminals"] | arrays["timeouts"]).sum() == 20
