"""Evaluate any agent with an SB3-style `predict()` on a task, with ODRL-normalized scores.

The agent may be a Stable-Baselines3 model, a CEDGE planner, or anything else whose
`predict(observation, state, episode_start, deterministic)` follows SB3's contract.
"""

from __future__ import annotations

import csv
import json
import os
import time
from dataclasses import asdict, dataclass, field

import gymnasium
import numpy as np
from tqdm.auto import tqdm

import odrl_envs  # noqa: F401  (registers the worlds)
from odrl_envs.atomic import atomic_write, atomic_write_json
from odrl_envs.scores import normalized_score
from odrl_envs.tasks import resolve_task_id


@dataclass
class EvaluationResult:
    """Returns and normalized scores of `episodes` episodes for each seed."""

    task: str
    seeds: list[int]
    episodes_per_seed: int
    deterministic: bool
    returns: list[list[float]]  # [seed][episode]
    lengths: list[list[int]]
    normalized_scores: list[list[float]]
    wall_time_s: float
    extra: dict = field(default_factory=dict)

    @property
    def seed_mean_scores(self) -> list[float]:
        return [float(np.mean(s)) for s in self.normalized_scores]

    @property
    def mean_score(self) -> float:
        return float(np.mean(self.seed_mean_scores))

    @property
    def std_score(self) -> float:
        """Standard deviation over seeds of the per-seed mean score (0 for one seed)."""
        return float(np.std(self.seed_mean_scores))

    def to_json(self) -> dict:
        out = asdict(self)
        out["seed_mean_scores"] = self.seed_mean_scores
        out["seed_mean_returns"] = [float(np.mean(r)) for r in self.returns]
        out["mean_score"] = self.mean_score
        out["std_score"] = self.std_score
        out["mean_return"] = float(np.mean(self.returns))
        return out

    def save(self, directory: str, stem: str = "results") -> tuple[str, str]:
        """Write `{stem}.json` and `{stem}.csv` (one row per episode) atomically."""
        os.makedirs(directory, exist_ok=True)
        json_path = atomic_write_json(os.path.join(directory, f"{stem}.json"), self.to_json())

        def write_csv(tmp: str) -> None:
            with open(tmp, "w", newline="", encoding="utf-8") as f:
                writer = csv.writer(f)
                writer.writerow(["task", "seed", "episode", "return", "length", "normalized_score"])
                for seed, rets, lens, scores in zip(self.seeds, self.returns, self.lengths, self.normalized_scores):
                    for i, (r, n, s) in enumerate(zip(rets, lens, scores)):
                        writer.writerow([self.task, seed, i, f"{r:.6f}", n, f"{s:.6f}"])

        csv_path = atomic_write(os.path.join(directory, f"{stem}.csv"), write_csv)
        return json_path, csv_path


def evaluation_identity(task: str, seeds, episodes_per_seed: int, deterministic: bool = True,
                        max_episode_steps: int | None = None) -> dict:
    """What an evaluation is, as its results.json records it: two equal ones score the same episodes.
    A cut at the task's own episode limit is no cut (train.py records the limit, evaluate.py nothing)."""
    task_id = resolve_task_id(task)
    limit = gymnasium.spec(task_id).max_episode_steps
    cut = None if max_episode_steps is None or (limit is not None and max_episode_steps >= limit) else max_episode_steps
    return {"task": task_id, "seeds": [int(s) for s in seeds], "episodes_per_seed": int(episodes_per_seed),
            "deterministic": bool(deterministic), "max_episode_steps": cut}


