"""DARA (Liu et al., 2022): dynamics-aware reward augmentation of the source data, then IQL.

Two domain classifiers, on (s, a, s') and on (s, a), are CEDGE's own (`energies.DomainEnergy`,
whose logits are log p(trg | .) / p(src | .)). The source-over-target dynamics log-ratio of a
source transition is

    Delta(s, a, s') = log p(src|s,a,s') / p(trg|s,a,s') - log p(src|s,a) / p(trg|s,a)
                    = z_sa - z_sas,

and its reward becomes r - eta * clip(Delta, -c, c). IQL then trains on the augmented source data
together with the target data (the seed paper's appendix; ODRL's `dara.py` for eta = 0.1, the
clip at 10 and the Gaussian input noise of std 1 while the classifiers train).

Where this differs from ODRL's implementation: ODRL trains the classifiers along with IQL, one
step each, and augments every batch with the classifiers of that moment; here the classifiers
are trained first (`steps`) and the source rewards are augmented once (DARA's paper trains them
first too), so IQL sees one fixed augmented dataset and resumes exactly.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import torch

from cedge_agent.checkpoints import (
    CsvLog,
    check_state_dict,
    config_from_dict,
    hash_arrays,
    load_json,
    load_tensors,
    load_training_state,
    meta_int,
    save_json,
    save_tensors,
    save_training_state,
)
from cedge_agent.models.energies import DomainEnergy
from cedge_agent.runtime.devices import canonical_device, restore_generator
from cedge_agent.validation import INTERVAL, SEED, STEPS, check_fields, integer, number

CLASSIFIER_JSON, CLASSIFIER_TENSORS = "classifiers.json", "classifiers.safetensors"


@dataclass(frozen=True)
class DARAConfig:
    """The reward augmentation; IQL's own settings stay in the `iql` section."""

    eta: float = 0.1  # strength of the source-likeness penalty
    penalty_clip: float = 10.0  # |Delta| is clipped here (DARA's paper)
    hidden: int = 256
    noise_std: float = 1.0  # Gaussian noise on the classifiers' inputs while they train (raw units)
    lr: float = 3e-4
    batch_size: int = 128  # per domain
    steps: int = 50_000
    log_every: int = 500
    ckpt_every: int = 5_000
    seed: int = 0

    def __post_init__(self) -> None:
        check_fields(self, {
            "eta": number(0, 1e3), "penalty_clip": number(0, 1e3, lo_open=True), "hidden": integer(1, 4096),
            "noise_std": number(0, 1e3), "lr": number(0, 1, lo_open=True), "batch_size": integer(1, 65_536),
            "steps": STEPS, "log_every": INTERVAL, "ckpt_every": INTERVAL, "seed": SEED,
        })


def _transitions(data: Mapping[str, np.ndarray], device: torch.device) -> tuple[torch.Tensor, ...]:
    return tuple(torch.as_tensor(np.asarray(data[k], np.float32), device=device)
                 for k in ("observations", "actions", "next_observations"))


