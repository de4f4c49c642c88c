"""A grid of runs (tasks x methods x seeds) on Ray: a local Ray by default, a cluster with an address.

    python train.py --tasks Hopper:gravity-friction --methods iql cedge-policy --seeds 0 1 2 --preset cpu

Runs share work (a prior per robot, data and seed; energies per target and prior; datasets per
robot and per target), so the grid runs in phases and nothing parks on another run's lock:

    source data -> target data -> priors -> energies -> every run

A phase starts one representative run per piece of shared work (``train.py --until STAGE`` in that
run's own directory) and waits for all of them; the last phase runs every run to the end (or to
``--until``). Each task is ``train.py`` in a subprocess, its output appended to RUN_DIR/grid.log,
one attempt after another: a run that fails or is killed is retried (Ray's task retries) and
resumes from its checkpoints and run record, so a rerun of a grid skips what is complete. Results
land in the same run directories as single runs, so ``evaluate.py report RUNS_ROOT`` tables them.

A cluster needs only shared storage: the repository (this script's path), the run root, the prior
cache and the dataset store (ODRL_DATA_DIR) at the same paths on every node; every shared artifact
is guarded by a file lock, so concurrent writers are safe.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from cedge_agent.experiments.pipeline import STAGES, UNTIL_CHOICES, full_defaults, run_identity, stages_until
from cedge_agent.experiments.runs import sha256_json
from odrl_envs.tasks import ROBOTS, list_tasks, resolve_task_id, robot_of

DIE_WITH_PARENT = "CEDGE_DIE_WITH_PARENT"  # env var: the pid whose death ends this train.py

# ---- task groups ----------------------------------------------------------------------------------
GROUPS = ("gravity-friction", "kinematic-morph", "paper", "all")


def group_tasks(group: str, robot: str | None = None) -> list[str]:
    """The target worlds of a named group, optionally of one robot.

    gravity-friction: every gravity and friction level (the paper's Table 1: 8 per robot);
    kinematic-morph: the medium and hard kinematic and morphology shifts (its second table: 8 per
    robot); paper: both; all: every target world of the catalogue."""

    if group not in GROUPS:
        raise ValueError(f"task group {group!r}: choose one of {', '.join(GROUPS)}")
    chosen = []
    for t in list_tasks(robot):
        if t.kind == "source":
            continue
        shifted_levels = t.kind in ("kinematic", "morph") and t.level in ("medium", "hard")
        if (group == "all" or (group in ("gravity-friction", "paper") and t.kind in ("gravity", "friction"))
                or (group in ("kinematic-morph", "paper") and shifted_levels)):
            chosen.append(t.id)
    return chosen


def expand_tasks(names: Sequence[str]) -> list[str]:
    """Task ids and groups -> canonical target ids, in the order given, without repeats. A name is a
    task id (ODRL spellings work), a group (GROUPS), ``ROBOT:GROUP`` or ``ROBOT`` (all its targets)."""

    robots = {r.lower(): r for r in ROBOTS}
    out: list[str] = []
    for name in names:
        name = name.removeprefix("odrl_envs:")  # gymnasium's namespaced spelling of an id
        robot, _, group = name.rpartition(":")
        if robot and robot.lower() not in robots:
            raise ValueError(f"--tasks {name}: {robot!r} is not a robot ({', '.join(ROBOTS)})")
        if group in GROUPS:
            ids = group_tasks(group, robots[robot.lower()] if robot else None)
        elif not robot and name.lower() in robots:
            ids = group_tasks("all", robots[name.lower()])
        elif robot:
            raise ValueError(f"--tasks {name}: {group!r} is not a task group ({', '.join(GROUPS)})")
        else:
            ids = [resolve_task_id(name)]
            if ids[0].endswith("-source"):
                raise ValueError(f"--tasks {name}: a run needs a target world, not a source world")
        out.extend(i for i in ids if i not in out)
    return out


# ---- the runs of a grid and the shared work they need ----------------------------------------------
@dataclass(frozen=True)
class GridRun:
    """One run of a grid: its spec and resolved config (validated before anything starts), its run
    directory and the ``train.py`` arguments that run it (without ``--until``)."""

    spec: Any  # pipeline.RunSpec
    config: Any  # pipeline.PipelineConfig
    run_dir: str
    argv: tuple[str, ...]

    @property
    def name(self) -> str:
        return f"{self.spec.label} on {self.spec.task} seed {self.spec.seed}"


def shared_work(run: GridRun) -> dict[str, str]:
    """phase -> the identity of the shared artifact this run's stage of that phase makes or reuses.

    Identities are computed from the configs, before any data exists: two runs with equal
    identities build the same artifact (the pipeline's own cache keys then hold content hashes)."""

    spec, config = run.spec, run.config
    data = dataclasses.asdict(config.data)
    robot = robot_of(spec.task)
    source = sha256_json({"robot": robot, "source": {k: v for k, v in data.items() if k.startswith("source")},
                          "seed": data["seed"]})
    target = sha256_json({"task": spec.task, "data": data})
    work = {"source data": source, "target data": target}
    stages = STAGES[spec.method]
    if "prior" in stages:
        with_target = spec.method == "diffuser"
        work["priors"] = sha256_json({"prior": dataclasses.asdict(config.cedge.prior), "robot": robot,
                                      "source": source, "target": target if with_target else None,
                                      "seed": config.cedge.seed})
    if "energies" in stages:
        work["energies"] = sha256_json({"energy": dataclasses.asdict(config.cedge.energy), "prior": work["priors"],
                                        "target": target, "seed": config.cedge.seed, "task": spec.task})
    return work


# phase -> the stage its representatives stop after
PHASES = (("source data", "data"), ("target data", "data"), ("priors", "prior"), ("energies", "energies"))


def plan_phases(runs: Sequence[GridRun], until: str | None = None) -> list[tuple[str, str | None, list[GridRun]]]:
    """[(phase, --until of its tasks, runs)]: one representative per piece of shared work a phase
    has not seen yet (a target's data phase skips the targets whose run already built it in the
    source phase), then every run. Phases past ``until`` are left out."""

    limit = UNTIL_CHOICES.index(until) if until else len(UNTIL_CHOICES)
    works = [shared_work(run) for run in runs]  # each run's identities, hashed once
    plan, made = [], set()  # identities of the artifacts an earlier representative makes
    for phase, stage in PHASES:
        if UNTIL_CHOICES.index(stage) > limit:
            break
        chosen = []
        for run, work in zip(runs, works):
            key = work.get(phase)
            if key is None or key in made:
                continue
            made.add(key)
            if phase == "source data":  # its run builds its own target data too
                made.add(work["target data"])
            chosen.append(run)
        if chosen:
            plan.append((phase, stage, chosen))
    plan.append(("runs", until, list(runs)))
    return plan


# ---- one task: train.py in a subprocess ------------------------------------------------------------
class GridRunFailed(RuntimeError):
    """A grid task's train.py exited non-zero (Ray retries it)."""


def run_task(train_script: str, argv: Sequence[str], log_path: str, threads: int) -> dict:
    """``python train.py ARGV`` with its output appended to ``log_path`` (the directory is made);
    returns {"wall_s"}; raises GridRunFailed naming the exit code and the log."""
    os.makedirs(os.path.dirname(log_path), exist_ok=True)
    # train.py sets PR_SET_PDEATHSIG itself when it sees DIE_WITH_PARENT (a preexec_fn would run
    # Python between fork and exec in a threaded Ray worker): a killed worker takes its run with it
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads),
           DIE_WITH_PARENT: str(os.getpid())}
    started = time.time()
    with open(log_path, "a", encoding="utf-8") as log:
        log.write(f"\n=== {time.strftime('%Y-%m-%d %H:%M:%S')} attempt: python {train_script} {' '.join(argv)} "
                  f"(pid {os.getpid()}, host {os.uname().nodename})\n")
        log.flush()
        rc = subprocess.call([sys.executable, train_script, *argv], stdout=log, stderr=subprocess.STDOUT, env=env)
        log.write(f"=== exit code {rc} after {time.time() - started:.0f} s\n")
    if rc != 0:
        raise GridRunFailed(f"exit code {rc}; log: {log_path}")
    return {"wall_s": time.time() - started}


