"""TD3-BC and DARA: losses against closed forms, delayed actor, exact resume, SB3 export, CLI runs."""

from __future__ import annotations

import dataclasses
import json
import sys

import numpy as np
import pytest
import torch
from helpers import REPO, bandit, rollout_dataset

from cedge_agent.learners.dara import DARAConfig, augment_rewards, dynamics_log_ratio, train_classifiers
from cedge_agent.learners.offline_rl import MixedSampler
from cedge_agent.learners.td3bc import TD3BC, TD3BCConfig, export_td3, train_td3bc
from cedge_agent.models.energies import DomainEnergy

sys.path.insert(0, REPO)
pytestmark = pytest.mark.usefixtures("single_thread")

SMALL = TD3BCConfig(hidden_dim=16, batch_size=32, max_steps=40, log_every=10, checkpoint_every=20, eval_every=0)


def _constant_last_layers(learner, q_value: float, q_target_value: float) -> None:
    """Q == q_value and Q' == q_target_value everywhere, pi == 0 (zero last layers, set biases)."""
    with torch.no_grad():
        for twin, value in ((learner.q, q_value), (learner.q_target, q_target_value)):
            twin.weights[-1].zero_()
            twin.biases[-1].fill_(value)
        learner.actor.net[-1].weight.zero_()
        learner.actor.net[-1].bias.zero_()


def _batch(learner: TD3BC, n: int = 64, seed: int = 0) -> torch.Tensor:
    return learner.pack_transitions(bandit(n, seed))[:n]


def test_td3bc_actor_loss_normalizes_q_by_its_mean_magnitude():
    learner = TD3BC(3, 1, dataclasses.replace(SMALL, alpha=2.5))
    _constant_last_layers(learner, q_value=123.0, q_target_value=0.0)
    batch = _batch(learner)
    loss, bc, q_mean = learner.actor_loss(batch)
    act = batch[:, 3:4]
    # lambda = alpha / |Q|: the Q term is -alpha whatever Q's scale; pi = 0, so BC = mean a^2
    assert bc.item() == pytest.approx(act.square().mean().item(), rel=1e-6)
    assert loss.item() == pytest.approx(-2.5 + act.square().mean().item(), rel=1e-5)
    assert q_mean.item() == pytest.approx(123.0, rel=1e-5)


def test_td3bc_critic_target_is_the_smoothed_min_of_the_target_critics():
    c = dataclasses.replace(SMALL, gamma=0.9)
    learner = TD3BC(3, 1, c)
    _constant_last_layers(learner, q_value=1.0, q_target_value=5.0)
    batch = _batch(learner)
    rew, done = batch[:, 3 + 2], batch[:, -1]
    y = rew + 0.9 * (1 - done) * 5.0
    eps = torch.full((len(batch), 1), 0.3)
    loss = learner.critic_loss(batch, eps)
    assert loss.item() == pytest.approx(2 * (1.0 - y).square().mean().item(), rel=1e-5)  # both critics


def test_td3bc_actor_and_targets_move_only_every_policy_freq_steps():
    learner = TD3BC(3, 1, dataclasses.replace(SMALL, policy_freq=2))
    batch = _batch(learner)
    before = [p.clone() for p in learner.actor.parameters()]
    target_before = [p.clone() for p in learner.q_target.parameters()]
    learner.update(batch)
    assert all(torch.equal(a, b) for a, b in zip(before, learner.actor.parameters()))
    assert all(torch.equal(a, b) for a, b in zip(target_before, learner.q_target.parameters()))
    learner.update(batch)
    assert not all(torch.equal(a, b) for a, b in zip(before, learner.actor.parameters()))
    assert not all(torch.equal(a, b) for a, b in zip(target_before, learner.q_target.parameters()))


