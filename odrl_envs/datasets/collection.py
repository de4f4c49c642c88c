"""Collecting D4RL-layout datasets by rolling a SAC behaviour policy out in vectorized worlds.

* :func:`collect_source`: the shipped medium policy of a robot in ``{Robot}-source`` with
  stochastic actions (as D4RL's medium data), default 1,000,000 transitions.
* :func:`collect_target`: the same policy, optionally fine-tuned with SAC in the target world for
  ``finetune_steps`` environment steps (``0`` uses it as it is), then rolled out stochastically
  there; default 5,000 transitions (ODRL's target-data size).

Episodes are stored contiguously, in the order they finish (ties: env index). When the budget is
reached, the episodes still running are appended (env order) and cut so that exactly
``n_transitions`` remain; the last transition of every cut episode is marked as a **timeout** so
every episode ends with a flag. Return statistics in the metadata are over the episodes that the
world itself ended (terminated or hit its 1,000-step limit); where none did, over the cut ones.

Large collections split the envs over worker processes (one per core) without changing the data
(see :func:`rollout`).
"""

from __future__ import annotations

import hashlib
import math
import os
import signal
import sys
import time
from collections.abc import Callable
from typing import Any

import gymnasium
import numpy as np
import torch
from tqdm.auto import tqdm

import odrl_envs  # noqa: F401  (registers the worlds)
from odrl_envs.datasets.episodes import episode_bounds
from odrl_envs.datasets.hdf5io import Dataset, episode_returns
from odrl_envs.datasets.shipped import (
    POLICY_DIR,
    WEIGHTS_FILE,
    file_sha256,
    load_behaviour_policy,
    policy_tensors,
    target_quality_band,
)
from odrl_envs.envs import MAX_EPISODE_STEPS, ROBOTS
from odrl_envs.scores import normalized_score
from odrl_envs.tasks import resolve_task_id, robot_of

# Enough to reach the medium band while one target's fine-tuning stays within minutes on 2 cores.
DEFAULT_FINETUNE_STEPS = 15_000
# ODRL's target qualities (its --tartype): random = uniform actions; medium = a policy at about a
# third of the target's expert return (the source's medium policy, fine-tuned briefly there);
# expert = a policy trained in the target world toward its expert return (the task's shipped expert
# policy where one ships, else the medium policy fine-tuned for a long budget, whose achieved score
# the metadata records).
TARGET_QUALITIES = ("random", "medium", "expert")
EXPERT_FINETUNE_STEPS = 300_000
DEFAULT_FINETUNE_WARMUP = 2_000
DEFAULT_SOURCE_ENVS = 16
MAX_TARGET_ENVS = 8
# Below this many transitions one process collects (a worker's start-up would not pay off).
PARALLEL_MIN_TRANSITIONS = 20_000


def default_finetune_steps(quality: str) -> int:
    """SAC steps of the source policy in the target world before collecting `quality` data when the
    request names none (random data have no policy)."""
    return {"random": 0, "expert": EXPERT_FINETUNE_STEPS}.get(quality, DEFAULT_FINETUNE_STEPS)


class BatchedActor:
    """A SAC actor as a batched numpy function: obs (B, obs_dim) -> actions (B, act_dim).

    Stochastic actions are ``tanh(mean + std * eps)`` (SB3's squashed Gaussian), with ``eps``
    from the actor's own ``torch.Generator`` so a seed fixes them without touching global RNGs.
    Actions are returned in the env's units (SB3's ``unscale_action``), float32.
    """

    def __init__(self, model, deterministic: bool = False, seed: int = 0):
        self.actor = model.actor
        self.deterministic = deterministic
        self.generator = torch.Generator().manual_seed(int(seed))
        space = model.action_space
        self.low = np.asarray(space.low, np.float32)
        self.high = np.asarray(space.high, np.float32)

    @torch.no_grad()
    def __call__(self, obs: np.ndarray) -> np.ndarray:
        obs_t = torch.as_tensor(np.asarray(obs, np.float32))
        mean, log_std, _ = self.actor.get_action_dist_params(obs_t)
        if self.deterministic:
            squashed = torch.tanh(mean)
        else:
            eps = torch.randn(mean.shape, generator=self.generator, dtype=mean.dtype)
            squashed = torch.tanh(mean + log_std.exp() * eps)
        a = squashed.numpy()
        return (self.low + 0.5 * (a + 1.0) * (self.high - self.low)).astype(np.float32)


