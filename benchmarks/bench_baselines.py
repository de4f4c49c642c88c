"""Baseline training speed: updates/s at 256 + 256 per batch (source + target), HalfCheetah sizes.

    python benchmarks/bench_baselines.py [--threads 2] [--window 200] [--repeats 5]

For each learner (IQL for reference, TD3-BC; DARA's training is IQL's on augmented rewards plus
its classifier pre-training, timed as classifier steps/s at 128 + 128; BOSA's two phases at its
128 + 128 batch; MOBODY's two phases) and each variant (float32 eager, bfloat16 compiled), the median of --repeats windows of --window updates, variants
interleaved so background load hits them alike. The load average is printed: other work on the
same cores lowers every figure. Target (issue: baselines): >= 150 updates/s on 2 cores in the fast
path.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
import torch

from cedge_agent.learners.bosa import BOSA, BOSAConfig
from cedge_agent.learners.iql import IQL, IQLConfig
from cedge_agent.learners.mobody import MOBODY, MOBODYConfig
from cedge_agent.learners.offline_rl import MixedSampler
from cedge_agent.learners.td3bc import TD3BC, TD3BCConfig
from cedge_agent.models.energies import DomainEnergy

OBS, ACT = 17, 6  # HalfCheetah


def make(kind: str, dtype: str, compiled: bool):
    torch.manual_seed(0)
    if kind == "IQL":
        learner = IQL(OBS, ACT, IQLConfig(matmul_dtype=dtype, compile=compiled))
    else:
        learner = TD3BC(OBS, ACT, TD3BCConfig(matmul_dtype=dtype, compile=compiled))
    data = torch.randn(200_000, 2 * OBS + 2 * ACT + 2, generator=torch.Generator().manual_seed(0))
    data[:, OBS : OBS + ACT] = data[:, OBS : OBS + ACT].tanh()
    data[:, -1] = 0.0
    return learner, MixedSampler([data[:100_000], data[100_000:]], [256, 256], 0)


def _random_sampler(batch: int, rows: int = 20_000, extra_columns: int = 0) -> MixedSampler:
    """Packed random transitions (squashed actions, no terminals), ``batch`` rows per domain;
    ``extra_columns`` NaN columns after them (BOSA's uncached support mask)."""
    data = torch.randn(rows, 2 * OBS + 2 * ACT + 2, generator=torch.Generator().manual_seed(0))
    data[:, OBS : OBS + ACT] = data[:, OBS : OBS + ACT].tanh()
    data[:, -1] = 0.0
    data = torch.cat([data, torch.full((rows, extra_columns), float("nan"))], 1)
    return MixedSampler([data[: rows // 2], data[rows // 2 :]], [batch, batch], 0)


def _rate(learner, sampler: MixedSampler, window: int, repeats: int) -> float:
    """Median updates/s over ``repeats`` windows, after a 10-update warm-up (which includes any
    one-off `prepare` work, such as BOSA caching its support masks), as the run loop steps."""
    for _ in range(10):
        learner.prepare(sampler)
        learner.update(sampler.sample())
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(window):
            learner.prepare(sampler)
            learner.update(sampler.sample())
        rates.append(window / (time.perf_counter() - t0))
    return float(np.median(rates))


def bosa_rates(window: int, repeats: int) -> list[float]:
    """BOSA's two phases at its own batch (128 + 128), fp32 then bf16: VAE pre-training, supported TD3."""
    torch.manual_seed(0)
    return [_rate(BOSA(OBS, ACT, BOSAConfig(vae_steps=vae_steps, max_steps=10**9, matmul_dtype=dtype)),
                  _random_sampler(128, extra_columns=1), window, repeats)
            for vae_steps, dtype in ((10**9 - 1, "float32"), (0, "float32"), (10**9 - 1, "bfloat16"), (0, "bfloat16"))]


def mobody_rates(window: int, repeats: int) -> list[float]:
    """MOBODY's two phases at 256 + 256 (+ 256 rollout rows): model training, then TD3 with rollouts."""
    torch.manual_seed(0)
    return [_rate(MOBODY(OBS, ACT, MOBODYConfig(model_steps=model_steps, max_steps=10**9, rollout_starts=1000)),
                  _random_sampler(256), window, repeats)
            for model_steps in (10**9 - 1, 0)]


def classifier_rate(window: int, repeats: int) -> float:
    torch.manual_seed(0)
    clf = DomainEnergy(OBS, ACT, 256)
    opt = torch.optim.Adam(clf.parameters(), lr=3e-4)
    src = tuple(torch.randn(128, d) for d in (OBS, ACT, OBS))
    trg = tuple(torch.randn(128, d) for d in (OBS, ACT, OBS))
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(window):
            loss = clf.loss(src, trg)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        rates.append(window / (time.perf_counter() - t0))
    return float(np.median(rates))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--window", type=int, default=200)
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    variants = [("float32", False), ("bfloat16", True)]
    setups = {(k, d, c): make(k, d, c) for k in ("IQL", "TD3BC") for d, c in variants}
    for learner, sampler in setups.values():  # warm-up, compilation included
        for _ in range(20):
            learner.update(sampler.sample())
    rates = {k: [] for k in setups}
    for _ in range(args.repeats):
        for k, (learner, sampler) in setups.items():
            t0 = time.perf_counter()
            for _ in range(args.window):
                learner.update(sampler.sample())
            rates[k].append(args.window / (time.perf_counter() - t0))
    print(f"threads {args.threads}, load average {os.getloadavg()[0]:.2f}, torch {torch.__version__}")
    print("| learner | variant | updates/s (256 + 256) |")
    print("|---|---|---|")
    for (kind, dtype, comp), r in rates.items():
        print(f"| {kind} | {dtype}{' compiled' if comp else ' eager'} | {np.median(r):.0f} |")
    print(f"| DARA classifiers | float32 eager (128 + 128) | {classifier_rate(args.window, args.repeats):.0f} |")
    for (phase, dtype), rate in zip([("VAE pre-training", "float32"), ("supported TD3", "float32"),
                                     ("VAE pre-training", "bfloat16"), ("supported TD3", "bfloat16")],
                                    bosa_rates(args.window, args.repeats)):
        print(f"| BOSA {phase} | {dtype} eager (128 + 128) | {rate:.0f} |")
    for phase, rate in zip(("model training", "TD3 + rollouts (every 1,000 updates)"), mobody_rates(args.window, args.repeats)):
        print(f"| MOBODY {phase} | float32 eager (256 + 256 + 256) | {rate:.0f} |")


if __name__ == "__main__":
    main()
