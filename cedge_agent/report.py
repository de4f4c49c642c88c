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

from odrl_envs.atomic import atomic_write, atomic_write_text

RESULTS_RELPATH = os.path.join("eval", "results.json")


def find_results(runs_dir: str) -> list[dict]:
    """Every evaluated run below `runs_dir`: its results JSON joined with its run record."""
    if not os.path.isdir(runs_dir):
        raise FileNotFoundError(f"runs directory {runs_dir!r} does not exist")
    found = []
    for root, _dirs, files in os.walk(runs_dir):
        name = os.path.basename(root)
        # eval/: the run's own task; eval-TASK/: a cross-task evaluation, filed under its own task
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
    return sorted(found, key=lambda r: (r["task"], r["method"], r["run_dir"]))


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


def build_report(runs_dir: str, out_dir: str | None = None) -> tuple[str, str]:
    """Write `report.md` and `report.png` for all evaluated runs below `runs_dir`."""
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
    md_path = atomic_write_text(os.path.join(out_dir, "report.md"), "\n".join(parts))
    return md_path, png