def train_classifiers(source: Mapping[str, np.ndarray], target: Mapping[str, np.ndarray], config: DARAConfig,
                      run_dir: str, device: str | torch.device = "cpu", progress: bool = True) -> DomainEnergy:
    """Train the (s, a, s') and (s, a) classifiers on source vs target transitions (raw units, noisy
    inputs); resumable from ``run_dir/classifiers_ckpt.pt``; the result goes to ``run_dir``."""
    from tqdm.auto import tqdm

    device = canonical_device(device)
    src, trg = _transitions(source, device), _transitions(target, device)
    obs_dim, act_dim = src[0].shape[1], src[1].shape[1]
    if (trg[0].shape[1], trg[1].shape[1]) != (obs_dim, act_dim):
        raise ValueError(f"DARA: source (obs {obs_dim}, act {act_dim}) and target "
                         f"(obs {trg[0].shape[1]}, act {trg[1].shape[1]}) transitions differ in size")
    data_hash = hash_arrays({"source": np.concatenate([t.cpu().numpy().reshape(len(t), -1) for t in src], 1),
                             "target": np.concatenate([t.cpu().numpy().reshape(len(t), -1) for t in trg], 1)})
    os.makedirs(run_dir, exist_ok=True)
    torch.manual_seed(config.seed)
    clf = DomainEnergy(obs_dim, act_dim, config.hidden).to(device)
    opt = torch.optim.Adam(clf.parameters(), lr=config.lr)
    gen = torch.Generator(device=device).manual_seed(config.seed)
    ident = {"config": dataclasses.asdict(config), "data": data_hash}
    ckpt = os.path.join(run_dir, "classifiers_ckpt.pt")
    start = 0
    if os.path.isfile(ckpt):
        st = load_training_state(ckpt, device)
        if st["ident"] != ident:
            raise ValueError(f"{ckpt}: a checkpoint of other DARA settings or data; delete it to start over")
        clf.load_state_dict(st["model"])
        opt.load_state_dict(st["opt"])
        restore_generator(gen, st["gen"], config.seed + int(st["step"]), ckpt)
        start = int(st["step"])
    log = CsvLog(os.path.join(run_dir, "classifiers_train.csv"), ["step", "loss"], resume_step=start,
                 tag="dara_classifiers")
    bs, acc, n = config.batch_size, torch.zeros((), device=device), 0
    if start and "acc" in st:  # the loss window open at the checkpoint, so the next logged mean is an uninterrupted run's
        acc, n = st["acc"].to(device), int(st["n"])

    def noisy(batch: tuple[torch.Tensor, ...], idx: torch.Tensor) -> tuple[torch.Tensor, ...]:
        rows = [t[idx] for t in batch]
        return tuple(r + config.noise_std * torch.randn(r.shape, generator=gen, device=device) for r in rows)

    for step in tqdm(range(start, config.steps), initial=start, total=config.steps, desc="DARA classifiers",
                     disable=not progress):
        i_s = torch.randint(len(src[0]), (bs,), generator=gen, device=device)
        i_t = torch.randint(len(trg[0]), (bs,), generator=gen, device=device)
        loss = clf.loss(noisy(src, i_s), noisy(trg, i_t))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        acc += loss.detach()
        n += 1
        done = step + 1
        if done % config.log_every == 0 or done == config.steps:
            value = float(acc) / n
            if not np.isfinite(value):
                raise FloatingPointError(f"DARA classifiers: loss is {value} by step {done}; lower dara.lr")
            log.write(step=done, loss=f"{value:.6f}")
            acc.zero_()
            n = 0
        if done % config.ckpt_every == 0 or done == config.steps:
            save_training_state(ckpt, {"ident": ident, "step": done, "model": clf.state_dict(), "opt": opt.state_dict(),
                                       "gen": gen.get_state(), "acc": acc.detach().clone(), "n": n})
    log.close()
    save_tensors(os.path.join(run_dir, CLASSIFIER_TENSORS), clf.state_dict())
    save_json(os.path.join(run_dir, CLASSIFIER_JSON), {"kind": "dara-classifiers", "config": dataclasses.asdict(config),
                                                       "obs_dim": obs_dim, "act_dim": act_dim, "data": data_hash})
    return clf.eval()


def load_classifiers(run_dir: str, device: str | torch.device = "cpu") -> tuple[DomainEnergy, DARAConfig]:
    where = os.path.join(run_dir, CLASSIFIER_JSON)
    meta = load_json(where)
    if not isinstance(meta, dict) or meta.get("kind") != "dara-classifiers":
        raise ValueError(f"{where}: not a DARA classifier file")
    config = config_from_dict(DARAConfig, meta.get("config"), where)
    clf = DomainEnergy(meta_int(meta, "obs_dim", where), meta_int(meta, "act_dim", where), config.hidden)
    tensors = load_tensors(os.path.join(run_dir, CLASSIFIER_TENSORS))
    check_state_dict(clf, tensors, os.path.join(run_dir, CLASSIFIER_TENSORS))
    clf.load_state_dict(tensors)
    return clf.to(device).eval(), config


@torch.no_grad()
def dynamics_log_ratio(clf: DomainEnergy, data: Mapping[str, np.ndarray], batch: int = 65_536) -> np.ndarray:
    """Delta(s, a, s') = log p(src|s,a,s')/p(trg|s,a,s') - log p(src|s,a)/p(trg|s,a), per transition (N,)."""
    device = next(clf.parameters()).device
    s, a, s2 = _transitions(data, device)
    out = []
    for i in range(0, len(s), batch):
        z_sas, z_sa = clf.logits(s[i : i + batch], a[i : i + batch], s2[i : i + batch])
        out.append((z_sa - z_sas).float().cpu())
    return torch.cat(out).numpy().astype(np.float64)


def augment_rewards(source: Mapping[str, np.ndarray], clf: DomainEnergy, config: DARAConfig) -> dict[str, np.ndarray]:
    """The source data with r - eta * clip(Delta, -c, c); every other array unchanged."""
    delta = np.clip(dynamics_log_ratio(clf, source), -config.penalty_clip, config.penalty_clip)
    out = {k: np.asarray(source[k]) for k in ("observations", "actions", "next_observations", "terminals", "timeouts")
           if k in source}
    out["rewards"] = (np.asarray(source["rewards"], np.float64) - config.eta * delta).astype(np.float32)
    return out


def penalty_summary(clf: DomainEnergy, source: Mapping[str, np.ndarray], target: Mapping[str, np.ndarray]) -> dict:
    """Mean Delta on source and on target transitions: a classifier that tells the worlds apart
    gives source transitions the larger (more source-like) value."""
    return {"delta_source_mean": float(dynamics_log_ratio(clf, source).mean()),
            "delta_target_mean": float(dynamics_log_ratio(clf, target).mean())}