def test_td3bc_resume_is_bit_exact(tmp_path):
    data = [bandit(400, 0), bandit(200, 5)]
    straight = train_td3bc(data, tmp_path / "a", SMALL, batch_sizes=[32, 16], progress=False, export=False)
    train_td3bc(data, tmp_path / "b", SMALL, batch_sizes=[32, 16], progress=False, export=False, stop_at_step=21)
    resumed = train_td3bc(data, tmp_path / "b", SMALL, batch_sizes=[32, 16], progress=False, export=False)
    for p, q in zip([*straight.actor.parameters(), *straight.q.parameters(), *straight.actor_target.parameters()],
                    [*resumed.actor.parameters(), *resumed.q.parameters(), *resumed.actor_target.parameters()]):
        assert torch.equal(p, q)


def test_td3bc_learns_the_bandits_best_action_and_exports_to_td3(tmp_path):
    from stable_baselines3 import TD3

    data = [bandit(2000, 0)]
    cfg = dataclasses.replace(SMALL, hidden_dim=64, batch_size=128, max_steps=1500, alpha=10.0,
                              log_every=500, checkpoint_every=1500)
    learner = train_td3bc(data, tmp_path / "run", cfg, action_low=-2.0, action_high=2.0, progress=False, export=False)
    obs = np.array([[1.5, 2.0, 2.0], [-1.5, 2.0, 2.0]], np.float32)
    act = learner.predict(obs)[0]
    assert act[0, 0] > 0 and act[1, 0] < 0  # +0.5 pays when s0 > 0, -0.5 when s0 < 0
    path = export_td3(learner, tmp_path / "policy.zip", task="HalfCheetah-gravity-0.5")
    model = TD3.load(path, device="cpu")
    probe = np.random.default_rng(1).normal(size=(20, 3)).astype(np.float32) * 2
    np.testing.assert_allclose(model.predict(probe, deterministic=True)[0], learner.predict(probe)[0], atol=1e-5)
    assert model.odrl_task == "HalfCheetah-gravity-0.5"


def _classifier_with_logits(z_sas: float, z_sa: float) -> DomainEnergy:
    clf = DomainEnergy(3, 1, hidden=8)
    with torch.no_grad():
        for net, z in ((clf.clf_sas, z_sas), (clf.clf_sa, z_sa)):
            net[-1].weight.zero_()
            net[-1].bias.fill_(z)
    return clf


def test_dara_penalty_from_known_classifier_logits():
    data = bandit(50, 0)
    # logits are log p(trg)/p(src): Delta = log p(src|sas)/p(trg|sas) - log p(src|sa)/p(trg|sa) = z_sa - z_sas
    np.testing.assert_allclose(dynamics_log_ratio(_classifier_with_logits(z_sas=-1.0, z_sa=2.0), data), 3.0, rtol=1e-6)
    out = augment_rewards(data, _classifier_with_logits(z_sas=-1.0, z_sa=2.0), DARAConfig(eta=0.5))
    np.testing.assert_allclose(out["rewards"], data["rewards"] - 1.5, rtol=1e-6)
    clipped = augment_rewards(data, _classifier_with_logits(z_sas=-20.0, z_sa=20.0), DARAConfig(eta=0.1, penalty_clip=10))
    np.testing.assert_allclose(clipped["rewards"], data["rewards"] - 1.0, rtol=1e-6)  # |Delta| = 40 clipped at 10
    for key in ("observations", "actions", "next_observations", "terminals"):
        np.testing.assert_array_equal(out[key], data[key])


def test_dara_classifiers_find_source_transitions_more_source_like(tmp_path):
    src = rollout_dataset(n_episodes=4, ep_len=100, seed=0)
    trg = rollout_dataset("HalfCheetah-gravity-0.5", n_episodes=4, ep_len=100, seed=0)
    cfg = DARAConfig(hidden=64, steps=600, batch_size=128, noise_std=0.1, lr=1e-3, log_every=100, ckpt_every=300)
    clf = train_classifiers(src, trg, cfg, str(tmp_path), progress=False)
    assert dynamics_log_ratio(clf, src).mean() > dynamics_log_ratio(clf, trg).mean()
    # a second call resumes from the final checkpoint: the same weights, no training
    again = train_classifiers(src, trg, cfg, str(tmp_path), progress=False)
    for p, q in zip(clf.parameters(), again.parameters()):
        assert torch.equal(p, q)


