import argparse
import json
import os

import gymnasium
import numpy as np
import pytest

import odrl_envs  # noqa: F401
from cedge_agent.experiments.report import aggregate, build_report, find_results, markdown_table
from odrl_envs.evaluation import EvaluationResult, env_seed_base, evaluate, rollout_returns
from odrl_envs.scores import normalized_score


class ConstantAgent:
    """A predict()-agent that always outputs the same action (SB3 contract, batched)."""

    def __init__(self, action):
        self.action = np.asarray(action, np.float32)

    def predict(self, observation, state=None, episode_start=None, deterministic=False):
        obs = np.asarray(observation)
        if obs.ndim == 1:
            return self.action.copy(), state
        return np.repeat(self.action[None], len(obs), axis=0), state


def _manual_return(task, action, seed):
    env = gymnasium.make(task)
    env.reset(seed=seed)
    total, done = 0.0, False
    while not done:
        _, r, term, trunc, _ = env.step(action)
        total += r
        done = term or trunc
    return total


def test_evaluate_matches_a_manual_rollout_and_scores_it():
    action = np.full(6, 0.3, np.float32)
    result = evaluate(ConstantAgent(action), "HalfCheetah-source", episodes=1, seeds=[3], n_envs=1)
    expected = _manual_return("HalfCheetah-source", action, seed=env_seed_base(3, 1))
    # SB3's Monitor reports episode returns rounded to 6 decimals.
    assert result.returns[0][0] == pytest.approx(expected, abs=1e-6)
    assert result.lengths == [[1000]]
    assert result.normalized_scores[0][0] == pytest.approx(normalized_score("HalfCheetah-source", expected))


def test_rollout_returns_reports_where_each_episode_ended():
    # a hopper pushed by a constant action falls within a few dozen steps; the cut bounds the rest
    lengths, cut_lengths = [], []
    full = rollout_returns(ConstantAgent(np.ones(3, np.float32)), "Hopper-source", 2, seed=5, lengths=lengths)
    cut = rollout_returns(ConstantAgent(np.ones(3, np.float32)), lambda: gymnasium.make("Hopper-source", max_episode_steps=4),
                          2, seed=5, lengths=cut_lengths)
    assert full[0] == pytest.approx(_manual_return("Hopper-source", np.ones(3, np.float32), seed=5))
    assert 4 < lengths[0] < 1000 and len(lengths) == 2
    assert cut_lengths == [4, 4] and np.all(cut < full)


def test_evaluation_seeds_give_independent_episodes():
    # deterministic agent: a return is a function of the episode's initial state alone, so repeated
    # env seeds show up as repeated returns (seeds 0 1 2 used to share env seeds 1..4)
    result = evaluate(ConstantAgent(np.full(6, 0.3, np.float32)), "HalfCheetah-source", episodes=10, seeds=[0, 1, 2],
                      n_envs=5, env_kwargs={"max_episode_steps": 5}, progress=False)
    returns = [r for seed in result.returns for r in seed]
    assert len(returns) == 30 and len(set(returns)) == 30


class LinearAgent:
    """A deterministic, state-dependent predict()-agent that records the batch sizes it is asked for."""

    def __init__(self, obs_dim, act_dim, seed=0):
        self.w = np.random.default_rng(seed).normal(0, 0.5, (obs_dim, act_dim))
        self.batches = []

    def predict(self, observation, state=None, episode_start=None, deterministic=False):
        obs = np.atleast_2d(observation)
        self.batches.append(len(obs))
        return np.tanh(obs @ self.w).astype(np.float32), state