def default_workers(n_transitions: int, n_envs: int) -> int:
    """Worker processes for a collection: one per available core for large budgets, else 1.

    Each worker steps its share of the envs; below ``PARALLEL_MIN_TRANSITIONS`` the start-up
    of a process costs more than it saves.
    """
    if n_transitions < PARALLEL_MIN_TRANSITIONS:
        return 1
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cores = os.cpu_count() or 1
    return max(1, min(cores, n_envs))


def rollout(
    policy: Callable[[np.ndarray], np.ndarray],
    env_id: str,
    n_transitions: int,
    n_envs: int = 8,
    seed: int = 0,
    progress: bool = True,
    desc: str | None = None,
    workers: int = 1,
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Roll ``policy`` out in ``n_envs`` copies of ``env_id`` until ``n_transitions`` are stored.

    Sub-env ``i`` is reset with seed ``seed + i`` and then keeps its own RNG stream, so the
    result is a function of (policy, env_id, n_transitions, n_envs, seed). Returns the
    D4RL-layout arrays (see the module docstring for the order and the budget cut) and stats:
    ``returns`` / ``lengths`` of the episodes the world ended, ``n_cut_episodes``, ``wall_s``.

    ``workers > 1`` splits the envs over that many processes (each steps its share on its own
    core). The result does not depend on ``workers``: all envs step in lockstep for
    ``ceil(n_transitions / n_envs)`` steps, and every worker calls ``policy`` on a full
    ``(n_envs, obs_dim)`` batch (its rows filled, the others zero) and keeps its rows, so a
    row-wise policy with its own RNG (as :class:`BatchedActor`) draws the same noise for every
    env as in one process. A :class:`BatchedActor`'s generator ends where one process leaves it.
    """
    if n_transitions < 1:
        raise ValueError(f"n_transitions must be >= 1, got {n_transitions}")
    if n_envs < 1:
        raise ValueError(f"n_envs must be >= 1, got {n_envs}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    workers = min(workers, n_envs)
    steps = math.ceil(n_transitions / n_envs)
    started = time.perf_counter()
    bar = tqdm(total=n_transitions, desc=desc or f"collect {env_id}", unit="tr", disable=not progress, mininterval=0.5)
    # Batches of a few rows: one torch thread is fastest, and extra threads stall on busy cores.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        if workers == 1:
            share = _run_envs(policy, env_id, 0, n_envs, n_envs, steps, seed,
                              lambda n: bar.update(min(n, n_transitions - bar.n)))
            shares = [share]
        else:
            shares = _run_in_workers(policy, env_id, n_envs, steps, seed, workers, bar)
    finally:
        torch.set_num_threads(threads)
        bar.close()
    if isinstance(policy, BatchedActor) and workers > 1:
        policy.generator.set_state(torch.from_numpy(shares[0]["generator_state"]))
    arrays, stats = _assemble(shares, n_transitions)
    stats["wall_s"] = time.perf_counter() - started
    return arrays, stats


class _EnvGroup:
    """``n`` copies of a world stepped one after another, reset in the step that ends an episode.

    What gymnasium's ``SyncVectorEnv`` does in ``SAME_STEP`` autoreset mode (env ``i`` first
    reset with ``seed + i``, later resets continue its own RNG), without merging the per-env
    info dicts, which costs more than a HalfCheetah physics step.
    """

    def __init__(self, env_id: str, n: int):
        self.envs = [gymnasium.make(env_id) for _ in range(n)]

    def reset(self, seed: int) -> np.ndarray:
        return np.stack([env.reset(seed=seed + i)[0] for i, env in enumerate(self.envs)])

    def step(self, actions: np.ndarray):
        """Returns (next obs after any reset, the step's own next obs, rewards, terminated, truncated)."""
        n = len(self.envs)
        obs, real_next = [None] * n, [None] * n
        rewards = np.zeros(n)
        terminated, truncated = np.zeros(n, bool), np.zeros(n, bool)
        for i, env in enumerate(self.envs):
            o, rewards[i], terminated[i], truncated[i], _ = env.step(actions[i])
            real_next[i] = o
            obs[i] = env.reset()[0] if terminated[i] or truncated[i] else o
        return np.stack(obs), np.stack(real_next), rewards, terminated, truncated

    def close(self) -> None:
        for env in self.envs:
            env.close()


def _run_envs(policy, env_id, lo, hi, n_envs, steps, seed, on_step) -> dict[str, Any]:
    """Step envs ``lo..hi-1`` (of ``n_envs``) for ``steps`` steps; their finished and running episodes.

    Returns ``finished``: (step, env, episode) in the order they ended, and ``running``:
    (env, episode) for those still going, each episode a dict of D4RL arrays.
    """
    n = hi - lo
    envs = _EnvGroup(env_id, n)
    try:
        horizon = envs.envs[0].spec.max_episode_steps or MAX_EPISODE_STEPS
        obs_dim = envs.envs[0].observation_space.shape[0]
        act_dim = envs.envs[0].action_space.shape[0]
        # Per-env buffers of the running episode; a finished episode is copied out in one slice.
        buf = {
            "observations": np.zeros((n, horizon, obs_dim), np.float32),
            "actions": np.zeros((n, horizon, act_dim), np.float32),
            "rewards": np.zeros((n, horizon), np.float32),
            "next_observations": np.zeros((n, horizon, obs_dim), np.float32),
            "terminals": np.zeros((n, horizon), bool),
        }
        length = np.zeros(n, np.int64)
        rows = np.arange(n)

        def take(i: int) -> dict[str, np.ndarray]:
            k = int(length[i])
            ep = {key: arr[i, :k].copy() for key, arr in buf.items()}
            ep["timeouts"] = np.zeros(k, bool)
            ep["timeouts"][-1] = not ep["terminals"][-1]
            return ep

        finished = []
        obs = envs.reset(seed=seed + lo)
        full_obs = np.zeros((n_envs, obs_dim), obs.dtype)  # the policy sees what one process would pass
        for step in range(steps):
            full_obs[lo:hi] = obs
            actions = policy(full_obs)[lo:hi]
            next_obs, real_next, rewards, terminated, truncated = envs.step(actions)
            done = terminated | truncated
            buf["observations"][rows, length] = obs
            buf["actions"][rows, length] = actions
            buf["rewards"][rows, length] = rewards
            buf["next_observations"][rows, length] = real_next
            buf["terminals"][rows, length] = terminated
            length += 1
            for i in np.flatnonzero(done):
                finished.append((step, lo + int(i), take(int(i))))
                length[i] = 0
            obs = next_obs
            on_step(n)
        running = [(lo + i, take(i)) for i in range(n) if length[i] > 0]
    finally:
        envs.close()
    share: dict[str, Any] = {"finished": finished, "running": running}
    if isinstance(policy, BatchedActor):
        # As numpy: a torch tensor sent through a process pipe is shared by file descriptor,
        # which dies with the worker.
        share["generator_state"] = policy.generator.get_state().numpy().copy()
    return share


def _assemble(shares: list[dict[str, Any]], n_transitions: int) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """One dataset from the workers' episodes, in the order one process would have stored them."""
    finished = sorted((item for s in shares for item in s["finished"]), key=lambda item: item[:2])
    running = sorted((item for s in shares for item in s["running"]), key=lambda item: item[0])
    episodes = [ep for *_, ep in finished] + [ep for _, ep in running]
    arrays = {key: np.concatenate([ep[key] for ep in episodes]) for key in episodes[0]}
    arrays = {key: arr[:n_transitions] for key, arr in arrays.items()}
    # The budget cut lands inside an episode: its last kept transition ends it as a timeout.
    if not arrays["terminals"][-1]:
        arrays["timeouts"][-1] = True
    returns = [float(ep["rewards"].sum(dtype=np.float64)) for *_, ep in finished]
    lengths = [len(ep["rewards"]) for *_, ep in finished]
    # Statistics only over finished episodes that the cut left whole.
    whole = np.cumsum(np.asarray(lengths, np.int64)) <= n_transitions
    stats = {
        "returns": np.asarray(returns)[whole],
        "lengths": np.asarray(lengths)[whole],
        "n_cut_episodes": len(episode_bounds(arrays["terminals"], arrays["timeouts"])) - int(whole.sum()),
    }
    return arrays, stats


def die_with_parent(parent_pid: int) -> None:
    """End this process when its parent dies, however it dies (kill -9 included): Linux's
    PR_SET_PDEATHSIG has the kernel send SIGKILL (kept across exec, so a subprocess's preexec_fn
    can call it); elsewhere the caller polls the parent (collection workers: each step)."""
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # 1 = PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent_pid:  # the parent died before the line above took effect
        os._exit(1)


def _worker_main(policy, env_id, lo, hi, n_envs, steps, seed, progress, conn, other_conns, parent_pid) -> None:
    # Hold no other worker's pipe: a worker that dies mid-send must leave its pipe with no writer,
    # so the parent's receive ends in EOFError instead of waiting forever.
    for other in other_conns:
        other.close()
    die_with_parent(parent_pid)
    torch.set_num_threads(1)
    try:

        def on_step(n: int) -> None:
            progress.value += n  # this worker's own counter: no lock a killed worker could hold
            if os.getppid() != parent_pid:  # orphaned: nobody will read the result
                os._exit(1)

        result = ("ok", _run_envs(policy, env_id, lo, hi, n_envs, steps, seed, on_step))
    except BaseException:  # report any failure to the parent instead of dying silently
        import traceback

        result = ("error", traceback.format_exc())
    conn.send(result)
    conn.close()


def _run_in_workers(policy, env_id, n_envs, steps, seed, workers, bar) -> list[dict[str, Any]]:
    import multiprocessing as mp
    from multiprocessing.connection import wait

    # fork: no re-import of the caller's script (works without a __main__ guard); spawn elsewhere.
    ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
    edges = np.linspace(0, n_envs, workers + 1).round().astype(int)
    bounds = [(int(edges[k]), int(edges[k + 1])) for k in range(workers)]
    pipes = [ctx.Pipe(duplex=False) for _ in bounds]  # (receive end, send end) per worker
    progress = [ctx.RawValue("q", 0) for _ in bounds]
    procs = []
    for k, (lo, hi) in enumerate(bounds):
        others = [send for j, (_, send) in enumerate(pipes) if j != k]
        procs.append(ctx.Process(
            target=_worker_main,
            args=(policy, env_id, lo, hi, n_envs, steps, seed, progress[k], pipes[k][1], others, os.getpid()),
            daemon=True,
        ))
    shares: dict[int, Any] = {}
    try:
        for p in procs:
            p.start()
        for _, send in pipes:
            send.close()  # the workers hold the only send ends now
        pending = {pipes[k][0]: k for k in range(len(procs))}
        while pending:
            for conn in wait(list(pending), timeout=0.25):
                k = pending.pop(conn)
                try:
                    status, payload = conn.recv()
                except EOFError:
                    procs[k].join(timeout=5)
                    raise RuntimeError(
                        f"a collection worker for {env_id} died before sending its data (exit code "
                        f"{procs[k].exitcode}); rerun, or pass workers=1 to collect in one process"
                    ) from None
                if status == "error":
                    raise RuntimeError(f"a collection worker for {env_id} failed:\n{payload}")
                shares[bounds[k][0]] = payload
            bar.update(min(bar.total, sum(v.value for v in progress)) - bar.n)
    finally:
        for p in procs:
            if p.is_alive() and len(shares) < len(procs):
                p.terminate()
            if p.pid is not None:
                p.join()
        for receive, _ in pipes:
            receive.close()
    return [shares[lo] for lo in sorted(shares)]


def _return_metadata(task: str, arrays: dict[str, np.ndarray], stats: dict[str, Any]) -> dict[str, Any]:
    returns, over = stats["returns"], "episodes ended by the world"
    if len(returns) == 0:
        returns, over = episode_returns(arrays), "episodes cut at the transition budget (none ended)"
    mean = float(returns.mean())
    return {
        "return_mean": mean,
        "return_std": float(returns.std()),
        "normalized_score": float(normalized_score(task, mean)),
        "returns_over": over,
        "n_complete_episodes": int(len(stats["returns"])),
        "complete_episode_length_mean": float(stats["lengths"].mean()) if len(stats["lengths"]) else None,
    }


def _quality(info: dict) -> str:
    """'medium' when the policy's recorded score lies in its training config's medium band."""
    score, config = info.get("eval_normalized_score"), info.get("config", {})
    low, high = config.get("band_low", 35.0), config.get("band_high", 65.0)
    if score is not None and low <= score <= high:
        return "medium"
    return f"not medium (behaviour policy score {score})"


def _target_band(quality: str, score: float | None) -> dict[str, Any]:
    """ODRL's `quality` ("medium": a third of the way from random to expert; "expert": near the
    expert return) as a band of the data's normalized score, and whether the data lie in it."""

    band = target_quality_band(quality)
    return {f"odrl_{quality}_band": band, f"in_odrl_{quality}_band": score is not None and band[0] <= score <= band[1]}


def _policy_identity(info: dict, policy_dir: str) -> dict[str, Any]:
    weights = os.path.join(policy_dir, WEIGHTS_FILE)
    return {
        "behaviour_policy": {
            "robot": info.get("robot"),
            "algorithm": info.get("algorithm", "SAC"),
            "env_id": info.get("env_id"),
            "timesteps": info.get("timesteps"),
            "eval_normalized_score": info.get("eval_normalized_score"),
            "path": os.path.abspath(weights),
        },
        # The hash of the weights actually loaded (not the one recorded in info.json).
        "behaviour_sha256": file_sha256(weights),
    }


def software_versions() -> dict[str, str]:
    """The versions that made a dataset: the simulator first (another MuJoCo can step differently)."""
    import platform

    import mujoco

    return {"mujoco": mujoco.__version__, "gymnasium": gymnasium.__version__, "numpy": np.__version__,
            "torch": torch.__version__, "odrl_envs": odrl_envs.__version__, "python": platform.python_version()}


def _resolve_policy_dir(robot: str, policy_dir: str | None) -> str:
    return policy_dir or os.path.join(POLICY_DIR, robot)


def collect_source(
    robot: str,
    n_transitions: int = 1_000_000,
    seed: int = 0,
    n_envs: int = DEFAULT_SOURCE_ENVS,
    policy_dir: str | None = None,
    progress: bool = True,
    workers: int | None = None,
) -> Dataset:
    """Source data: the robot's medium policy, stochastic actions, in ``{robot}-source``.

    ``robot`` may also be a task id of that robot. ``workers``: processes stepping the envs
    (default :func:`default_workers`); the data do not depend on it. Returns an unsaved
    :class:`Dataset` (kind ``source``) whose metadata records the policy's identity and sha256
    and the settings.
    """

    robot = robot if robot in ROBOTS else robot_of(robot)
    task = f"{robot}-source"
    policy_dir = _resolve_policy_dir(robot, policy_dir)
    model, info = load_behaviour_policy(robot, policy_dir=policy_dir)
    actor = BatchedActor(model, deterministic=False, seed=seed)
    workers = min(n_envs, default_workers(n_transitions, n_envs) if workers is None else workers)
    arrays, stats = rollout(
        actor, task, n_transitions, n_envs=n_envs, seed=seed, progress=progress, desc=f"source {robot}", workers=workers
    )
    meta = {
        "task": task,
        "kind": "source",
        **_policy_identity(info, policy_dir),
        "seed": int(seed),
        "n_envs": int(n_envs),
        "workers": int(workers),
        "actions_sampled": "stochastic (squashed Gaussian)",
        "quality": _quality(info),
        "collect_wall_s": stats["wall_s"],
        "software": software_versions(),
        **_return_metadata(task, arrays, stats),
    }
    return Dataset(arrays, meta)


def _collect_random(task: str, n_transitions: int, seed: int, n_envs: int, progress: bool,
                    workers: int | None) -> Dataset:
    """ODRL's random target quality: uniform actions within the action bounds."""
    env = gymnasium.make(task)
    low, high = env.action_space.low.astype(np.float64), env.action_space.high.astype(np.float64)
    env.close()
    rng = np.random.default_rng(seed)

    def uniform(obs: np.ndarray) -> np.ndarray:
        return rng.uniform(low, high, (len(obs), len(low)))

    workers = min(n_envs, default_workers(n_transitions, n_envs) if workers is None else workers)
    arrays, stats = rollout(uniform, task, n_transitions, n_envs=n_envs, seed=seed, progress=progress,
                            desc=f"target {task} (random)", workers=workers)
    returns_meta = _return_metadata(task, arrays, stats)
    meta = {"task": task, "kind": "target", "quality": "random", "actions_sampled": "uniform in the action bounds",
            "seed": int(seed), "n_envs": int(n_envs), "workers": int(workers), "finetune_steps": 0,
            "collect_wall_s": stats["wall_s"], "software": software_versions(), **returns_meta}
    return Dataset(arrays, meta)


def _tensors_sha256(model) -> str:
    h = hashlib.sha256()
    for key, tensor in sorted(policy_tensors(model).items()):
        h.update(key.encode())
        h.update(tensor.numpy().tobytes())
    return h.hexdigest()


def prefill_replay(model, env_id: str, n: int, seed: int = 0) -> None:
    """Add `n` transitions of the SB3 SAC `model`'s own sampled actions in `env_id` to its replay buffer."""
    warm, _ = rollout(BatchedActor(model, seed=seed + 1), env_id, n, n_envs=1, seed=seed + 1_000, progress=False)
    for i in range(len(warm["rewards"])):
        model.replay_buffer.add(
            warm["observations"][i : i + 1],
            warm["next_observations"][i : i + 1],
            warm["actions"][i : i + 1],
            warm["rewards"][i : i + 1],
            warm["terminals"][i : i + 1],
            [{}],
        )


def finetune(model, env_id: str, steps: int, seed: int = 0, warmup: int = DEFAULT_FINETUNE_WARMUP, progress: bool = True):
    """Fine-tune an SB3 SAC ``model`` (already bound to ``env_id``) for ``steps`` env steps there.

    The replay buffer starts with ``warmup`` transitions of the model's own stochastic policy in
    the target world (not SB3's uniform-random warm-up, which would undo the medium policy);
    then SAC runs with one gradient step per env step. Returns the model.
    """
    from stable_baselines3.common.callbacks import BaseCallback

    if steps <= 0:
        return model
    model.set_random_seed(seed)
    prefill_replay(model, env_id, warmup, seed)
    model.learning_starts = 0
    bar = tqdm(total=steps, desc=f"fine-tune SAC in {env_id}", unit="step", disable=not progress)

    class _Bar(BaseCallback):
        def _on_step(self) -> bool:
            bar.update(1)
            return True

    model.learn(steps, callback=_Bar(), reset_num_timesteps=True)
    bar.close()
    return model


def collect_target(
    task: str,
    n_transitions: int = 5_000,
    finetune_steps: int = DEFAULT_FINETUNE_STEPS,
    seed: int = 0,
    n_envs: int | None = None,
    policy_dir: str | None = None,
    progress: bool = True,
    workers: int | None = None,
    quality: str = "medium",
) -> Dataset:
    """Target data: the robot's medium policy, fine-tuned in the target world for
    ``finetune_steps`` steps (``0``: as it is), rolled out with stochastic actions there.
    ``quality`` (ODRL's target qualities, :data:`TARGET_QUALITIES`): "medium" as just said;
    "random": uniform random actions, no policy; "expert": the same fine-tuning with the budget
    ``finetune_steps`` meant to be long (:data:`EXPERT_FINETUNE_STEPS` where the task ships no
    expert policy), or ``policy_dir`` a target-world expert policy and 0 steps (what the store and
    the CLI do where one ships); the achieved score is in the metadata.

    ``n_envs`` defaults to one env per 1,000 transitions (at most 8), so a 5,000-transition set
    holds whole episodes as ODRL's does. ``workers`` as in :func:`collect_source`.
    Returns an unsaved :class:`Dataset` (kind ``target``).
    """

    task = resolve_task_id(task)
    robot = robot_of(task)
    if task.endswith("-source"):
        raise ValueError(f"{task!r} is a source world; target collection needs a target task such as {robot}-gravity-0.5")
    if task not in gymnasium.registry:
        raise ValueError(f"target world {task!r} is not registered with gymnasium (import odrl_envs first)")
    if finetune_steps < 0:
        raise ValueError(f"finetune_steps must be >= 0, got {finetune_steps}")
    if quality not in TARGET_QUALITIES:
        raise ValueError(f"target quality {quality!r} unknown; expected one of {', '.join(TARGET_QUALITIES)}")
    n_envs = n_envs or max(1, min(MAX_TARGET_ENVS, math.ceil(n_transitions / MAX_EPISODE_STEPS)))
    if quality == "random":
        return _collect_random(task, n_transitions, seed, n_envs, progress, workers)
    policy_dir = _resolve_policy_dir(robot, policy_dir)
    started = time.perf_counter()
    model, info = load_behaviour_policy(robot, env=gymnasium.make(task), policy_dir=policy_dir)
    finetune(model, task, finetune_steps, seed=seed, progress=progress)
    finetune_s = time.perf_counter() - started
    actor = BatchedActor(model, deterministic=False, seed=seed)
    workers = min(n_envs, default_workers(n_transitions, n_envs) if workers is None else workers)
    arrays, stats = rollout(
        actor, task, n_transitions, n_envs=n_envs, seed=seed, progress=progress, desc=f"target {task}", workers=workers
    )
    returns_meta = _return_metadata(task, arrays, stats)
    meta = {
        "task": task,
        "kind": "target",
        **_policy_identity(info, policy_dir),
        "seed": int(seed),
        "n_envs": int(n_envs),
        "workers": int(workers),
        "actions_sampled": "stochastic (squashed Gaussian)",
        "finetune_steps": int(finetune_steps),
        "finetune_warmup": int(DEFAULT_FINETUNE_WARMUP if finetune_steps > 0 else 0),
        "finetune_wall_s": finetune_s,
        "collecting_policy_sha256": _tensors_sha256(model),
        "quality": _quality(info) if quality == "medium" else quality,
        "quality_detail": {
            "finetune_steps": int(finetune_steps),
            "return_mean": returns_meta["return_mean"],
            "normalized_score": returns_meta["normalized_score"],
            **_target_band("expert" if quality == "expert" else "medium", returns_meta["normalized_score"]),
        },
        "collect_wall_s": stats["wall_s"],
        "software": software_versions(),
        **returns_meta,
    }
    return Dataset(arrays, meta)