@pytest.mark.parametrize("method, zip_class", [("td3bc", "TD3"), ("dara", "SAC"), ("bosa", "TD3"), ("mobody", "TD3")])
def test_baselines_run_through_train_py_and_reload(method, zip_class, tmp_path, monkeypatch):
    import stable_baselines3 as sb3

    import evaluate as evaluate_cli
    import train as train_cli

    monkeypatch.setenv("ODRL_DATA_DIR", str(tmp_path / "data"))
    run = tmp_path / "run"
    argv = ["--task", "HalfCheetah-gravity-0.5", "--method", method, "--preset", "smoke", "--run-dir", str(run),
            "--prior-cache", str(tmp_path / "priors")]
    assert train_cli.main(argv) == 0
    record = json.load(open(run / "run.json"))
    assert all(s["status"] == "done" for s in record["stages"].values())
    if method in ("dara", "mobody"):
        out = record["stages"]["dara"]["outputs"]
        assert np.isfinite(out["delta_source_mean"]) and np.isfinite(out["delta_target_mean"])
    agent_dir = {"td3bc": "td3bc", "bosa": "bosa", "mobody": "mobody"}.get(method, "iql")
    model = getattr(sb3, zip_class).load(run / agent_dir / "policy.zip", device="cpu")
    assert model.predict(np.zeros(17, np.float32), deterministic=True)[0].shape == (6,)
    own = (run / "eval" / "results.json").read_bytes()
    again = ["--run", str(run), "--episodes", "1", "--seeds", "3", "--n-envs", "1"]
    assert evaluate_cli.main(again) == 2  # other seeds than the run's own evaluation: refused, which stays
    assert (run / "eval" / "results.json").read_bytes() == own
    assert evaluate_cli.main([*again, "--out", str(tmp_path / "seed3")]) == 0
    assert train_cli.main(argv) == 0  # a rerun skips every stage


# ---- BOSA -------------------------------------------------------------------------------------------
from cedge_agent.learners.bosa import BOSA, BOSAConfig, ConditionalVAE, train_bosa  # noqa: E402

BOSA_SMALL = BOSAConfig(hidden_dim=16, vae_hidden=16, ensemble=3, batch_size=16, max_steps=40, vae_steps=10,
                        log_every=10, checkpoint_every=20, eval_every=0)


def _constant_vae(vae: ConditionalVAE, decoded: float) -> None:
    """Encoder q(z|c,x) = N(0, I) (the prior), decoder constant ``decoded``."""
    with torch.no_grad():
        for mlp_ in (vae.encoder, vae.decoder):
            mlp_.weights[-1].zero_()
            mlp_.biases[-1].zero_()
        vae.decoder.biases[-1].fill_(decoded)


def test_iwae_likelihood_matches_the_gaussian_closed_form():
    vae = ConditionalVAE(cond_dim=3, x_dim=2, hidden=8, members=2)
    _constant_vae(vae, decoded=0.5)
    c, x = torch.randn(5, 3), torch.tensor([[0.5, 0.5], [1.5, 0.0], [0.0, 0.0], [2.0, -1.0], [0.5, 0.7]])
    beta = 0.5
    sigma = (beta / 4) ** 0.5
    # q = prior, so log p(z) - log q(z) = 0 and the estimate is log N(x; 0.5, sigma) for any L
    expected = (-0.5 * ((x - 0.5) / sigma) ** 2 - np.log(sigma) - 0.5 * np.log(2 * np.pi)).sum(-1)
    for n in (1, 7):
        ll = vae.log_likelihood(c, x, beta, n, torch.Generator().manual_seed(0))
        assert ll.shape == (2, 5)
        torch.testing.assert_close(ll, expected.expand(2, 5), rtol=1e-5, atol=1e-5)


