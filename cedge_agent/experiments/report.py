"""Aggregate evaluation results of many runs into a markdown table and a plot.

A run directory holds `run.json` (task, method label, seed, stage wall times) and
`eval/results.json` (written by `evaluate.py`). Runs of the same task and method label but
different seeds are combined: the table shows mean +- std over seeds of the normalized score,
as in the paper's tables.
"""

from __future__ import annotations

import json
import os
import sys
from collections import defaultdict

import numpy as np

from cedge_agent.experiments.grid import group_tasks
from cedge_agent.experiments.records import read_records
from cedge_agent.experiments.stats import aggregate_scores
from odrl_envs.atomic import atomic_write, atomic_write_text
from odrl_envs.tasks import ROBOTS, get_task, list_tasks

RESULTS_RELPATH = os.path.join("eval", "results.json")


def find_results(runs_dir: str) -> list[dict]:
    """Every evaluated run below `runs_dir`: its compact run records (``results/``) if it holds any,
    else each run directory's results JSON joined with its run record."""
    if not os.path.isdir(runs_dir):
        raise FileNotFoundError(f"runs directory {runs_dir!r} does not exist")
    found = []
    for root, _dirs, files in os.walk(runs_dir):
        name = os.path.basename(root)
        # eval/: the run's own task; eval-TASK/: a cross-task evaluation, filed under its own task
        # (evaluate.py --max-episode-steps writes eval_maxNsteps/: episodes cut short, never reported)
        if "results.json" not in files or not (name == "eval" or name.startswith("eval-")):
            continue
        run_dir = os.path.dirname(root)
        results_path = os.path.join(root, "results.json")
        try:
            with open(results_path, encoding="utf-8") as f:
                results = json.load(f)
            for key in ("task", "seed_mean_scores", "seed_mean_returns"):
                results[key]  # noqa: B018  (a missing key is a damaged file)
            record = {}
            if os.path.exists(os.path.join(run_dir, "run.json")):
                with open(os.path.join(run_dir, "run.json"), encoding="utf-8") as f:
                    record = json.load(f)
        except (OSError, ValueError, KeyError, TypeError) as exc:
            print(f"report: skipping {results_path}: not a readable results file ({exc!r})", file=sys.stderr)
            continue
        found.append(
            {
                "run_dir": run_dir,
                "task": results["task"],
                "method": _method_name(record, results, run_dir),
                "seed_mean_scores": results["seed_mean_scores"],
                "seed_mean_returns": results["seed_mean_returns"],
                "stages": record.get("stages", {}),
                "synthetic_quality": record.get("synthetic_quality"),
            }
        )
    if not found and not holds_runs(runs_dir):
        found = read_records(runs_dir)
    return sorted(found, key=lambda r: (r["task"], r["method"], r["run_dir"]))


def holds_runs(runs_dir: str) -> bool:
    """Whether ``runs_dir`` holds run directories (a ``run.json`` or evaluation results below it),
    rather than compact run records."""
    return any("run.json" in files or "results.json" in files for _root, _dirs, files in os.walk(runs_dir))


def _method_name(record: dict, results: dict, run_dir: str) -> str:
    """The method label, with the preset when the run says it: runs of different budgets never pool."""
    label = record.get("label") or results.get("extra", {}).get("label") or os.path.basename(run_dir)
    preset = record.get("spec", {}).get("preset")
    return f"{label} ({preset})" if preset else label


def aggregate(results: list[dict]) -> dict[tuple[str, str], dict]:
    """(task, method) -> mean, std over seeds and the number of seeds."""
    groups: dict[tuple[str, str], list[float]] = defaultdict(list)
    for r in results:
        groups[(r["task"], r["method"])].extend(r["seed_mean_scores"])
    return {
        key: {"mean": float(np.mean(v)), "std": float(np.std(v)), "n_seeds": len(v)}
        for key, v in sorted(groups.items())
    }