def check_replaces_only_a_rerun(out_dir: str, evaluation: dict, overwrite: bool = False,
                                fix: str = "pass --out DIR to keep both, or --overwrite to replace it") -> None:
    """Refuse, before any episode runs, to write over out_dir/results.json when it holds another
    evaluation (other task, seeds, episode count, action mode or cut; `evaluation_identity`): its
    episodes would be lost. The same evaluation again replaces it (a rerun); ``overwrite`` replaces
    any. ``fix`` is how the caller's user keeps both."""
    path = os.path.join(out_dir, "results.json")
    if overwrite or not os.path.isfile(path):
        return
    try:
        with open(path, encoding="utf-8") as f:
            held = json.load(f)
        found = evaluation_identity(held["task"], held["seeds"], held["episodes_per_seed"], held["deterministic"],
                                    (held.get("extra") or {}).get("max_episode_steps"))
    except (OSError, ValueError, KeyError, TypeError, AttributeError, gymnasium.error.Error) as exc:
        found = f"unreadable: {exc}"
    if found != evaluation:
        def describe(e) -> str:
            return e if isinstance(e, str) else ", ".join(f"{k} {v}" for k, v in e.items())

        raise ValueError(f"{path} holds another evaluation ({describe(found)}) that this one ({describe(evaluation)}) "
                         f"would replace; {fix}")


def rollout_returns(agent, env, episodes: int, seed: int = 0, *, deterministic: bool = True,
                    lengths: list[int] | None = None) -> np.ndarray:
    """Undiscounted returns of `episodes` episodes of `agent.predict` in one env.

    `env`: an env id, or a factory returning a gymnasium env. Episodes are seeded seed, seed+1, ...
    `deterministic=False` scores the agent's own sampled actions, which is how its datasets are
    collected. `lengths`, when given, gets each episode's step count appended (where it fell).
    (A light single-env loop for evaluations inside training; `evaluate` is the full one.)
    """
    import torch

    made = gymnasium.make(env) if isinstance(env, str) else env()
    returns = []
    try:
        for i in range(episodes):
            # sampled actions draw from torch's global CPU generator: seed it (only it: manual_seed
            # would reseed CUDA too) per episode, in a fork so a caller's stream is untouched
            with torch.random.fork_rng(devices=[]):
                torch.random.default_generator.manual_seed(seed + i)
                obs, _ = made.reset(seed=seed + i)
                total, steps, done = 0.0, 0, False
                while not done:
                    action, _ = agent.predict(obs, deterministic=deterministic)
                    obs, reward, terminated, truncated, _ = made.step(action)
                    total, steps = total + float(reward), steps + 1
                    done = terminated or truncated
            returns.append(total)
            if lengths is not None:
                lengths.append(steps)
    finally:
        made.close()
    return np.asarray(returns)


def _monitored_env(task_id: str, env_kwargs: dict | None):
    """One Monitor-wrapped env: Monitor records each episode's return and length, as SB3 reports them."""
    from stable_baselines3.common.monitor import Monitor

    return Monitor(gymnasium.make(task_id, **(env_kwargs or {})))


def make_vec_env(task: str, n_envs: int, seed: int, env_kwargs: dict | None = None):
    """An SB3 DummyVecEnv of `n_envs` Monitor-wrapped copies of `task`, seeded seed, seed+1, ..."""
    from stable_baselines3.common.vec_env import DummyVecEnv

    task_id = resolve_task_id(task)
    vec = DummyVecEnv([lambda: _monitored_env(task_id, env_kwargs) for _ in range(n_envs)])
    vec.seed(env_seed_base(seed, n_envs))
    return vec


SEED_STRIDE = 1000  # evaluation seed s seeds its envs s*1000, s*1000+1, ...: no two seeds share an env seed


def env_seed_base(seed: int, n_envs: int) -> int:
    """The first env seed of evaluation seed ``seed``. Seeds s and s+1 used to seed envs s+i and s+1+i,
    so their episodes overlapped; with a stride above any env count they never do (seed 0 is unchanged)."""
    if not 1 <= n_envs < SEED_STRIDE:
        raise ValueError(f"n_envs must be in [1, {SEED_STRIDE - 1}], got {n_envs}")
    if seed < 0:
        raise ValueError(f"evaluation seeds must be >= 0, got {seed}")
    return int(seed) * SEED_STRIDE