def test_evaluate_runs_sb3_evaluate_policys_episodes_and_drops_finished_envs():
    # Hopper episodes end when it falls, at different steps per env: the returns, lengths and their
    # order must be SB3's, while finished envs leave the batch instead of being stepped on.
    from stable_baselines3.common.evaluation import evaluate_policy

    from odrl_envs.evaluation import make_vec_env

    kw = {"max_episode_steps": 200}
    vec = make_vec_env("Hopper-source", 3, seed=2, env_kwargs=kw)
    sb3_agent = LinearAgent(11, 3)
    returns, lengths = evaluate_policy(sb3_agent, vec, n_eval_episodes=7, deterministic=True,
                                       return_episode_rewards=True)
    vec.close()
    agent = LinearAgent(11, 3)
    result = evaluate(agent, "Hopper-source", episodes=7, seeds=[2], n_envs=3, env_kwargs=kw, progress=False)
    assert result.returns[0] == [float(r) for r in returns]
    assert result.lengths[0] == [int(n) for n in lengths]
    assert len(set(lengths)) > 1  # the episodes did end at different times
    assert agent.batches[0] == 3 and agent.batches[-1] == 1 and sorted(agent.batches, reverse=True) == agent.batches
    assert sum(agent.batches) == sum(lengths)  # every predicted action was used by a live episode
    assert sum(sb3_agent.batches) > sum(lengths)  # SB3 kept stepping finished envs


def test_evaluate_refuses_an_agent_that_returns_the_wrong_number_of_actions():
    class OneAction(ConstantAgent):
        def predict(self, observation, state=None, episode_start=None, deterministic=False):
            return self.action[None], state

    with pytest.raises(ValueError, match="returned 1 actions for 2 observations"):
        evaluate(OneAction(np.zeros(6)), "HalfCheetah-source", episodes=2, n_envs=2, progress=False)


def test_evaluate_rejects_bad_counts():
    with pytest.raises(ValueError, match="episodes"):
        evaluate(ConstantAgent(np.zeros(6)), "HalfCheetah-source", episodes=0)


def _fake_run(root, name, task, label, scores_per_seed, preset="cpu"):
    run_dir = os.path.join(root, name)
    res = EvaluationResult(
        task=task,
        seeds=list(range(len(scores_per_seed))),
        episodes_per_seed=len(scores_per_seed[0]),
        deterministic=True,
        returns=[[float(s) * 10 for s in seed] for seed in scores_per_seed],
        lengths=[[1000] * len(seed) for seed in scores_per_seed],
        normalized_scores=[list(map(float, seed)) for seed in scores_per_seed],
        wall_time_s=1.0,
    )
    res.save(os.path.join(run_dir, "eval"))
    with open(os.path.join(run_dir, "run.json"), "w") as f:
        json.dump({"label": label, "spec": {"preset": preset}, "stages": {"prior": {"wall_time_s": 12.0}}}, f)
    return run_dir


def test_report_aggregates_mean_and_std_over_seeds(tmp_path):
    root = str(tmp_path)
    _fake_run(root, "a", "HalfCheetah-gravity-0.5", "cedge-planner", [[10.0, 20.0]])  # seed mean 15
    _fake_run(root, "b", "HalfCheetah-gravity-0.5", "cedge-planner", [[25.0, 25.0]])  # seed mean 25
    _fake_run(root, "c", "HalfCheetah-gravity-0.5", "iql", [[5.0]])
    _fake_run(root, "d", "HalfCheetah-gravity-0.5", "cedge-planner", [[90.0]], preset="smoke")  # never pooled with cpu
    table = aggregate(find_results(root))
    cell = table[("HalfCheetah-gravity-0.5", "cedge-planner (cpu)")]
    assert cell["mean"] == pytest.approx(20.0) and cell["std"] == pytest.approx(5.0) and cell["n_seeds"] == 2
    md = markdown_table(table)
    assert table[("HalfCheetah-gravity-0.5", "cedge-planner (smoke)")]["mean"] == pytest.approx(90.0)
    assert "| HalfCheetah-gravity-0.5 | 20.0 ± 5.0 (n=2) | 90.0 ± 0.0 (n=1) | 5.0 ± 0.0 (n=1) |" in md
    md_path, png_path = build_report(root)
    assert os.path.getsize(png_path) > 1000
    assert "20.0 ± 5.0" in open(md_path).read()


def test_report_without_runs_says_what_to_do(tmp_path):
    with pytest.raises(FileNotFoundError, match="evaluate.py"):
        build_report(str(tmp_path))


