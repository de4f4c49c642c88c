#!/usr/bin/env python
"""Train one method on one target world, stage by stage, resumably.

    python train.py --task HalfCheetah-gravity-0.5 --method cedge-policy --preset cpu
    python train.py --quickstart          # the README's main job

Stages run in order (datasets -> prior -> energies -> planner, or -> reward -> synthetic -> IQL),
each recorded in RUN_DIR/run.json and skipped on rerun; a killed run resumes where it stopped.
Any config field can be overridden: --set cedge.prior.steps=2000 iql.max_steps=10000
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

from cedge_agent.experiments.configs import DATA_CHOICES, GUIDANCE_CHOICES, METHODS
from cedge_agent.experiments.grid import DIE_WITH_PARENT, GridRun, expand_tasks, run_grid
from cedge_agent.experiments.pipeline import UNTIL_CHOICES, Pipeline, check_device
from cedge_agent.experiments.presets import PRESETS, RunSpec, preset_description, resolve_config, run_label
from cedge_agent.experiments.records import has_record, make_record, write_record
from cedge_agent.experiments.runs import absolute_outputs, read_record
from cedge_agent.runtime.memory import keep_freed_memory
from cedge_agent.validation import cli_error_line, cli_int
from odrl_envs.datasets.collection import die_with_parent
from odrl_envs.tasks import resolve_task_id


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 1)[1],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default=None, help="target world id, e.g. HalfCheetah-gravity-0.5 (ODRL spellings work)")
    p.add_argument("--method", default=None, choices=METHODS)
    p.add_argument("--data", default="source+target", choices=DATA_CHOICES, help="datasets for --method iql / td3bc")
    p.add_argument("--guidance", default="all", choices=GUIDANCE_CHOICES, help="energy terms (the paper's ablations)")
    p.add_argument("--preset", default="cpu", choices=PRESETS,
                   help="; ".join(f"{name}: {preset_description(name).rstrip('.')}" for name in PRESETS))
    p.add_argument("--seed", type=cli_int(0, 2**31 - 1), default=0)
    p.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    p.add_argument("--run-dir", default=None, help="default runs/TASK/METHOD-PRESET-seedN")
    p.add_argument("--prior-cache", default=os.path.join("runs", "priors"), help="shared per-robot priors")
    p.add_argument("--source-data", default=None, metavar="PATH",
                   help="your own source dataset: a D4RL, ODRL or odrl_envs hdf5 file, or minari://ID")
    p.add_argument("--target-data", default=None, metavar="PATH", help="your own target dataset (as --source-data)")
    p.add_argument("--target-quality", default=None, choices=["random", "medium", "expert"],
                   help="ODRL's target data quality (default medium, as in the paper)")
    p.add_argument("--config", default=None, metavar="FILE.json|FILE.toml",
                   help="config values over the preset (any subset; --print-config writes a full one); --set applies on top")
    p.add_argument("--set", nargs="*", default=[], metavar="SECTION.FIELD=VALUE", help="config overrides")
    p.add_argument("--no-eval", action="store_true", help="stop after training (evaluate later with evaluate.py)")
    p.add_argument("--threads", type=cli_int(1, 512), default=None,
                   help="torch CPU threads (default 1: these small networks slow down on more threads where "
                        "other work shares the cores; --quickstart: every core)")
    p.add_argument("--print-config", action="store_true", help="print the resolved config and exit")
    p.add_argument("--quickstart", action="store_true",
                   help="the main job: HalfCheetah-gravity-0.5, CEDGE-Planner and CEDGE-Policy, quickstart preset")
    p.add_argument("--until", default=None, choices=UNTIL_CHOICES,
                   help="stop after this stage: data, prior, energies, train (all but the evaluation), evaluate")
    p.add_argument("--runs-root", default="runs", help="where default run directories go: RUNS_ROOT/TASK/METHOD-PRESET-seedN")
    g = p.add_argument_group("a grid of runs (on Ray: local by default)")
    g.add_argument("--tasks", nargs="+", default=None, metavar="TASK|GROUP",
                   help="target worlds or groups: gravity-friction, kinematic-morph, paper, all, ROBOT:GROUP, ROBOT")
    g.add_argument("--methods", nargs="+", default=None, choices=METHODS, metavar="METHOD")
    g.add_argument("--seeds", nargs="+", default=None, type=cli_int(0, 2**31 - 1), metavar="SEED")
    g.add_argument("--address", default=None, help="a Ray cluster to run the grid on: auto or ray://HOST:PORT")
    g.add_argument("--results-dir", default=None, metavar="DIR",
                   help="write each evaluated run's compact record here (e.g. results); a grid skips every run "
                        "whose record with the same task, label, preset, seed and config is already there")
    g.add_argument("--gpus-per-task", type=float, default=1.0, metavar="FRACTION",
                   help="share of a GPU each GPU stage of a grid asks Ray for with --device cuda (e.g. 0.25: four "
                        "runs per GPU); data collection asks for none")
    g.add_argument("--max-retries", type=cli_int(0, 100), default=2,
                   help="times a failed or killed run of a grid is retried (it resumes from its checkpoints)")
    return p


def resolve_run(args, task: str, method: str, seed: int):
    """(spec, validated config, run directory) of one run of these arguments."""

    spec = RunSpec(task=resolve_task_id(task), method=method, data=args.data, guidance=args.guidance,
                   preset=args.preset, seed=seed)
    data_sets = [f"data.{k}_path={os.path.abspath(v) if not v.startswith('minari://') else v}"
                 for k, v in (("source", args.source_data), ("target", args.target_data)) if v]
    if args.target_quality:
        data_sets.append(f"data.target_quality={args.target_quality}")
    config = resolve_config(spec, [*data_sets, *args.set], args.config, device=args.device)
    run_dir = args.run_dir if (args.run_dir and not args.quickstart) else spec.default_run_dir(
        args.run_dir or args.runs_root, run_label(spec, config))
    return spec, config, run_dir


def run_one(args, method: str, until: str | None = None) -> dict:
    spec, config, run_dir = resolve_run(args, args.task, method, args.seed)
    if args.print_config:
        print(json.dumps(config.to_dict(), indent=1))
        return {}
    pipeline = Pipeline(spec, config, run_dir, args.prior_cache, device=args.device)
    print(f"== {pipeline.label} on {spec.task} (preset {spec.preset}, seed {spec.seed}) -> {pipeline.run.dir}")
    record = pipeline.execute(evaluate=not args.no_eval, until=until or args.until)
    if args.results_dir and "evaluate" in record.get("stages", {}):
        print(f"   run record: {write_record(args.results_dir, make_record(pipeline.run.dir))}")
    return {**record, "run_dir": pipeline.run.dir}


def run_quickstart(args) -> list[dict]:
    """The main job on every core: the prior trains on all of them; then CEDGE-Policy's stages run in
    a second process beside the planner's energies and evaluation, one core each (on one core, in turn).

    The second process waits for the energies on the prior cache's lock, then reuses them.
    """
    import subprocess

    import torch

    cores = args.threads or max(1, os.cpu_count() or 1)
    torch.set_num_threads(cores)
    run_one(args, "cedge-planner", until="prior")
    if cores < 2:
        return [run_one(args, method) for method in ("cedge-planner", "cedge-policy")]
    torch.set_num_threads(cores - cores // 2)
    spec, _, policy_dir = resolve_run(args, args.task, "cedge-policy", args.seed)
    child_args = argparse.Namespace(**{**vars(args), "threads": cores // 2})
    os.makedirs(os.path.dirname(os.path.abspath(policy_dir)), exist_ok=True)
    log_path = os.path.abspath(policy_dir) + ".log"
    print(f"== cedge-policy runs beside the planner in a second process ({cores // 2} of {cores} cores); "
          f"its output: {log_path}")
    with open(log_path, "w") as log:
        child = subprocess.Popen([sys.executable, os.path.abspath(__file__), *grid_argv(child_args, spec, policy_dir)],
                                 stdout=log, stderr=subprocess.STDOUT)
        try:
            planner = run_one(args, "cedge-planner")
        except BaseException:
            child.terminate()
            child.wait()
            raise
        rc = child.wait()
    if rc != 0:
        with open(log_path) as f:
            tail = f.read()[-2000:]
        raise OSError(f"cedge-policy failed (exit code {rc}); its output is in {log_path}, ending:\n{tail}")

    return [planner, {**read_record(policy_dir), "run_dir": os.path.abspath(policy_dir)}]


def grid_argv(args, spec, run_dir: str) -> tuple[str, ...]:
    """The train.py arguments of one run of a grid (absolute paths: a task may run elsewhere)."""
    # Ray hands each task its GPU as the only visible one: cuda:N would name a device it cannot see
    device = "cuda" if args.device.startswith("cuda") else args.device
    argv = ["--task", spec.task, "--method", spec.method, "--seed", str(spec.seed), "--preset", spec.preset,
            "--data", spec.data, "--guidance", spec.guidance, "--device", device, "--threads", str(args.threads),
            "--run-dir", os.path.abspath(run_dir), "--prior-cache", os.path.abspath(args.prior_cache)]
    for flag, value in (("--source-data", args.source_data), ("--target-data", args.target_data)):
        if value:
            argv += [flag, value if value.startswith("minari://") else os.path.abspath(value)]
    if args.target_quality:
        argv += ["--target-quality", args.target_quality]
    if args.config:
        argv += ["--config", os.path.abspath(args.config)]
    if args.set:  # relative paths resolved here: a task may run in another working directory
        argv += ["--set", *(_absolute_path_override(o) for o in args.set)]
    if args.no_eval:
        argv.append("--no-eval")
    if args.results_dir:
        argv += ["--results-dir", os.path.abspath(args.results_dir)]
    return tuple(argv)


def _absolute_path_override(override: str) -> str:
    key, sep, value = override.partition("=")
    if sep and key.endswith("_path") and value not in ("", "None", "null") and not value.startswith("minari://"):
        return f"{key}={os.path.abspath(value)}"
    return override


def run_grid_cli(args) -> int:
    """--tasks / --methods / --seeds: every combination; more than one run goes to Ray."""

    if args.quickstart or args.print_config or args.run_dir:
        flag = "--quickstart" if args.quickstart else "--print-config" if args.print_config else "--run-dir"
        print(f"train.py: error: {flag} names one run; a grid puts each run under --runs-root", file=sys.stderr)
        return 2

    if not args.address:  # a local grid on a machine without the GPU stops here, not in every task
        check_device(args.device)
    tasks = expand_tasks(args.tasks or ([args.task] if args.task else []))
    methods = args.methods or ([args.method] if args.method else [])
    if not tasks or not methods:
        print("train.py: a grid needs tasks (--tasks or --task) and methods (--methods or --method)", file=sys.stderr)
        return 2
    runs, recorded = [], []
    for task in tasks:  # every config resolved and validated before anything starts
        for method in methods:
            for seed in args.seeds or [args.seed]:
                spec, config, run_dir = resolve_run(args, task, method, seed)
                if args.results_dir and has_record(args.results_dir, spec, config):
                    recorded.append(spec)
                    continue
                runs.append(GridRun(spec, config, os.path.abspath(run_dir), grid_argv(args, spec, run_dir)))
    if recorded:
        print(f"grid: {len(recorded)} runs already have a record in {args.results_dir}, skipped")
    if not runs:
        return 0
    if len(runs) == 1:
        args.task, args.seed = runs[0].spec.task, runs[0].spec.seed
        return None  # one run: as a plain train.py call
    print(f"grid: {len(tasks)} tasks x {len(methods)} methods x {len(args.seeds or [args.seed])} seeds = "
          f"{len(runs)} runs (preset {args.preset}) under {os.path.abspath(args.runs_root)}")
    outcome = run_grid(runs, train_script=os.path.abspath(__file__), threads=args.threads, device=args.device,
                       until=args.until, address=args.address, max_retries=args.max_retries,
                       gpus_per_task=args.gpus_per_task)
    print(f"grid: {len(outcome['completed'])}/{len(runs)} runs complete, {len(outcome['failed'])} failures")
    for name, reason in outcome["failed"].items():
        print(f"  FAILED {name}: {reason}")
    return 1 if outcome["failed"] else 0


def main(argv=None) -> int:
    """Exit codes: 0 done, 1 a grid run failed, 2 an error (one line), 130 interrupted (Ctrl-C)."""
    try:
        return _main(argv)
    except KeyboardInterrupt:  # every file is written atomically: what was cut off is absent, never half there
        print("train.py: interrupted; finished stages and checkpoints are kept, rerun the same command to resume",
              file=sys.stderr)
        return 130


def _main(argv=None) -> int:
    if os.environ.get(DIE_WITH_PARENT, "").isdigit():  # a task of a grid: end with the Ray worker that ran it

        die_with_parent(int(os.environ.pop(DIE_WITH_PARENT)))
    args = build_parser().parse_args(argv)
    import torch

    if not args.quickstart or args.print_config or args.until:  # the full quickstart sizes its own threads per stage
        args.threads = args.threads or 1
        torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)  # weight decay leaves many weights denormal; on CPU they cost ~10x per matmul

    keep_freed_memory()  # freed tensors' memory is reused, not faulted in again (cedge_agent.runtime.memory)
    if args.tasks or args.methods or args.seeds:
        try:
            code = run_grid_cli(args)
        except (ValueError, KeyError, OSError, ImportError) as exc:
            print(f"train.py: error: {cli_error_line(exc)}", file=sys.stderr)
            return 2
        if code is not None:
            return code
        args.method = args.methods[0] if args.methods else args.method
    if args.quickstart:
        args.task = args.task or "HalfCheetah-gravity-0.5"
        args.preset = "quickstart" if args.preset == "cpu" else args.preset
        methods = ["cedge-planner", "cedge-policy"]
    else:
        if not args.task or not args.method:
            print("train.py: --task and --method are required (or use --quickstart)", file=sys.stderr)
            return 2
        methods = [args.method]
    started = time.time()
    records = []
    try:
        if args.quickstart and not args.print_config and not args.until:
            records = run_quickstart(args)
        else:
            for method in methods:
                records.append(run_one(args, method))
    except (ValueError, KeyError, OSError, FloatingPointError) as exc:  # OSError: busy run, unwritable, disk full
        print(f"train.py: error: {cli_error_line(exc)}", file=sys.stderr)
        return 2
    if args.print_config:
        return 0
    print()
    print(f"finished in {time.time() - started:.0f} s")
    for rec in records:
        stages = rec["stages"]
        ev = stages.get("evaluate", {}).get("outputs")
        if ev:
            ev = absolute_outputs(rec["run_dir"], ev)
        score = f"normalized score {ev['mean_score']:.1f} (return {ev['mean_return']:.1f})" if ev else "not evaluated"
        walls = ", ".join(f"{k} {'reused' if v.get('reused') else format(v.get('wall_time_s', 0), '.0f') + ' s'}"
                          for k, v in stages.items())
        print(f"  {rec['label']:<16} {rec['spec']['task']}: {score}")
        print(f"  {'':<16} stages: {walls}")
        if ev:
            print(f"  {'':<16} results: {ev['results']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