def _attempts(log_path: str) -> int:
    try:
        with open(log_path, encoding="utf-8") as f:
            return sum(1 for line in f if line.startswith("=== ") and " attempt: " in line)
    except OSError:
        return 0


def is_complete(run: GridRun, until: str | None = None) -> bool:
    """Whether the run's record is of this run (its spec and config identity) and shows every stage
    it would run (to ``until``) done. A record of other settings is not complete: train.py then
    refuses the directory, naming the difference."""

    try:
        with open(os.path.join(run.run_dir, "run.json"), encoding="utf-8") as f:
            record = json.load(f)
        stages = record.get("stages", {})
        same = (record.get("spec") == dataclasses.asdict(run.spec) and isinstance(record.get("config"), dict)
                and sha256_json(run_identity(run.spec.method, record["config"], full_defaults()))
                == sha256_json(run_identity(run.spec.method, run.config.to_dict(), full_defaults())))
    except (OSError, ValueError, AttributeError):
        return False
    if not same:
        return False
    wanted = [s for s in stages_until(run.spec.method, until) if s != "evaluate" or "--no-eval" not in run.argv]
    return all(stages.get(s, {}).get("status") == "done" for s in wanted)


def run_summary(run: GridRun) -> str:
    """One line for a finished run: its score (or its last stage) and its run directory."""
    try:
        with open(os.path.join(run.run_dir, "run.json"), encoding="utf-8") as f:
            stages = json.load(f).get("stages", {})
    except (OSError, ValueError):
        stages = {}
    ev = stages.get("evaluate", {}).get("outputs") or {}
    wall = sum(float(v.get("wall_time_s", 0) or 0) for v in stages.values())
    what = f"score {ev['mean_score']:.1f}" if "mean_score" in ev else f"stages done: {', '.join(stages) or 'none'}"
    return f"done   {run.name}: {what} ({wall:.0f} s of stages) -> {run.run_dir}"