def test_bosa_filters_transitions_outside_the_target_dynamics_support_and_critic_closed_form():
    learner = BOSA(3, 1, dataclasses.replace(BOSA_SMALL, conservation_coef=0.1, gamma=0.9))
    _constant_vae(learner.vae_dyna, decoded=0.0)
    batch = learner.pack_transitions({**bandit(32, 0), "next_observations": np.zeros((32, 3), np.float32)})[:32]
    obs, act, _, rew, nxt, done = learner.split(batch)
    nxt_far = nxt.clone()
    nxt_far[:8] += 10.0  # 10 normalized units from the model's prediction in every dimension
    mask = learner.support_mask(obs, act, nxt_far)
    assert mask[:8].sum() == 0 and mask[8:].sum() > 0
    # constant critics: Q == 2, Q' == 4; y = r + 0.9 (1 - d) 4; mask from the packed next states
    _constant_last_layers(learner, q_value=2.0, q_target_value=4.0)
    loss, ratio = learner.critic_loss(batch, torch.zeros(32, 1))
    m = learner.support_mask(obs, act, nxt)
    y = rew + 0.9 * (1 - done) * 4.0
    td = 2 * (0.5 * m * (2.0 - y).square()).mean()
    assert loss.item() == pytest.approx(td.item() + 0.1 * (2.0 + 2.0), rel=1e-5)
    assert ratio.item() == pytest.approx(m.mean().item())


def test_bosa_caches_each_rows_support_once_its_vaes_freeze():
    learner = BOSA(3, 1, BOSA_SMALL)
    far = {**bandit(40, 0), "next_observations": np.zeros((40, 3), np.float32)}
    far["next_observations"][:10] = 1e3  # far from the constant model's prediction: outside the support
    data = [far, {**bandit(30, 5), "next_observations": np.zeros((30, 3), np.float32)}]
    sampler = MixedSampler([learner.pack_transitions(d) for d in data], [16, 16], 0)
    learner.step = BOSA_SMALL.vae_steps - 1
    learner.prepare(sampler)
    assert torch.isnan(sampler.data[:, -1]).all()  # still pre-training: nothing cached
    learner.step += 1
    _constant_vae(learner.vae_dyna, decoded=0.0)
    learner.prepare(sampler)
    cached = sampler.data[:, -1].clone()
    obs, act, _, _, nxt, _ = learner.split(sampler.data)
    generator = torch.Generator().manual_seed(BOSA_SMALL.seed + BOSA.SUPPORT_SEED_OFFSET)
    assert torch.equal(cached, learner.support_mask(obs, act, nxt, generator))
    assert cached[:10].sum() == 0 and cached[10:].sum() > 0  # the far rows, and only they, are masked
    calls = []
    learner.support_mask = lambda *a: calls.append(1)  # noqa: E731  (counts any recomputation)
    learner.prepare(sampler)
    assert torch.equal(sampler.data[:, -1], cached) and not calls  # computed once
    batch = sampler.sample()  # the critic reads the batch's cached mask, not a fresh draw
    _, ratio = learner.critic_loss(batch, torch.zeros(32, 1))
    assert ratio.item() == pytest.approx(batch[:, -1].mean().item()) and not calls