def markdown_table(table: dict[tuple[str, str], dict]) -> str:
    """Rows: tasks; columns: methods; cells: mean +- std (n seeds) of the normalized score."""
    tasks = sorted({t for t, _ in table})
    methods = sorted({m for _, m in table})
    lines = ["| task | " + " | ".join(methods) + " |", "|---|" + "---|" * len(methods)]
    for task in tasks:
        cells = []
        for method in methods:
            cell = table.get((task, method))
            cells.append("" if cell is None else f"{cell['mean']:.1f} ± {cell['std']:.1f} (n={cell['n_seeds']})")
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot(table: dict[tuple[str, str], dict], path: str) -> str:
    """Grouped bar chart of normalized scores (error bars: std over seeds), saved as PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = sorted({t for t, _ in table})
    methods = sorted({m for _, m in table})
    width = 0.8 / max(len(methods), 1)
    fig, ax = plt.subplots(figsize=(max(6, 1.8 * len(tasks) * max(1, len(methods)) / 2), 4))
    for i, method in enumerate(methods):
        xs, means, stds = [], [], []
        for j, task in enumerate(tasks):
            if (task, method) in table:
                xs.append(j + (i - (len(methods) - 1) / 2) * width)
                means.append(table[(task, method)]["mean"])
                stds.append(table[(task, method)]["std"])
        ax.bar(xs, means, width, yerr=stds, capsize=3, label=method)
    ax.set_xticks(range(len(tasks)))
    ax.set_xticklabels(tasks, rotation=15)
    ax.set_ylabel("normalized score (ODRL reference)")
    ax.axhline(0, color="black", linewidth=0.5)
    ax.legend(fontsize=8)
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=120, format="png"))
    plt.close(fig)
    return path


def prior_curves(runs_dir: str) -> dict[str, list[dict[str, float]]]:
    """Training logs of the priors below ``runs_dir`` that measured their model error:
    prior directory name -> rows (step, loss, model_error, a0_error_k1) of the measured steps."""
    import csv

    out = {}
    for root, _, files in sorted(os.walk(runs_dir)):
        if "prior_train.csv" not in files:
            continue
        with open(os.path.join(root, "prior_train.csv"), encoding="utf-8") as f:
            rows = [r for r in csv.DictReader(f) if r.get("model_error")]
        if rows:
            out[os.path.basename(root)] = [{k: float(r[k]) for k in ("step", "loss", "model_error", "a0_error_k1")}
                                           for r in rows]
    return out


def plot_prior_curves(curves: dict[str, list[dict[str, float]]], path: str) -> str:
    """Loss, model error (true-simulator RMSE of samples) and a0 error against training step, as PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for name, rows in curves.items():
        steps = [r["step"] for r in rows]
        for ax, key in zip(axes, ("loss", "model_error", "a0_error_k1")):
            ax.plot(steps, [r[key] for r in rows], marker="o", markersize=3, label=name)
    for ax, title in zip(axes, ("training loss", "model error (RMSE of s' vs the source simulator)",
                                "a0 error at k = 1 (MSE)")):
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("step")
    axes[1].legend(fontsize=7)
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    plt.close(fig)
    return path


def learning_curves(runs_dir: str) -> dict[str, list[tuple[float, float]]]:
    """Evaluations during training of the offline learners below ``runs_dir`` (their ``log.csv``
    rows with an ``eval_normalized_score``): 'task / run / learner' -> [(step, score), ...]."""
    import csv

    out = {}
    for root, _, files in sorted(os.walk(runs_dir)):
        if "log.csv" not in files:
            continue
        try:
            with open(os.path.join(root, "log.csv"), encoding="utf-8") as f:
                rows = [(float(r["step"]), float(r["eval_normalized_score"])) for r in csv.DictReader(f)
                        if r.get("eval_normalized_score")]
        except (OSError, ValueError, KeyError) as exc:
            print(f"report: skipping {os.path.join(root, 'log.csv')}: {exc!r}", file=sys.stderr)
            continue
        if rows:
            out[os.path.relpath(root, runs_dir)] = rows
    return out