def run_episodes(agent, task: str, episodes: int, n_envs: int, seed: int, deterministic: bool = True,
                 env_kwargs: dict | None = None, on_step=None) -> tuple[list[float], list[int]]:
    """Returns and lengths of `episodes` full episodes of `agent.predict` over `n_envs` envs.

    The episodes, their seeds and the order they are reported in are those of SB3's
    `evaluate_policy` on `make_vec_env(task, n_envs, seed)`: env i runs (episodes + i) // n_envs
    episodes, its first reset seeded env_seed_base(seed) + i, later resets unseeded. Unlike
    `evaluate_policy`, an env that has run its episodes leaves the batch: `predict` sees only the
    live envs, so a planner stops paying for episodes whose results would be thrown away (Hopper
    and Walker2d episodes end at very different times).
    """
    task_id = resolve_task_id(task)
    base = env_seed_base(seed, n_envs)
    envs = [_monitored_env(task_id, env_kwargs) for _ in range(n_envs)]
    try:
        targets = [(episodes + i) // n_envs for i in range(n_envs)]
        obs = [env.reset(seed=base + i)[0] for i, env in enumerate(envs)]
        starts = np.ones(n_envs, dtype=bool)
        finished = [0] * n_envs
        returns: list[float] = []
        lengths: list[int] = []
        live = [i for i in range(n_envs) if targets[i] > 0]
        while live:
            actions, _ = agent.predict(np.stack([obs[i] for i in live]), state=None,
                                       episode_start=starts[live], deterministic=deterministic)
            actions = np.asarray(actions)
            if actions.shape[0] != len(live):
                raise ValueError(f"agent.predict returned {actions.shape[0]} actions for {len(live)} observations; "
                                 "it must return one action per observation row (SB3's contract)")
            for row, i in enumerate(live):
                o, _, terminated, truncated, info = envs[i].step(actions[row])
                starts[i] = terminated or truncated
                if starts[i]:  # Monitor's episode record: the return rounded to 6 decimals, as SB3 reports it
                    returns.append(float(info["episode"]["r"]))
                    lengths.append(int(info["episode"]["l"]))
                    finished[i] += 1
                    if finished[i] < targets[i]:  # an env that is done leaves unreset
                        o, _ = envs[i].reset()
                obs[i] = o
                if on_step is not None:
                    on_step(len(returns))
            live = [i for i in live if finished[i] < targets[i]]
    finally:
        for env in envs:
            env.close()
    return returns, lengths


def evaluate(
    agent,
    task: str,
    episodes: int = 10,
    seeds: tuple[int, ...] | list[int] = (0,),
    n_envs: int = 5,
    deterministic: bool = True,
    env_kwargs: dict | None = None,
    progress: bool = True,
) -> EvaluationResult:
    """Run `episodes` full episodes per seed over `n_envs` envs stepped together (`run_episodes`:
    SB3 `evaluate_policy`'s episodes, with finished envs leaving the batch).

    Each seed seeds both the environments and, where the agent has one, its own sampler
    (`agent.set_random_seed(seed)` if present), so a result is reproducible.
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if n_envs < 1:
        raise ValueError(f"n_envs must be >= 1, got {n_envs}")
    task_id = resolve_task_id(task)
    n_envs = min(n_envs, episodes)
    started = time.time()
    all_returns, all_lengths, all_scores = [], [], []
    for seed in seeds:
        if hasattr(agent, "set_random_seed"):
            agent.set_random_seed(int(seed))
        bar = tqdm(desc=f"evaluate {task_id} seed {seed}", unit="env-step", disable=not progress)

        shown = [0]  # episodes shown in the bar's postfix

        def count_step(done_episodes: int, bar=bar, shown=shown) -> None:  # once per env step
            bar.update(1)
            if done_episodes != shown[0]:
                shown[0] = done_episodes
                bar.set_postfix(episodes=done_episodes)

        returns, lengths = run_episodes(agent, task_id, episodes, n_envs, int(seed), deterministic, env_kwargs,
                                        on_step=count_step)
        bar.close()
        all_returns.append(returns)
        all_lengths.append(lengths)
        all_scores.append([float(s) for s in np.atleast_1d(normalized_score(task_id, np.asarray(returns)))])
    return EvaluationResult(
        task=task_id,
        seeds=[int(s) for s in seeds],
        episodes_per_seed=episodes,
        deterministic=deterministic,
        returns=all_returns,
        lengths=all_lengths,
        normalized_scores=all_scores,
        wall_time_s=time.time() - started,
    )