# ---- the grid on Ray ---------------------------------------------------------------------------------
def init_ray(address: str | None, n_cpus: int | None = None):
    """Connect to ``address`` (auto, ray://HOST:PORT) or start a local Ray sized for a small machine."""
    try:
        import ray
    except ImportError as exc:
        raise ImportError("a grid of runs needs Ray: pip install 'ray>=2.9' (or this package's [grid] extra)") from exc
    if not ray.is_initialized():
        if address:
            ray.init(address=address, log_to_driver=False, logging_level="warning")
        else:  # the objects passed are a few strings: a small object store leaves the RAM to the runs
            ray.init(num_cpus=n_cpus or os.cpu_count(), object_store_memory=256 * 1024**2, include_dashboard=False,
                     log_to_driver=False, logging_level="warning")
    return ray


def cpu_argv(argv: Sequence[str]) -> list[str]:
    """A task's train.py arguments with ``--device cpu`` (a task Ray gives no GPU sees none)."""
    out = list(argv)
    if "--device" in out:
        out[out.index("--device") + 1] = "cpu"
    return out


def run_grid(runs: Sequence[GridRun], *, train_script: str, threads: int = 1, device: str = "cpu",
             until: str | None = None, address: str | None = None, max_retries: int = 2,
             progress: bool = True, n_cpus: int | None = None, gpus_per_task: float = 1.0) -> dict:
    """Run every phase of the grid on Ray; returns {"completed": [names], "failed": {name: reason}}.
    Runs whose record shows them complete are skipped (Ray is not even started when all are).

    Each task asks Ray for ``threads`` CPUs, and when ``device`` is cuda ``gpus_per_task`` of a GPU
    (a fraction packs several tasks on one GPU) for every phase but data collection, which runs on
    the CPU; a failed or
    killed task is retried ``max_retries`` times. A failure is reported with its log and the grid
    goes on; a run whose shared work failed retries that work itself in the last phase."""
    from tqdm.auto import tqdm

    done_before = [r for r in runs if is_complete(r, until)]
    runs = [r for r in runs if r not in done_before]
    if done_before:
        print(f"grid: {len(done_before)} runs already complete, skipped")
    if not runs:
        return {"completed": [r.name for r in done_before], "failed": {}}
    ray = init_ray(address, n_cpus)
    have = ray.cluster_resources()
    gpus = gpus_per_task if device.startswith("cuda") else 0
    if device.startswith("cuda") and not (gpus_per_task > 0 and (gpus_per_task <= 1 or float(gpus_per_task).is_integer())):
        raise ValueError(f"--gpus-per-task {gpus_per_task:g}: Ray takes a fraction in (0, 1] or a whole number of GPUs")
    if have.get("CPU", 0) < threads or have.get("GPU", 0) < gpus:  # Ray would leave such tasks pending forever
        raise ValueError(f"each run asks for --threads {threads} CPUs{' and a GPU' if gpus else ''}; the Ray cluster "
                         f"has {have.get('CPU', 0):g} CPUs and {have.get('GPU', 0):g} GPUs: lower --threads "
                         f"{'or use --device cpu ' if gpus else ''}or add nodes")
    remote = ray.remote(num_cpus=threads, max_retries=max_retries, retry_exceptions=True)(run_task)
    plan = plan_phases(runs, until)
    total = sum(len(r) for _, _, r in plan)
    failed: dict[str, str] = {}
    completed: list[str] = [r.name for r in done_before]
    bar = tqdm(total=total, desc="grid", unit="task", disable=not progress, dynamic_ncols=True)
    write = bar.write if progress else print
    for phase, stage, members in plan:
        bar.set_description(f"grid: {phase}")
        pending = {}
        on_gpu = gpus > 0 and stage != "data"  # collection steps MuJoCo on the CPU
        for run in members:
            argv = [*(run.argv if on_gpu else cpu_argv(run.argv)), *(["--until", stage] if stage else [])]
            task = remote.options(num_gpus=gpus if on_gpu else 0)
            pending[task.remote(train_script, argv, os.path.join(run.run_dir, "grid.log"), threads)] = run
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            run = pending.pop(ready[0])
            log = os.path.join(run.run_dir, "grid.log")
            try:
                ray.get(ready[0])
                if phase == "runs":
                    completed.append(run.name)
                    write(run_summary(run))
            except Exception as exc:  # noqa: BLE001  (any task error: report it, keep the grid going)
                lines = str(getattr(exc, "cause", None) or exc).strip().splitlines()
                reason = lines[-1] if lines else type(exc).__name__
                failed[f"{phase}: {run.name}"] = f"{reason} ({_attempts(log)} attempts); log: {log}"
                write(f"FAILED {phase}: {run.name} after {_attempts(log)} attempts -> {run.run_dir} (log: {log})")
            bar.update(1)
            bar.set_postfix(failed=len(failed))
    bar.close()
    return {"completed": completed, "failed": failed}