def test_bosa_pretrains_its_vaes_before_touching_actor_and_critics_and_resumes_exactly(tmp_path):
    data = [bandit(300, 0), bandit(200, 5)]
    learner = BOSA(3, 1, BOSA_SMALL)
    batch = torch.cat([learner.pack_transitions(d)[:16] for d in data])
    actor0, q0 = [p.clone() for p in learner.actor.parameters()], [p.clone() for p in learner.q.parameters()]
    vae0 = [p.clone() for p in learner.vae_dyna.parameters()]
    for _ in range(BOSA_SMALL.vae_steps):
        learner.update(batch)
    assert all(torch.equal(a, b) for a, b in zip(actor0, learner.actor.parameters()))
    assert all(torch.equal(a, b) for a, b in zip(q0, learner.q.parameters()))
    assert not all(torch.equal(a, b) for a, b in zip(vae0, learner.vae_dyna.parameters()))
    learner.update(batch)
    assert not all(torch.equal(a, b) for a, b in zip(q0, learner.q.parameters()))

    straight = train_bosa(data, tmp_path / "a", BOSA_SMALL, progress=False, export=False)
    train_bosa(data, tmp_path / "b", BOSA_SMALL, progress=False, export=False, stop_at_step=23)
    resumed = train_bosa(data, tmp_path / "b", BOSA_SMALL, progress=False, export=False)
    for p, q in zip([*straight.actor.parameters(), *straight.q.parameters(), *straight.vae_policy.parameters()],
                    [*resumed.actor.parameters(), *resumed.q.parameters(), *resumed.vae_policy.parameters()]):
        assert torch.equal(p, q)


# ---- MOBODY -----------------------------------------------------------------------------------------
from cedge_agent.learners.mobody import MOBODY, MOBODYConfig, train_mobody  # noqa: E402

MOBODY_SMALL = MOBODYConfig(hidden_dim=16, latent_dim=8, batch_size=16, max_steps=40, model_steps=10,
                            rollout_every=5, rollout_starts=8, rollout_horizon=3, rollout_buffer=200,
                            log_every=10, checkpoint_every=20, eval_every=0)


def test_mobody_domains_share_the_state_encoder_and_transition_but_not_the_action_encoders():
    learner = MOBODY(3, 1, MOBODY_SMALL)
    rows = learner.pack_transitions(bandit(16, 0))
    obs, act, _, rew, nxt, _ = learner.split(rows)
    pred, _ = learner.dynamics(obs, act, 1)  # the target domain
    (pred - nxt).square().mean().backward()
    dyn = learner.dynamics
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in dyn.state_encoder.parameters())
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in dyn.transition.parameters())
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in dyn.action_encoders[1].parameters())
    assert all(p.grad is None for p in dyn.action_encoders[0].parameters())  # psi_src untouched by target data


def test_mobody_target_q_weighted_bc_against_its_closed_form():
    learner = MOBODY(3, 1, dataclasses.replace(MOBODY_SMALL, alpha=2.5, bc_weight=0.5))
    _constant_last_layers(learner, q_value=3.0, q_target_value=0.0)  # equal Q: uniform weights; pi == 0
    rows = learner.pack_transitions(bandit(32, 0))
    target = rows[16:]
    loss, bc = learner.actor_loss(rows)
    t_act = target[:, 3:4]
    assert bc.item() == pytest.approx(t_act.square().sum(-1).mean().item(), rel=1e-5)
    assert loss.item() == pytest.approx(-2.5 + 0.5 * bc.item(), rel=1e-5)
    # unequal Q: the weights follow softmax(Q / T) x B, so BC leans on the high-Q target actions
    with torch.no_grad():
        learner.q.weights[-1][0, 0, 3] = 5.0  # Q_1 grows with the action input
    _, bc_weighted = learner.actor_loss(rows)
    q = learner.q(torch.cat((target[:, :3], target[:, 3:4]), 1))[0]
    w = torch.softmax((q - q.mean()) / q.std(correction=0), 0) * len(q)  # standardized Q: the temperature is scale-free
    assert bc_weighted.item() == pytest.approx((w * t_act.square().sum(-1)).mean().item(), rel=1e-5)
    with torch.no_grad():  # Q 1000x larger: the same weights (raw-Q softmax would put them all on one row)
        learner.q.weights[-1].mul_(1000.0)
        learner.q.biases[-1].mul_(1000.0)
    _, bc_scaled = learner.actor_loss(rows)
    assert bc_scaled.item() == pytest.approx(bc_weighted.item(), rel=1e-4)


