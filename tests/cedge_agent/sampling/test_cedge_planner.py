"""CEDGEPlanner: SB3 predict contract, evaluate_policy/VecEnv, reproducibility, save/load checks."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
import torch
from helpers import smoke_planner
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

from cedge_agent import CEDGEPlanner
from cedge_agent.models.diffusion import TrajectoryPrior

pytestmark = pytest.mark.usefixtures("single_thread")


@pytest.fixture(scope="module")
def planner(tmp_path_factory):
    d = tmp_path_factory.mktemp("planner")
    p, src, _ = smoke_planner(str(d / "run"))
    return p, d, src


def test_predict_single_and_batched_shapes_types_and_bounds(planner):
    p, _, src = planner
    a, state = p.predict(src["observations"][0])
    assert a.shape == (6,) and a.dtype == np.float32 and state is None
    assert np.all(a >= -1) and np.all(a <= 1)
    ab, _ = p.predict(src["observations"][:3], state="s", episode_start=np.ones(3, bool))
    assert ab.shape == (3, 6) and ab.dtype == np.float32
    with pytest.raises(ValueError, match=r"observation must have shape \(17,\)"):
        p.predict(np.zeros(11))


def test_chosen_candidate_is_the_lowest_return_energy(planner):
    p, _, src = planner
    obs = torch.as_tensor(src["observations"][:2])
    c = p.guidance.n_candidates
    gen = torch.Generator().manual_seed(0)
    act, chosen = p.plan(obs, gen)
    first = p.prior.normalizer.normalize(obs).repeat_interleave(c, 0)
    out = p.sampler.sample(first_obs=first, generator=torch.Generator().manual_seed(0), return_energies=True)
    e = out.energies["return"].view(2, c)
    best = out.trajectories.view(2, c, 4, 23)[torch.arange(2), e.argmin(1)]
    torch.testing.assert_close(chosen, best)
    torch.testing.assert_close(act, best[:, 0, 17:].clamp(-1, 1))


def test_candidate_scores_decide_which_candidate_each_env_executes(planner):
    p, _, src = planner
    obs = torch.as_tensor(src["observations"][:2])
    c = p.guidance.n_candidates
    seen = {}

    class LargestFirstAction(CEDGEPlanner):
        def candidate_scores(self, o, traj):  # the opposite of any return ranking: the largest a_0[0] wins
            seen["obs"], seen["shape"] = o, tuple(traj.shape)
            return -traj[:, :, 0, self.prior.obs_dim]

    other = LargestFirstAction(p.prior, p.energies, p.guidance, p.action_space)
    act, chosen = other.plan(obs, torch.Generator().manual_seed(0))
    first = p.prior.normalizer.normalize(obs).repeat_interleave(c, 0)
    traj = p.sampler.sample(first_obs=first, generator=torch.Generator().manual_seed(0)).trajectories.view(2, c, 4, 23)
    best = traj[torch.arange(2), traj[:, :, 0, 17].argmax(1)]
    torch.testing.assert_close(chosen, best)
    torch.testing.assert_close(act, best[:, 0, 17:].clamp(-1, 1))
    assert seen["shape"] == (2, c, 4, 23) and torch.equal(seen["obs"], obs)
    # the default scores are the return energy of every candidate
    e = p.sampler.evaluate_energies(traj.reshape(2 * c, 4, 23), 0, names=("return",))["return"].view(2, c)
    torch.testing.assert_close(p.candidate_scores(obs, traj), e)


def _critic(src, seed=0):
    """An IQL learner of the planner's sizes (random networks, the data's normalizer, bounds [-2, 2])."""
    from cedge_agent.learners.iql import IQL, IQLConfig

    torch.manual_seed(seed)
    obs = np.asarray(src["observations"], np.float32)
    return IQL(17, 6, IQLConfig(hidden_dim=32), obs.mean(0), obs.std(0) + 0.1, action_low=-2.0, action_high=2.0)


def test_a_critic_ranks_by_min_q_of_the_first_action_and_round_trips(planner, tmp_path):
    p, _, src = planner
    critic = _critic(src)
    ranked = CEDGEPlanner(p.prior, p.energies, p.guidance, p.action_space, seed=3, critic=critic)
    obs = torch.as_tensor(src["observations"][:2])
    c = p.guidance.n_candidates
    act, chosen = ranked.plan(obs, torch.Generator().manual_seed(0))
    first = p.prior.normalizer.normalize(obs).repeat_interleave(c, 0)
    traj = p.sampler.sample(first_obs=first, generator=torch.Generator().manual_seed(0)).trajectories.view(2, c, 4, 23)
    # by hand: the critic's normalizer, actions from [-2, 2] to [-1, 1] (clipped off the bounds), the smaller Q
    s = (obs.numpy() - critic.obs_mean) / critic.obs_std
    a = np.clip(traj[:, :, 0, 17:].numpy() / 2.0, -1 + 1e-5, 1 - 1e-5)
    sa = torch.as_tensor(np.concatenate([np.repeat(s[:, None], c, 1), a], -1).reshape(2 * c, -1), dtype=torch.float32)
    with torch.no_grad():
        q = torch.minimum(*critic.q(sa)).view(2, c)
    best = traj[torch.arange(2), q.argmax(1)]
    torch.testing.assert_close(chosen, best)
    torch.testing.assert_close(act, best[:, 0, 17:].clamp(-1, 1))
    assert not torch.equal(q.argmax(1), p.candidate_scores(obs, traj).argmin(1))  # another choice than E2's here
    # saved and loaded, it acts the same; a critic changed on disk is refused
    ranked.save(str(tmp_path / "p"))
    again = CEDGEPlanner.load(str(tmp_path / "p"))
    o = src["observations"][:3]
    np.testing.assert_array_equal(ranked.predict(o, deterministic=True)[0], again.predict(o, deterministic=True)[0])
    _critic(src, seed=1).save(str(tmp_path / "p" / "critic.pt"))
    with pytest.raises(ValueError, match="critic.pt is missing or differs"):
        CEDGEPlanner.load(str(tmp_path / "p"))
    with pytest.raises(ValueError, match="critic: an IQL learner for obs 11"):
        from cedge_agent.learners.iql import IQL

        CEDGEPlanner(p.prior, p.energies, p.guidance, p.action_space, critic=IQL(11, 3))


def test_evaluate_energies_by_name_equals_the_full_evaluation_and_refuses_unknown_names(planner):
    p, _, src = planner
    x = p.sampler.sample(first_obs=p.prior.normalizer.normalize(torch.as_tensor(src["observations"][:3])),
                         generator=torch.Generator().manual_seed(0)).trajectories
    full = p.sampler.evaluate_energies(x, 0)
    only = p.sampler.evaluate_energies(x, 0, names=("return",))
    assert set(full) >= {"domain", "return", "policy"} and list(only) == ["return"]
    torch.testing.assert_close(only["return"], full["return"])
    with pytest.raises(ValueError, match=r"no energy named \['value'\]"):
        p.sampler.evaluate_energies(x, 0, names=("value",))


def test_seed_reproducibility_and_deterministic_flag(planner):
    p, _, src = planner
    obs = src["observations"][:2]
    p.set_seed(5); a1 = p.predict(obs)[0]; a2 = p.predict(obs)[0]
    p.set_seed(5); b1 = p.predict(obs)[0]
    np.testing.assert_array_equal(a1, b1)
    assert not np.array_equal(a1, a2)  # stochastic planner draws fresh noise
    d1, d2 = p.predict(obs, deterministic=True)[0], p.predict(obs, deterministic=True)[0]
    np.testing.assert_array_equal(d1, d2)


def test_save_load_gives_identical_actions_and_checks_the_task(planner, tmp_path):
    p, d, src = planner
    p.save(str(tmp_path / "agent"))
    q = CEDGEPlanner.load(str(tmp_path / "agent"), device="cpu")
    obs = src["observations"][:4]
    p.set_seed(1); q.set_seed(1)
    np.testing.assert_array_equal(p.predict(obs)[0], q.predict(obs)[0])
    np.testing.assert_array_equal(p.predict(obs, deterministic=True)[0], q.predict(obs, deterministic=True)[0])
    hopper = gymnasium.make("Hopper-source")
    with pytest.raises(ValueError, match="observations of size 17"):
        CEDGEPlanner.load(str(tmp_path / "agent"), observation_space=hopper.observation_space)
    hopper.close()
    other = TrajectoryPrior(p.prior.config, 17, 6, p.prior.normalizer)
    with pytest.raises(ValueError, match="trained against prior"):
        CEDGEPlanner.load(str(tmp_path / "agent"), prior=other)


def test_works_with_sb3_evaluate_policy_and_vec_envs(planner):
    p, _, _ = planner
    venv = make_vec_env("HalfCheetah-source", n_envs=2, seed=0, env_kwargs={"max_episode_steps": 3})
    mean, std = evaluate_policy(p, venv, n_eval_episodes=2, deterministic=True)
    assert np.isfinite(mean) and np.isfinite(std)
    venv.close()


def test_evaluation_reseeds_the_planner_per_seed(planner):
    # odrl_envs.evaluation.evaluate seeds an agent through SB3's set_random_seed; a stochastic
    # planner's result for seed s must not depend on which seeds were evaluated before it.
    from odrl_envs.evaluation import evaluate

    p, _, _ = planner
    kw = dict(episodes=1, n_envs=1, deterministic=False, env_kwargs={"max_episode_steps": 3})
    alone = evaluate(p, "HalfCheetah-source", seeds=[1], **kw)
    p.set_seed(99); p.predict(np.zeros(17))  # advance the planner's generator
    after = evaluate(p, "HalfCheetah-source", seeds=[0, 1], **kw)
    assert after.returns[1] == alone.returns[0]
    assert p.seed == 1


def test_receding_horizon_executes_the_plan_then_replans(planner, tmp_path):
    p, _, src = planner
    rh = CEDGEPlanner(p.prior, p.energies, p.guidance, p.action_space, seed=3, replan_every=2)
    calls = []
    original = rh.plan

    def counting_plan(obs, gen=None):
        out = original(obs, gen)
        calls.append(out[1].clone())
        return out

    rh.plan = counting_plan
    obs = src["observations"][:2]
    a0, _ = rh.predict(obs, episode_start=np.ones(2, bool))
    a1, _ = rh.predict(obs, episode_start=np.zeros(2, bool))
    assert len(calls) == 1  # the second action comes from the same plan
    torch.testing.assert_close(torch.as_tensor(a0), calls[0][:, 0, 17:].clamp(-1, 1))
    torch.testing.assert_close(torch.as_tensor(a1), calls[0][:, 1, 17:].clamp(-1, 1))
    rh.predict(obs, episode_start=np.zeros(2, bool))
    assert len(calls) == 2  # plan used up: replanned
    rh.predict(obs, episode_start=np.array([False, True]))
    assert len(calls) == 3  # an episode start replans at once
    rh.plan = original
    rh.save(str(tmp_path / "rh"))
    assert CEDGEPlanner.load(str(tmp_path / "rh")).replan_every == 2
    with pytest.raises(ValueError, match="replan_every"):
        CEDGEPlanner(p.prior, p.energies, p.guidance, p.action_space, replan_every=5)


@pytest.mark.slow  # compilations: minutes on a 2-core AVX2 CPU (`pytest -m slow`)
def test_compiled_sampler_draws_the_eager_samples(planner):
    """GuidanceConfig(compile=True) changes speed, not the samples: same seed, same trajectories."""
    import copy
    import dataclasses
    import shutil

    from cedge_agent.sampling.sampler import GuidedSampler

    p, _, src = planner
    first = p.prior.normalizer.normalize(torch.as_tensor(src["observations"][:5], dtype=torch.float32))
    out = {}
    for compiled in (False, True):
        g = dataclasses.replace(p.guidance, compile=compiled)
        sampler = GuidedSampler.from_models(p.prior, p.energies, g)
        gen = torch.Generator().manual_seed(7)
        out[compiled] = sampler.sample(first_obs=first, generator=gen).trajectories
        if compiled and (shutil.which("g++") or shutil.which("c++")):
            assert not sampler.compile_failed
    torch.testing.assert_close(out[True], out[False], rtol=1e-4, atol=1e-4)
    assert torch.equal(out[True][:, 0, : p.prior.obs_dim], first)  # inpainting still exact
    import torch._inductor.config as inductor_config

    assert not inductor_config.freezing  # the sampler's freezing never leaks into other compiled code

    # The compiled step holds its networks' weights as constants: a second sampler of the same
    # graph with other weights (inductor's cache is hit) must use its own.
    other = copy.deepcopy(p.energies)
    with torch.no_grad():
        for w in other.parameters():
            w.mul_(1.0 + torch.randn_like(w))
    drawn = {}
    for compiled in (False, True):
        sampler = GuidedSampler.from_models(p.prior, other, dataclasses.replace(p.guidance, compile=compiled))
        drawn[compiled] = sampler.sample(first_obs=first, generator=torch.Generator().manual_seed(7)).trajectories
    torch.testing.assert_close(drawn[True], drawn[False], rtol=1e-4, atol=1e-4)
    assert (drawn[True] - out[True]).abs().max() > 1e-3


@pytest.mark.slow  # compilations: minutes on a 2-core AVX2 CPU (`pytest -m slow`)
def test_compiled_sampler_skipping_guards_still_picks_each_calls_graph(planner):
    """Warm graphs run without dynamo's full guard evaluation: with twelve cached graphs (three batch
    sizes, guided and unguided steps, two thread counts; more than dynamo's default limit of 8 per
    function) every call still runs its own compiled graph."""
    import dataclasses

    from cedge_agent.sampling.sampler import GuidedSampler

    p, _, src = planner
    g = dataclasses.replace(p.guidance, stop_grad_steps=2)  # steps k <= 2 are unguided: a second graph
    eager = GuidedSampler.from_models(p.prior, p.energies, g)
    compiled = GuidedSampler.from_models(p.prior, p.energies, dataclasses.replace(g, compile=True))
    obs = p.prior.normalizer.normalize(torch.as_tensor(src["observations"][:5], dtype=torch.float32))
    calls = [(3, 1), (5, 1), (4, 1), (3, 1), (5, 2), (4, 2), (3, 2), (5, 1), (4, 2), (3, 1)]
    threads = torch.get_num_threads()
    try:
        for call, (rows, n_threads) in enumerate(calls):
            torch.set_num_threads(n_threads)
            first = obs[:rows] + 0.1 * call  # another input each call: a stale graph's output would show
            got = compiled.sample(first_obs=first, generator=torch.Generator().manual_seed(call)).trajectories
            if not compiled.compiled:
                pytest.skip("torch.compile is unavailable here (no C++ compiler)")
            want = eager.sample(first_obs=first, generator=torch.Generator().manual_seed(call)).trajectories
            torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-4, msg=f"call {call}: {rows} rows")
    finally:
        torch.set_num_threads(threads)
    # every key compiled once and then ran on the telling guards alone: none had to fall back to the
    # full evaluation (as a graph sent to eager mode by dynamo's recompile limit would)
    from cedge_agent.sampling.sampler import _CAN_SKIP_GUARDS

    assert len(compiled._warm_graphs) == (12 if _CAN_SKIP_GUARDS else 0), len(compiled._warm_graphs)
    assert not compiled._guarded_graphs, compiled._guarded_graphs


def test_graph_batch_reuses_graphs_of_at_most_twice_the_rows():
    from cedge_agent.sampling.planner import graph_batch

    for n in (1, 2, 5, 10, 37, 64):
        sizes: set[int] = set()
        for b in range(n, 0, -1):  # envs leave an evaluation one by one
            rows = graph_batch(b, sizes)
            assert b <= rows <= 2 * b and rows in sizes
            assert rows == b or b > 1  # one env always runs alone
        assert len(sizes) <= int(np.log2(n)) + 2, (n, sorted(sizes))
    assert graph_batch(3, {10, 5}) == 5 and graph_batch(12, {10, 5}) == 12 and graph_batch(1, {2}) == 1


@pytest.mark.slow  # compilations: minutes on a 2-core AVX2 CPU (`pytest -m slow`)
def test_compiled_planner_pads_a_shrunk_batch_onto_its_graph(planner):
    """After 3 envs, 2 envs run on the 3-row graph: their plans are the eager plans of [o0, o1, o0]."""
    import dataclasses

    p, _, src = planner
    compiled = CEDGEPlanner(p.prior, p.energies, dataclasses.replace(p.guidance, compile=True), p.action_space)
    eager = CEDGEPlanner(p.prior, p.energies, p.guidance, p.action_space)
    obs = torch.as_tensor(src["observations"][:3], dtype=torch.float32)
    compiled.plan(obs)
    if not compiled.sampler.compiled:
        pytest.skip("torch.compile is unavailable here (no C++ compiler)")
    act, chosen = compiled.plan(obs[:2], torch.Generator().manual_seed(4))
    assert compiled._graph_sizes == {3}
    act_e, chosen_e = eager.plan(torch.cat([obs[:2], obs[:1]]), torch.Generator().manual_seed(4))
    assert act.shape == (2, 6) and chosen.shape == (2, 4, 23)
    torch.testing.assert_close(chosen, chosen_e[:2], rtol=1e-4, atol=1e-4)


def test_failed_compilation_falls_back_to_eager_once(planner):
    """A compiled step that cannot be built: one warning, then the eager samples, then eager for good."""
    import dataclasses
    import warnings

    from cedge_agent.sampling.sampler import GuidedSampler

    p, _, src = planner
    first = p.prior.normalizer.normalize(torch.as_tensor(src["observations"][:3], dtype=torch.float32))
    eager = GuidedSampler.from_models(p.prior, p.energies, p.guidance)
    broken = GuidedSampler.from_models(p.prior, p.energies, dataclasses.replace(p.guidance, compile=True))

    def no_compiler(*args):
        raise RuntimeError("no C++ compiler")

    broken._step_fn = no_compiler
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        got = broken.sample(first_obs=first, generator=torch.Generator().manual_seed(5)).trajectories
    want = eager.sample(first_obs=first, generator=torch.Generator().manual_seed(5)).trajectories
    assert [str(w.message).count("no C++ compiler") for w in caught if w.category is RuntimeWarning] == [1]
    assert broken.compile_failed and broken._step_fn is None
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)


def test_a_planner_without_a_ranking_energy_draws_one_candidate_per_env(planner):
    p, _, src = planner
    bare = CEDGEPlanner(p.prior, None, p.guidance, p.action_space, seed=0)
    sizes = []
    sample = bare.sampler.sample

    def spy(*args, **kwargs):
        sizes.append(kwargs["first_obs"].shape[0])
        return sample(*args, **kwargs)

    bare.sampler.sample = spy
    bare.predict(src["observations"][:3])
    assert p.guidance.n_candidates > 1 and sizes == [3]


def test_a_planner_with_the_dynamics_pull_round_trips_and_differs_from_one_without(planner, tmp_path):
    import dataclasses

    from helpers import rollout_dataset

    from cedge_agent.models.energies import train_energies

    p, _, src = planner
    from cedge_agent.experiments.presets import make_config

    trg = rollout_dataset(n_episodes=2, ep_len=40, seed=10)
    cfg = make_config("smoke", "HalfCheetah")
    dyn = dataclasses.replace(cfg, energy=dataclasses.replace(cfg.energy, dynamics=True, dynamics_hidden=32))
    es = train_energies(src, trg, p.prior, dyn, str(tmp_path / "e"), progress=False)
    pulled = CEDGEPlanner(p.prior, es, dataclasses.replace(p.guidance, dynamics_pull=0.5), p.action_space, seed=3)
    plain = CEDGEPlanner(p.prior, es, p.guidance, p.action_space, seed=3)
    pulled.save(str(tmp_path / "agent"))
    back = CEDGEPlanner.load(str(tmp_path / "agent"))
    assert back.guidance.dynamics_pull == 0.5 and back.energies.dynamics is not None
    obs = src["observations"][:3]
    for q in (pulled, back, plain):
        q.set_seed(2)
    a_pulled, a_back, a_plain = pulled.predict(obs)[0], back.predict(obs)[0], plain.predict(obs)[0]
    np.testing.assert_array_equal(a_pulled, a_back)
    assert not np.array_equal(a_pulled, a_plain)