def test_report_tables_and_plots_the_priors_model_error_curves(tmp_path):
    from cedge_agent.experiments.report import prior_curves

    prior_dir = tmp_path / "priors" / "HalfCheetah-source-abc"
    prior_dir.mkdir(parents=True)
    (prior_dir / "prior_train.csv").write_text(
        "step,loss,lr,model_error,a0_error_k1\n50,0.5,1e-3,,\n100,0.4,1e-3,0.9,0.02\n150,0.3,1e-4,,\n200,0.2,0,0.7,0.01\n")
    curves = prior_curves(str(tmp_path))
    assert curves == {"HalfCheetah-source-abc": [
        {"step": 100.0, "loss": 0.4, "model_error": 0.9, "a0_error_k1": 0.02},
        {"step": 200.0, "loss": 0.2, "model_error": 0.7, "a0_error_k1": 0.01}]}
    _fake_run(str(tmp_path), "a", "HalfCheetah-gravity-0.5", "iql", [[5.0]])
    md, _ = build_report(str(tmp_path))
    text = open(md).read()
    assert "| HalfCheetah-source-abc | 200 | 0.2000 | 0.700 | 0.0100 |" in text
    assert os.path.getsize(tmp_path / "prior_model_error.png") > 1000


def test_report_plots_learning_curves_from_training_logs(tmp_path):
    from cedge_agent.experiments.report import build_report, learning_curves

    run = _fake_run(str(tmp_path), "iql-run", "HalfCheetah-gravity-0.5", "iql[source+target]", [[40.0]])
    os.makedirs(os.path.join(run, "iql"))
    with open(os.path.join(run, "iql", "log.csv"), "w") as f:
        f.write("step,q_loss,eval_normalized_score\n100,1.0,\n200,0.5,12.5\n300,0.4,\n400,0.3,30.0\n")
    assert learning_curves(str(tmp_path)) == {os.path.join("iql-run", "iql"): [(200.0, 12.5), (400.0, 30.0)]}
    md, _ = build_report(str(tmp_path), str(tmp_path / "out"))
    assert "learning_curves.png" in open(md).read()
    assert os.path.getsize(tmp_path / "out" / "learning_curves.png") > 1000


def test_evaluate_cli_cuts_episodes_into_their_own_directory_and_the_report_skips_them(tmp_path, capsys):
    import evaluate
    from cedge_agent.learners.iql import IQL, IQLConfig, export_sb3

    learner = IQL(11, 3, IQLConfig(), obs_mean=np.zeros(11), obs_std=np.ones(11), action_low=-1.0, action_high=1.0)
    run = tmp_path / "runs" / "Hopper-gravity-0.5" / "iql"
    model = export_sb3(learner, run / "policy.zip")
    assert evaluate.main(["--model", str(model), "--task", "Hopper-gravity-0.5", "--episodes", "3", "--seeds", "4",
                          "--max-episode-steps", "7", "--n-envs", "3"]) == 0
    assert "not comparable with full episodes" in capsys.readouterr().out
    with open(run / "eval_max7steps" / "results.json") as f:
        saved = json.load(f)
    # every episode stops at 7 steps unless the hopper fell first, and the cut is recorded
    assert len(saved["lengths"][0]) == 3 and max(saved["lengths"][0]) == 7 and saved["extra"]["max_episode_steps"] == 7
    assert not (run / "eval").exists()  # a run's full evaluation is never overwritten by a cut one
    with pytest.raises(FileNotFoundError, match="evaluate.py"):
        build_report(str(tmp_path / "runs"))  # the only results are cut ones: nothing to report
    # a cut cross-task evaluation is named so that the report's eval/ and eval-TASK/ rule skips it too
    cut = evaluate._results_dir_name(argparse.Namespace(max_episode_steps=7), "Hopper-friction-2.0")
    full = evaluate._results_dir_name(argparse.Namespace(max_episode_steps=None), "Hopper-friction-2.0")
    assert (cut, full) == ("eval_max7steps-Hopper-friction-2.0", "eval-Hopper-friction-2.0")
    os.rename(run / "eval_max7steps", run / cut)
    with pytest.raises(FileNotFoundError, match="evaluate.py"):
        build_report(str(tmp_path / "runs"))