def test_mobody_rollouts_stop_at_the_health_rule_and_fill_a_fifo_buffer():
    learner = MOBODY(11, 3, dataclasses.replace(MOBODY_SMALL, task="Hopper-gravity-0.5", rollout_buffer=20))
    with torch.no_grad():  # the model predicts the all-zero state: height 0 < 0.7, Hopper is unhealthy
        learner.dynamics.transition[-1].weight.zero_()
        learner.dynamics.transition[-1].bias.zero_()
    starts = learner.pack_transitions(rollout_dataset("Hopper-gravity-0.5", n_episodes=1, ep_len=10, seed=0))[:8]
    new = learner.rollout(starts)
    assert len(new) == 8 and bool((new[:, -1] == 1).all())  # one step each, then terminal
    learner.rollout(starts)
    learner.rollout(starts)
    assert len(learner.rollouts) == 20  # FIFO: the oldest rows dropped


def test_mobody_resume_is_bit_exact(tmp_path):
    data = [bandit(300, 0), bandit(200, 5)]
    straight = train_mobody(data, tmp_path / "a", MOBODY_SMALL, progress=False, export=False)
    train_mobody(data, tmp_path / "b", MOBODY_SMALL, progress=False, export=False, stop_at_step=23)
    resumed = train_mobody(data, tmp_path / "b", MOBODY_SMALL, progress=False, export=False)
    for p, q in zip([*straight.actor.parameters(), *straight.q.parameters(), *straight.dynamics.parameters()],
                    [*resumed.actor.parameters(), *resumed.q.parameters(), *resumed.dynamics.parameters()]):
        assert torch.equal(p, q)
    assert torch.equal(straight.rollouts, resumed.rollouts)


def test_mobody_safeguards_keep_rollouts_in_the_datas_box_and_targets_in_the_value_range():
    data = [bandit(300, 0), bandit(200, 5)]
    learner = MOBODY(3, 1, dataclasses.replace(MOBODY_SMALL, support_margin=0.0, gamma=0.5))
    sampler = MixedSampler([learner.pack_transitions(d) for d in data], [16, 16], 0)
    learner.prepare(sampler)
    obs, _, _, rew, nxt, _ = learner.split(sampler.data)
    assert torch.equal(learner._bounds["hi"], torch.cat([obs, nxt]).max(0).values)
    assert learner._value_bounds() == pytest.approx((rew.min().item() * 2, rew.max().item() * 2))  # / (1 - 0.5)
    with torch.no_grad():  # the model now predicts a state far outside the box and a huge reward
        learner.dynamics.transition[-1].weight.zero_()
        learner.dynamics.transition[-1].bias.fill_(1e3)
    starts = sampler.data[:8]
    assert len(learner.rollout(starts)) == 0  # every rollout ends at once
    # in the box: the rows are kept, their rewards clipped to the data's range
    learner._bounds["hi"] = torch.full_like(learner._bounds["hi"], 2e3)
    new = learner.rollout(starts)
    assert len(new) == 8 * MOBODY_SMALL.rollout_horizon and float(new[:, 3 + 2].max()) <= rew.max().item() + 1e-6
    # TD targets within the value range whatever the target critics say
    _constant_last_layers(learner, q_value=0.0, q_target_value=1e6)
    lo, hi = learner._value_bounds()
    batch = sampler.sample()
    o, a = learner.obs_dim, learner.act_dim
    done = batch[:, -1]
    loss = learner.critic_loss(batch, torch.zeros(len(batch), a))
    r = batch[:, o + 2 * a]
    y = (r + 0.5 * (1 - done) * 1e6).clamp(lo, hi)
    assert loss.item() == pytest.approx((2 * (0.0 - y).square().mean()).item(), rel=1e-5)