def plot_learning_curves(curves: dict[str, list[tuple[float, float]]], path: str) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for name, rows in curves.items():
        ax.plot([r[0] for r in rows], [r[1] for r in rows], marker="o", markersize=3, label=name)
    ax.set_xlabel("training step")
    ax.set_ylabel("normalized score during training")
    ax.legend(fontsize=7)
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    plt.close(fig)
    return path


def _prior_table(curves: dict[str, list[dict[str, float]]]) -> str:
    lines = ["| prior | steps | loss | model error | a0 error (k = 1) |", "|---|---|---|---|---|"]
    for name, rows in curves.items():
        r = rows[-1]
        lines.append(f"| {name} | {r['step']:.0f} | {r['loss']:.4f} | {r['model_error']:.3f} | {r['a0_error_k1']:.4f} |")
    return "\n".join(lines)


def _stage_table(results: list[dict]) -> str:
    stages = sorted({s for r in results for s in r["stages"]})
    if not stages:
        return ""
    lines = ["| run | " + " | ".join(stages) + " |", "|---|" + "---|" * len(stages)]
    for r in results:
        cells = []
        for s in stages:
            info = r["stages"].get(s)
            if not info:
                cells.append("")
            elif info.get("reused"):
                cells.append("reused")
            else:
                cells.append(f"{info.get('wall_time_s', float('nan')):.0f} s")
        lines.append(f"| {os.path.relpath(r['run_dir'])} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _quality_table(results: list[dict]) -> str:
    rows = [r for r in results if r.get("synthetic_quality")]
    if not rows:
        return ""
    keys = list(rows[0]["synthetic_quality"].keys())
    lines = ["| run | " + " | ".join(keys) + " |", "|---|" + "---|" * len(keys)]
    for r in rows:
        q = r["synthetic_quality"]
        lines.append(
            f"| {os.path.relpath(r['run_dir'])} | "
            + " | ".join(f"{q[k]:.4g}" if isinstance(q.get(k), (int, float)) else str(q.get(k, "")) for k in keys)
            + " |"
        )
    return "\n".join(lines)


# ---- the paper's layout: rows robot x shift x level, a column per method, totals, aggregates -------
BLOCKS = (("Gravity and friction shifts", ("gravity", "friction"), "gravity-friction"),
          ("Kinematic and morphology shifts", ("kinematic", "morph"), "kinematic-morph"))
LEVEL_SHORT = {"easy": "E", "medium": "M", "hard": "H"}


def run_scores(results: list[dict]) -> dict[tuple[str, str], list[float]]:
    """(task, method) -> one score per run (its mean over evaluation seeds): the spread of these is
    the spread over training seeds, as the paper's tables report it."""
    scores: dict[tuple[str, str], list[float]] = defaultdict(list)
    for r in results:
        scores[(r["task"], r["method"])].append(float(np.mean(r["seed_mean_scores"])))
    return dict(scores)


def _row_label(task: str) -> tuple[str, str, str]:
    t = get_task(task)
    shift = t.kind if t.part is None else f"{t.kind}-{t.part}"
    return t.robot, shift, t.level if t.kind in ("gravity", "friction") else LEVEL_SHORT.get(t.level, t.level)


def _block_rows(scored_tasks: set[str], kinds: tuple[str, ...], group: str) -> list[str]:
    """Every task of the block's group for each robot with a result in the block (rows without a
    result stay, empty), plus any other scored task of those kinds (e.g. an easy level)."""

    rows = []
    for robot in ROBOTS:
        mine = {t for t in scored_tasks if get_task(t).robot == robot and get_task(t).kind in kinds}
        if mine:
            wanted = set(group_tasks(group, robot)) | mine
            rows += [t.id for t in list_tasks(robot) if t.id in wanted]
    return rows


def paper_tables(results: list[dict], reps: int = 2000) -> tuple[str, dict[str, dict]]:
    """Markdown in the layout of the paper's Tables (best in bold, second best in italics per row,
    a total per method) with IQM and mean over the block's tasks every method has, each with a 95%
    stratified-bootstrap interval; and {block title: aggregates} for the plot."""

    scores = run_scores(results)
    scored = {t for t, _ in scores}
    parts, aggregates = [], {}
    for title, kinds, group in BLOCKS:
        rows = _block_rows(scored, kinds, group)
        if not rows:
            continue
        methods = sorted({m for t, m in scores if t in rows})
        lines = [f"### {title}", "", "| robot | shift | level | " + " | ".join(methods) + " |",
                 "|---|---|---|" + "---|" * len(methods)]
        totals = {m: [0.0, 0] for m in methods}
        for task in rows:
            robot, shift, level = _row_label(task)
            means = {m: float(np.mean(scores[(task, m)])) for m in methods if (task, m) in scores}
            shown = {m: round(v, 1) for m, v in means.items()}  # ranks by what the table prints
            rank = {m: 1 + sum(o > v for o in shown.values()) for m, v in shown.items()}  # ties share a rank
            cells = []
            for m in methods:
                if m not in means:
                    cells.append("")
                    continue
                v = scores[(task, m)]
                cell = f"{means[m]:.1f} ± {float(np.std(v)):.1f}" + (f" (n={len(v)})" if len(v) != 1 else "")
                if len(means) > 1 and rank[m] == 1:
                    cell = f"**{cell}**"
                elif rank[m] == 2:  # after a tie for first, no second best
                    cell = f"_{cell}_"
                cells.append(cell)
                totals[m][0] += means[m]
                totals[m][1] += 1
            lines.append(f"| {robot} | {shift} | {level} | " + " | ".join(cells) + " |")
        scored_rows = sum(1 for t in rows if any((t, m) in scores for m in methods))
        lines.append("| **total** | | | " + " | ".join(
            f"{tot:.1f}" + ("" if n == scored_rows else f" ({n} of {scored_rows} rows)") for tot, n in totals.values()) + " |")
        common = [t for t in rows if all((t, m) in scores for m in methods)]
        n_runs = sorted({len(scores[(t, m)]) for t in common for m in methods})
        lines += ["", f"Aggregates over the {len(common)} tasks every method has "
                      f"(runs per task: {', '.join(map(str, n_runs)) or 'none'}; 95% stratified-bootstrap intervals, "
                      f"{reps} resamples{'; one run per task gives them no width' if n_runs == [1] else ''}):", ""]
        if common:
            agg = aggregate_scores({m: [scores[(t, m)] for t in common] for m in methods}, reps=reps)
            aggregates[title] = agg
            lines += ["| method | IQM [95% CI] | mean [95% CI] |", "|---|---|---|"]
            for m in methods:
                lines.append(f"| {m} | " + " | ".join(
                    f"{agg[m][k][0]:.1f} [{agg[m][k][1]:.1f}, {agg[m][k][2]:.1f}]" for k in ("IQM", "mean")) + " |")
        else:
            lines.append("(no task has a result of every method)")
        parts.append("\n".join(lines))
    return "\n\n".join(parts), aggregates


def plot_aggregates(aggregates: dict[str, dict], path: str) -> str:
    """IQM and mean with their intervals, per method, one row of panels per block."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(aggregates), 2, figsize=(10, 0.5 + 0.45 * max(len(a) for a in aggregates.values())
                                                          * len(aggregates) + 1), squeeze=False)
    for row, (title, agg) in enumerate(aggregates.items()):
        methods = list(agg)
        for col, stat in enumerate(("IQM", "mean")):
            ax = axes[row][col]
            points = [agg[m][stat][0] for m in methods]
            err = [[p - agg[m][stat][1] for p, m in zip(points, methods)],
                   [agg[m][stat][2] - p for p, m in zip(points, methods)]]
            ax.barh(range(len(methods)), points, xerr=err, capsize=3, color="tab:blue", alpha=0.7)
            ax.set_yticks(range(len(methods)))
            ax.set_yticklabels(methods, fontsize=8)
            ax.set_title(f"{title}: {stat}", fontsize=9)
            ax.set_xlabel("normalized score")
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=120, format="png"))
    plt.close(fig)
    return path


PAPER_TABLE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "paper_table1.json")


def paper_reference_table() -> str:
    """The paper's own Table 1 (gravity and friction shifts, medium target data, mean ± std over 3
    seeds), as markdown: the numbers these runs are compared with."""
    with open(PAPER_TABLE, encoding="utf-8") as f:
        table = json.load(f)
    methods = table["columns"]
    lines = [f"From {table['source']}.", "", "| task | " + " | ".join(methods) + " |", "|---|" + "---|" * len(methods)]
    for row in table["rows"]:
        lines.append(f"| {row['task']} | " + " | ".join(f"{row[m][0]:.1f} ± {row[m][1]:.1f}" for m in methods) + " |")
    return "\n".join(lines)


README_START, README_END = "<!-- results:start -->", "<!-- results:end -->"


def fill_readme(path: str, table: str) -> str:
    """Put ``table`` between the results markers of a README (everything else unchanged)."""
    with open(path, encoding="utf-8") as f:
        text = f.read()
    if README_START not in text or README_END not in text:
        raise ValueError(f"{path}: no {README_START} ... {README_END} block to fill")
    head, rest = text.split(README_START, 1)
    _, tail = rest.split(README_END, 1)
    return atomic_write_text(path, f"{head}{README_START}\n{table}\n{README_END}{tail}")


def build_report(runs_dir: str, out_dir: str | None = None, name: str = "report.md",
                 readme: str | None = None) -> tuple[str, str]:
    """Write ``name`` (markdown) and its plots for all evaluated runs below `runs_dir`, and the
    task x method table into ``readme``'s results block when given."""
    results = find_results(runs_dir)
    if not results:
        raise FileNotFoundError(
            f"no evaluated runs below {runs_dir!r} (looked for */eval/results.json); "
            "run `python evaluate.py --run DIR` first"
        )
    out_dir = out_dir or runs_dir
    os.makedirs(out_dir, exist_ok=True)
    table = aggregate(results)
    png = plot(table, os.path.join(out_dir, "report.png"))
    parts = [
        "# Results",
        "",
        "Normalized score (100 * (J - min) / (max - min), ODRL's reference returns), mean ± std over seeds.",
        "",
        markdown_table(table),
    ]
    paper, aggregates = paper_tables(results)
    if paper:
        parts += ["", "## In the paper's layout", "",
                  "Rows robot x shift x level (M / H: medium / hard); mean ± std over runs (training seeds) "
                  "of each run's mean score; best in bold, second best in italics; empty cells: not run.", "", paper]
        if aggregates:
            agg_png = plot_aggregates(aggregates, os.path.join(out_dir, "aggregates.png"))
            parts += ["", f"![aggregates]({os.path.basename(agg_png)})"]
    parts += ["", "## The paper's Table 1, for reference", "", paper_reference_table()]
    stage_table = _stage_table(results)
    if stage_table:
        parts += ["", "## Wall time of each stage", "", stage_table]
    quality = _quality_table(results)
    if quality:
        parts += ["", "## Synthetic data: mean target-dynamics error of transitions", "", quality]
    curves = prior_curves(runs_dir)
    if curves:
        curve_png = plot_prior_curves(curves, os.path.join(out_dir, "prior_model_error.png"))
        parts += ["", "## Priors: model error during training", "", _prior_table(curves), "",
                  f"![prior model error]({os.path.basename(curve_png)})"]
    learning = learning_curves(runs_dir)
    if learning:
        learning_png = plot_learning_curves(learning, os.path.join(out_dir, "learning_curves.png"))
        parts += ["", "## Learning curves (evaluations during training)", "",
                  f"![learning curves]({os.path.basename(learning_png)})"]
    parts += ["", f"![scores]({os.path.basename(png)})", ""]
    parts[0:0] = ["<!-- generated by `python evaluate.py report`; edit the runs, not this file -->", ""]
    md_path = atomic_write_text(os.path.join(out_dir, name), "\n".join(parts))
    if readme:
        fill_readme(readme, markdown_table(table))
    return md_path, png