def test_evaluate_cli_keeps_another_evaluations_results_and_replaces_only_a_rerun(tmp_path, capsys):
    import evaluate
    from cedge_agent.learners.iql import IQL, IQLConfig, export_sb3

    learner = IQL(11, 3, IQLConfig(), obs_mean=np.zeros(11), obs_std=np.ones(11), action_low=-1.0, action_high=1.0)
    model = export_sb3(learner, tmp_path / "iql" / "policy.zip")
    results = tmp_path / "iql" / "eval_max5steps" / "results.json"

    def run(*extra: str) -> int:
        return evaluate.main(["--model", str(model), "--task", "Hopper-gravity-0.5", "--episodes", "2",
                              "--max-episode-steps", "5", "--n-envs", "2", *extra])

    assert run("--seeds", "3") == 0
    first = results.read_bytes()
    # other seeds, another episode count or sampled actions would lose seed 3's episodes: refused, kept
    # (a later option overrides run()'s own: argparse keeps the last value)
    for other in (["--seeds", "4"], ["--seeds", "3", "--episodes", "3"], ["--seeds", "3", "--stochastic"]):
        assert run(*other) == 2
        err = capsys.readouterr().err
        assert "holds another evaluation" in err and "--out DIR" in err and "--overwrite" in err
        assert results.read_bytes() == first
    # another task's results written with --out into the same directory: refused too
    assert run("--task", "Hopper-friction-2.0", "--cross-task", "--seeds", "3", "--out", str(results.parent)) == 2
    assert "task Hopper-gravity-0.5" in capsys.readouterr().err and results.read_bytes() == first
    assert run("--seeds", "3") == 0  # the same evaluation again is a rerun: it replaces (here: the same episodes)
    assert json.loads(results.read_bytes())["lengths"] == json.loads(first)["lengths"]
    assert run("--seeds", "4", "--out", str(tmp_path / "seed4")) == 0  # both kept
    assert json.loads((tmp_path / "seed4" / "results.json").read_bytes())["seeds"] == [4]
    assert run("--seeds", "4", "--overwrite") == 0
    assert json.loads(results.read_bytes())["seeds"] == [4]
    results.write_text("{not json")  # a damaged file is refused as well, naming what is wrong with it
    assert run("--seeds", "4") == 2 and "unreadable" in capsys.readouterr().err


def test_a_cut_at_the_tasks_episode_limit_is_the_same_evaluation_as_no_cut(tmp_path):
    from odrl_envs.evaluation import check_replaces_only_a_rerun, evaluation_identity

    full = evaluation_identity("HalfCheetah-gravity-0.5", [0], 5)
    assert full == evaluation_identity("HalfCheetah-gravity-0.5", (0,), 5, True, 1000)  # the limit: no cut
    assert full == evaluation_identity("HalfCheetah-gravity-0.5", [0], 5, True, 5000)
    assert evaluation_identity("HalfCheetah-gravity-0.5", [0], 5, True, 999)["max_episode_steps"] == 999
    assert full["task"] == "HalfCheetah-gravity-0.5" and full["max_episode_steps"] is None
    # train.py's evaluate stage records its cut as the limit (1000); evaluate.py's rerun of it records none
    own = EvaluationResult(task="HalfCheetah-gravity-0.5", seeds=[0], episodes_per_seed=5, deterministic=True,
                           returns=[[1.0] * 5], lengths=[[1000] * 5], normalized_scores=[[0.0] * 5], wall_time_s=1.0,
                           extra={"max_episode_steps": 1000})
    own.save(str(tmp_path))
    check_replaces_only_a_rerun(str(tmp_path), full)  # a rerun: allowed
    for other in (evaluation_identity("HalfCheetah-gravity-0.5", [0], 5, True, 300),
                  evaluation_identity("HalfCheetah-gravity-0.5", [1], 5),
                  evaluation_identity("HalfCheetah-gravity-0.5", [0], 5, False)):
        with pytest.raises(ValueError, match="holds another evaluation .*keep both"):
            check_replaces_only_a_rerun(str(tmp_path), other, fix="keep both")
