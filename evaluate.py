#!/usr/bin/env python
"""Evaluate a trained agent in a target world, or report on many runs.

    python evaluate.py --run runs/HalfCheetah-gravity-0.5/cedge-policy_dyn_data-starts_syn16-cpu-seed0
    python evaluate.py --model policy.zip --task HalfCheetah-gravity-0.5 --episodes 10 --seeds 0 1 2
    python evaluate.py --model RUN/planner --task Walker2d-gravity-0.5 --episodes 5 --seeds 0 --processes 2
    python evaluate.py --model RUN/planner --task Hopper-gravity-0.5 --episodes 5 --seeds 0 --max-episode-steps 300
    python evaluate.py record RUN_DIR          # its compact record, under results/
    python evaluate.py report results/ --out docs --readme README.md   # docs/results.md and the README table

A model is any Stable-Baselines3 zip (SAC, TD3, DDPG, PPO, A2C) or a CEDGE planner directory.
Results (returns and ODRL-normalized scores per seed and episode) go to JSON and CSV.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys

from cedge_agent.experiments.pipeline import agent_stage_of, check_agent_fits, check_device, load_agent
from cedge_agent.experiments.records import make_record, write_record
from cedge_agent.experiments.report import build_report, holds_runs
from cedge_agent.experiments.runs import absolute_outputs, exclusive_run, read_record, shared_run
from cedge_agent.runtime.memory import keep_freed_memory
from cedge_agent.validation import cli_error_line, cli_int
from odrl_envs.atomic import check_can_write_dir, check_no_symlinks
from odrl_envs.evaluation import check_replaces_only_a_rerun, evaluate, evaluation_identity
from odrl_envs.tasks import resolve_task_id


def _evaluate(args) -> int:
    import torch

    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)  # trained weights hold denormal floats (weight decay); on CPU they cost ~2-10x per matmul

    keep_freed_memory()  # freed tensors' memory is reused, not faulted in again (cedge_agent.runtime.memory)

    device = check_device(args.device)
    run_dir = None
    if args.run:
        record = read_record(args.run)
        stages = record["stages"]
        agent_stage = agent_stage_of(record["spec"].get("method", ""))
        if stages.get(agent_stage, {}).get("status") != "done":
            raise ValueError(f"{args.run}: no trained agent yet (stages done: "
                             f"{[s for s, v in stages.items() if v.get('status') == 'done']}); resume train.py")
        model_path = absolute_outputs(os.path.abspath(args.run), stages[agent_stage]["outputs"])["agent"]
        own_task = resolve_task_id(record["spec"]["task"])
        task = resolve_task_id(args.task) if args.task else own_task
        if task != own_task and not args.cross_task:
            raise ValueError(f"{args.run} was trained for {own_task}, not {task}; pass --cross-task to evaluate it "
                             "there anyway (its results then go to eval-TASK/, never over the run's own)")
        label = record.get("label")
        # the run's own results stay its own: another task's go to a directory of their own
        out_dir = args.out or os.path.join(args.run, _results_dir_name(args, None if task == own_task else task))
        run_dir = args.run
    else:
        if not args.model or not args.task:
            raise ValueError("pass --run DIR, or --model PATH together with --task ID")
        model_path, task, label = args.model, resolve_task_id(args.task), os.path.basename(os.path.normpath(args.model))
        out_dir = args.out or os.path.join(os.path.dirname(os.path.abspath(args.model)), _results_dir_name(args, None))
    if os.path.exists(out_dir) and not os.path.isdir(out_dir):
        raise ValueError(f"--out {out_dir} is a file; results go to a directory (results.json, results.csv)")
    # results into the run make this a writer of it; into a directory of their own, a reader beside others
    into_run = run_dir is not None and _within(out_dir, run_dir)
    if into_run:
        check_no_symlinks(out_dir, run_dir)  # a linked eval/ would carry the results out of the run
    # before the agent loads and hours of episodes run: the results must have somewhere to go
    check_can_write_dir(out_dir, "--out", "pass --out a writable directory")
    if run_dir is None:
        hold = contextlib.nullcontext()
    elif into_run:
        hold = exclusive_run(run_dir, "evaluate.py", fix="wait for it to finish, or pass --out DIR to evaluate beside it")
    else:
        hold = shared_run(run_dir, "evaluate.py")
    with hold:
        check_replaces_only_a_rerun(out_dir, _evaluation_of(args, task), overwrite=args.overwrite)
        agent = load_agent(model_path, device=device, processes=args.processes)
        try:
            check_agent_fits(agent, task, cross_task=args.cross_task)
            cut = {"max_episode_steps": args.max_episode_steps} if args.max_episode_steps else None
            result = evaluate(agent, task, episodes=args.episodes, seeds=args.seeds, n_envs=args.n_envs,
                              deterministic=not args.stochastic, env_kwargs=cut)
            result.extra = {"label": label, "agent": model_path}
            if cut:
                result.extra.update(cut)
            if args.processes > 1:
                result.extra["processes"] = args.processes  # actions match one process's to rounding only
            json_path, csv_path = result.save(out_dir)
        finally:
            if hasattr(agent, "close"):
                agent.close()  # a planner's worker processes, also when the evaluation is refused or fails
    for seed, scores in zip(result.seeds, result.normalized_scores):
        print(f"seed {seed}: normalized score {sum(scores) / len(scores):.1f} over {len(scores)} episodes")
    print(f"{result.task}: {result.mean_score:.1f} ± {result.std_score:.1f} (std over seeds); wrote {json_path} and {csv_path}")
    if args.max_episode_steps:
        print(f"episodes cut at {args.max_episode_steps} steps: each score counts only the reward of those steps, "
              "so it is not comparable with full episodes (on tasks whose reward per step is positive, a lower bound)")
    return 0


def _within(path: str, directory: str) -> bool:
    """Whether ``path`` is ``directory`` or below it, by its name or by where its links lead."""
    for p, d in ((os.path.abspath(path), os.path.abspath(directory)),
                 (os.path.realpath(path), os.path.realpath(directory))):
        if os.path.commonpath([p, d]) == d:
            return True
    return False


def _evaluation_of(args, task: str) -> dict:
    return evaluation_identity(task, args.seeds, args.episodes, not args.stochastic, args.max_episode_steps)


def _results_dir_name(args, other_task: str | None) -> str:
    """eval (the run's own task) or eval-TASK (another task), the names the report reads; episodes cut
    short go to eval_maxNsteps[-TASK], which it does not, and never over a run's full evaluation."""
    base = f"eval_max{args.max_episode_steps}steps" if args.max_episode_steps else "eval"
    return base if other_task is None else f"{base}-{other_task}"


def _report(args) -> int:
    records = os.path.isdir(args.runs_dir) and not holds_runs(args.runs_dir)
    md, png = build_report(args.runs_dir, args.out, name="results.md" if records else "report.md", readme=args.readme)
    print(open(md, encoding="utf-8").read())
    print(f"wrote {md} and {png}")
    return 0


def _record(args) -> int:
    for run_dir in args.run_dirs:
        print(f"wrote {write_record(args.to, make_record(run_dir))}")
    return 0


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "report":
        p = argparse.ArgumentParser(prog="evaluate.py report", description="aggregate evaluated runs")
        p.add_argument("runs_dir")
        p.add_argument("--out", default=None, help="where the markdown and plots go (default RUNS_DIR; run "
                       "records: results.md, else report.md)")
        p.add_argument("--readme", default=None, metavar="README.md", help="also fill this file's results block")
        args = p.parse_args(argv[1:])
        handler = _report
    elif argv and argv[0] == "record":
        p = argparse.ArgumentParser(prog="evaluate.py record", description="a compact record of an evaluated run")
        p.add_argument("run_dirs", nargs="+", metavar="RUN_DIR")
        p.add_argument("--to", default="results", help="the records' root (default results/)")
        args = p.parse_args(argv[1:])
        handler = _record
    else:
        p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 1)[1],
                                    formatter_class=argparse.RawDescriptionHelpFormatter)
        p.add_argument("--run", default=None, help="a run directory made by train.py")
        p.add_argument("--model", default=None, help="an SB3 model zip or a CEDGE planner directory")
        p.add_argument("--task", default=None, help="target world id (default: the run's task)")
        p.add_argument("--episodes", type=cli_int(1, 100_000), default=10, help="episodes per seed")
        p.add_argument("--seeds", type=cli_int(0, 2**31 - 1), nargs="+", default=[0, 1, 2])
        p.add_argument("--n-envs", type=cli_int(1, 256), default=5, help="vectorized envs")
        p.add_argument("--cross-task", action="store_true",
                       help="evaluate an agent on a task other than the one it was trained for")
        p.add_argument("--stochastic", action="store_true", help="sample actions instead of deterministic ones")
        p.add_argument("--device", default="cpu")
        p.add_argument("--threads", type=cli_int(1, 512), default=1, help="torch CPU threads")
        p.add_argument("--processes", type=cli_int(1, 512), default=1,
                       help="CEDGE planners on CPU: split each decision over this many 1-thread processes")
        p.add_argument("--max-episode-steps", type=cli_int(1, 1_000_000), default=None, metavar="N",
                       help="cut every episode at N steps (a quick look at a slow planner; default: the task's "
                            "1,000). Results go to eval_maxNsteps/ (which the report leaves out) and record N")
        p.add_argument("--out", default=None, help="results directory (default RUN/eval or next to the model)")
        p.add_argument("--overwrite", action="store_true",
                       help="replace results of another evaluation (other seeds, episodes, action mode or cut) "
                            "in the results directory; without it they are kept and the command refused")
        args = p.parse_args(argv)
        handler = _evaluate
    try:
        return handler(args)
    except KeyboardInterrupt:  # results are written atomically: nothing half-written is left to look whole
        print("evaluate.py: interrupted before its results were complete; every file written is whole, rerun to "
              "evaluate again", file=sys.stderr)
        return 130
    except (ValueError, KeyError, OSError, FloatingPointError) as exc:  # OSError: busy run, unwritable, disk full
        print(f"evaluate.py: error: {cli_error_line(exc)}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
