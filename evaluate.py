#!/usr/bin/env python
"""Evaluate a trained agent in a target world, or report on many runs.

    python evaluate.py --run runs/HalfCheetah-gravity-0.5/cedge-policy-cpu-seed0
    python evaluate.py --model policy.zip --task HalfCheetah-gravity-0.5 --episodes 10 --seeds 0 1 2
    python evaluate.py report runs/            # markdown table + plot of every evaluated run

A model is any Stable-Baselines3 zip (SAC, TD3, DDPG, PPO, A2C) or a CEDGE planner directory.
Results (returns and ODRL-normalized scores per seed and episode) go to JSON and CSV.
"""

from __future__ import annotations

import argparse
import json
import os
import sys


def _evaluate(args) -> int:
    import torch

    from cedge_agent.pipeline import check_device, load_agent

    torch.set_num_threads(args.threads)
    from odrl_envs.evaluation import evaluate

    device = check_device(args.device)
    if args.run:
        run_file = os.path.join(args.run, "run.json")
        if not os.path.exists(run_file):
            raise FileNotFoundError(f"{args.run} is not a run directory (no run.json); train one with train.py")
        with open(run_file, encoding="utf-8") as f:
            record = json.load(f)
        agent_stage = next((s for s in ("planner", "iql") if record["stages"].get(s, {}).get("status") == "done"), None)
        if agent_stage is None:
            raise ValueError(f"{args.run}: no trained agent yet (stages done: "
                             f"{[s for s, v in record['stages'].items() if v.get('status') == 'done']}); resume train.py")
        model_path = record["stages"][agent_stage]["outputs"]["agent"]
        task = args.task or record["spec"]["task"]
        label = record.get("label")
        out_dir = args.out or os.path.join(args.run, "eval")
    else:
        if not args.model or not args.task:
            raise ValueError("pass --run DIR, or --model PATH together with --task ID")
        model_path, task, label = args.model, args.task, os.path.basename(os.path.normpath(args.model))
        out_dir = args.out or os.path.join(os.path.dirname(os.path.abspath(args.model)), "eval")
    agent = load_agent(model_path, device=device)
    result = evaluate(agent, task, episodes=args.episodes, seeds=args.seeds, n_envs=args.n_envs,
                      deterministic=not args.stochastic)
    result.extra = {"label": label, "agent": model_path}
    json_path, csv_path = result.save(out_dir)
    for seed, scores in zip(result.seeds, result.normalized_scores):
        print(f"seed {seed}: normalized score {sum(scores) / len(scores):.1f} over {len(scores)} episodes")
    print(f"{result.task}: {result.mean_score:.1f} ± {result.std_score:.1f} (std over seeds); wrote {json_path} and {csv_path}")
    return 0


def _report(args) -> int:
    from cedge_agent.report import build_report

    md, png = build_report(args.runs_dir, args.out)
    print(open(md, encoding="utf-8").read())
    print(f"wrote {md} and {png}")
    return 0


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "report":
        p = argparse.ArgumentParser(prog="evaluate.py report", description="aggregate evaluated runs")
        p.add_argument("runs_dir")
        p.add_argument("--out", default=None, help="where report.md and report.png go (default RUNS_DIR)")
        args = p.parse_args(argv[1:])
        handler = _report
    else:
        from cedge_agent.validation import cli_int

        p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 1)[1],
                                    formatter_class=argparse.RawDescriptionHelpFormatter)
        p.add_argument("--run", default=None, help="a run directory made by train.py")
        p.add_argument("--model", default=None, help="an SB3 model zip or a CEDGE planner directory")
        p.add_argument("--task", default=None, help="target world id (default: the run's task)")
        p.add_argument("--episodes", type=cli_int(1, 100_000), default=10, help="episodes per seed")
        p.add_argument("--seeds", type=cli_int(0, 2**31 - 1), nargs="+", default=[0, 1, 2])
        p.add_argument("--n-envs", type=cli_int(1, 256), default=5, help="vectorized envs")
        p.add_argument("--stochastic", action="store_true", help="sample actions instead of deterministic ones")
        p.add_argument("--device", default="cpu")
        p.add_argument("--threads", type=cli_int(1, 512), default=1, help="torch CPU threads")
        p.add_argument("--out", default=None, help="results directory (default RUN/eval or next to the model)")
        args = p.parse_args(argv)
        handler = _evaluate
    try:
        return handler(args)
    except (ValueError, KeyError, FileNotFoundError) as exc:
        msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        print(f"evaluate.py: error: {msg}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
