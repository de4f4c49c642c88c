"""The per-seed table of CEDGE-Policy variants that the stop-31 to stop-33 result scripts print:
each run's 40 episodes (eval/ seed 0 + eval30/ seeds 1-3), looked up in the committed record
folders of this directory."""
import json
import os

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))


def roots(*folders: str, task: str = "HalfCheetah-gravity-0.5") -> list[str]:
    return [os.path.join(HERE, d, task) for d in folders]


def run_dir(roots: list[str], run: str) -> str | None:
    return next((os.path.join(r, run) for r in roots if os.path.isfile(os.path.join(r, run, "eval30", "results.json"))), None)


def episodes(path: str) -> np.ndarray:
    out = []
    for e in ("eval", "eval30"):
        with open(os.path.join(path, e, "results.json")) as f:
            out += [x for row in json.load(f)["normalized_scores"] for x in row]
    return np.array(out)


def filtered_rmse(path: str) -> str:
    with open(os.path.join(path, "run.json")) as f:
        q = json.load(f)["stages"].get("synthetic", {}).get("outputs", {}).get("quality")
    return f"{q['guided_filtered_dynamics_rmse']:.3f}" if q else ""


def print_seed_table(variants: dict[str, str], roots: list[str], seeds=range(5), low: float = 40) -> dict[str, dict[int, np.ndarray]]:
    """Print one row per seed and one line per variant (counting the episodes below `low`); return
    {variant: {seed: episodes}}."""
    print(f"{'seed':>4} " + " ".join(f"{name:>28}" for name in variants))
    table: dict[str, dict[int, np.ndarray]] = {name: {} for name in variants}
    for seed in seeds:
        cells = []
        for name, pattern in variants.items():
            path = run_dir(roots, pattern.format(seed))
            if path is None:
                cells.append(f"{'-':>28}")
                continue
            a = table[name][seed] = episodes(path)
            rmse = filtered_rmse(path)
            cells.append(f"{f'{a.mean():.2f} ± {a.std(ddof=1) / np.sqrt(len(a)):.2f} ({(a < low).sum()} < {low:g})' + (f' {rmse}' if rmse else ''):>28}")
        print(f"{seed:>4} " + " ".join(cells))
    print(f"per cell: mean ± standard error over 40 episodes, (episodes below {low:g}), guided + filtered target-dynamics RMSE")
    for name, by_seed in table.items():
        m = np.array([a.mean() for a in by_seed.values()])
        if len(m):
            print(f"{name}: seeds {sorted(by_seed)}, mean {m.mean():.2f} ± {m.std(ddof=1) if len(m) > 1 else 0:.2f} (std over seeds)")
    return table
