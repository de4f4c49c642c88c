"""The shared offline-RL core: what IQL and every baseline learner have in common.

- data: validation of D4RL-layout datasets, the observation normalizer of the batch mixture, the
  locomotion reward scale, content fingerprints, and `MixedSampler` (one batch share per dataset);
- `OfflineLearner`: the normalizer and action bounds of a policy, the packed transition tensor
  every learner indexes, SB3's `predict()` contract, weights-only save and load with finiteness
  checks;
- networks every learner uses (`mlp`, the batched `TwinQ`);
- `train_offline`: the run loop (tqdm bar, CSV log, periodic evaluation in the target world,
  resumable checkpoints, final weights, export), the same for every algorithm.

An algorithm module subclasses `OfflineLearner` with its config, networks, `losses`/`update`,
`act` and the state of its own networks, and reads top to bottom as its losses and its update.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from cedge_agent.checkpoints import CsvLog
from cedge_agent.runtime.devices import canonical_device, restore_generator
from cedge_agent.runtime.precision import warn_if_emulated
from cedge_agent.validation import check_fields
from odrl_envs.atomic import atomic_write, atomic_write_bytes, atomic_write_json
from odrl_envs.datasets.episodes import episode_bounds
from odrl_envs.evaluation import rollout_returns
from odrl_envs.scores import normalized_score

REQUIRED_KEYS = ("observations", "actions", "rewards", "next_observations", "terminals")
EVAL_FIELDS = ("eval_return_mean", "eval_return_std", "eval_normalized_score")


# --------------------------------------------------------------------------------------------------
# Data: validation, normalizer, fingerprints, batches from several datasets
# --------------------------------------------------------------------------------------------------
def validate_dataset(data: Mapping[str, np.ndarray], name: str = "dataset") -> tuple[int, int, int]:
    """Check a D4RL-layout transition dict; returns (N, obs_dim, act_dim).

    Needs observations (N, obs), actions (N, act), rewards (N,) or (N, 1), next_observations
    (N, obs), terminals (N,); all finite.
    """
    missing = [k for k in REQUIRED_KEYS if k not in data]
    if missing:
        raise KeyError(
            f"{name}: missing key(s) {missing}; a D4RL-layout dataset needs {list(REQUIRED_KEYS)} "
            "(build next_observations from the episodes if your file lacks them)"
        )
    obs = np.asarray(data["observations"])
    act = np.asarray(data["actions"])
    if obs.ndim != 2 or act.ndim != 2:
        raise ValueError(
            f"{name}: observations and actions must be 2-D (N, dim); got {obs.shape} and {act.shape}"
        )
    n = obs.shape[0]
    if n == 0:
        raise ValueError(f"{name}: dataset is empty (0 transitions)")
    shapes = {
        "actions": (act.shape[0], n),
        "rewards": (np.asarray(data["rewards"]).reshape(-1).shape[0], n),
        "next_observations": (np.asarray(data["next_observations"]).shape[0], n),
        "terminals": (np.asarray(data["terminals"]).reshape(-1).shape[0], n),
    }
    bad = {k: got for k, (got, want) in shapes.items() if got != want}
    if bad:
        raise ValueError(f"{name}: length mismatch with observations ({n}): {bad}")
    if np.asarray(data["next_observations"]).shape != obs.shape:
        raise ValueError(
            f"{name}: next_observations shape {np.asarray(data['next_observations']).shape} != "
            f"observations shape {obs.shape}"
        )
    for k in ("observations", "actions", "rewards", "next_observations"):
        if not np.all(np.isfinite(np.asarray(data[k], dtype=np.float64))):
            raise ValueError(f"{name}: {k} holds non-finite values (NaN or inf); clean the dataset first")
    return n, obs.shape[1], act.shape[1]


def fit_normalizer(
    datasets: Sequence[Mapping[str, np.ndarray]], weights: Sequence[float], std_min: float = 1e-3
) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std (obs_dim,) float32 of the observations under the batch mixture.

    Each dataset enters with its weight (its share of the batch), so the normalizer matches the
    distribution the networks are trained on. std is floored at std_min.
    """
    w = np.asarray(weights, np.float64) / float(np.sum(weights))
    means = [np.asarray(d["observations"], np.float64).mean(0) for d in datasets]
    sq = [np.square(np.asarray(d["observations"], np.float64)).mean(0) for d in datasets]
    mean = sum(wi * m for wi, m in zip(w, means))
    var = sum(wi * s for wi, s in zip(w, sq)) - mean**2
    std = np.sqrt(np.maximum(var, 0.0))
    return mean.astype(np.float32), np.maximum(std, std_min).astype(np.float32)


def episode_return_scale(data: Mapping[str, np.ndarray]) -> float:
    """IQL's locomotion reward scale 1000 / (max episode return - min episode return).

    Episodes are cut at terminals and timeouts (`odrl_envs.datasets.episodes`). Use the result as
    `IQLConfig.reward_scale`; compute it on a dataset of whole episodes (source or target), not
    on synthetic segments.
    """

    r = np.asarray(data["rewards"], np.float64).reshape(-1)
    timeouts = data.get("timeouts", np.zeros_like(r, dtype=bool))
    returns = [r[a:b].sum() for a, b in episode_bounds(data["terminals"], timeouts)]
    spread = max(returns) - min(returns) if len(returns) >= 2 else 0.0
    if spread <= 0:
        raise ValueError(
            "episode_return_scale: need at least two episodes with different returns; "
            f"got {len(returns)} episode(s)"
        )
    return float(1000.0 / spread)  # a Python float: the same value and type after a JSON round trip


def dataset_fingerprint(datasets: Sequence[Mapping[str, np.ndarray]]) -> str:
    """sha256 over the arrays a learner trains on (so a resume against other data is refused)."""
    h = hashlib.sha256()
    for d in datasets:
        for k in REQUIRED_KEYS:
            a = np.ascontiguousarray(np.asarray(d[k]).reshape(len(d[k]), -1).astype(np.float32))
            h.update(k.encode())
            h.update(str(a.shape).encode())
            h.update(a.tobytes())
    return h.hexdigest()



class MixedSampler:
    """Draws b_i rows uniformly (with replacement) from each packed dataset i and concatenates them."""

    def __init__(self, packed: Sequence[torch.Tensor], batch_sizes: Sequence[int], seed: int) -> None:
        self.data = torch.cat(list(packed))
        self.sizes = [int(p.shape[0]) for p in packed]
        self.offsets = np.cumsum([0] + self.sizes[:-1]).tolist()
        self.batch_sizes = [int(b) for b in batch_sizes]
        self.generator = torch.Generator(device=self.data.device).manual_seed(seed)  # indices drawn where the data are

    def sample(self) -> torch.Tensor:
        idx = torch.cat(
            [
                torch.randint(n, (b,), generator=self.generator, device=self.data.device) + off
                for n, b, off in zip(self.sizes, self.batch_sizes, self.offsets)
            ]
        )
        return self.data.index_select(0, idx)


# --------------------------------------------------------------------------------------------------
# The learners' configs: JSON round trip and the checks of what the run loop reads
# --------------------------------------------------------------------------------------------------
class LearnerConfig:
    """Mixin of every learner's frozen config dataclass. Its ``__post_init__`` refuses, naming them,
    fields of another type than their default's, non-finite floats, and the fields whose checks fail:
    the run loop's (batch_size, max_steps, action_clip_eps, obs_std_min, eval_every, eval_episodes,
    log_every, checkpoint_every, seed) and the algorithm's own (``checks()``)."""

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str):
        return cls(**json.loads(text))

    def checks(self) -> dict[str, bool]:
        """The algorithm's own field checks (name -> holds), run after the type checks."""
        return {}

    def __post_init__(self) -> None:
        check_fields(self, {})  # every float finite
        wrong = [f"{f.name}={getattr(self, f.name)!r} (expected {type(f.default).__name__})"
                 for f in dataclasses.fields(self) if not _of_type(getattr(self, f.name), type(f.default))]
        if wrong:  # before the range checks, which a string or a bool would pass or crash
            raise ValueError(f"{type(self).__name__}: wrong type for {', '.join(wrong)}")
        loop = {
            "batch_size": self.batch_size > 0, "max_steps": self.max_steps > 0,
            "action_clip_eps": 0 < self.action_clip_eps < 1, "obs_std_min": self.obs_std_min > 0,
            "eval_every": self.eval_every >= 0, "eval_episodes": self.eval_episodes > 0,
            "log_every": self.log_every > 0, "checkpoint_every": self.checkpoint_every > 0, "seed": self.seed >= 0,
        }
        bad = [k for k, ok in {**loop, **self.checks()}.items() if not ok]
        if bad:
            raise ValueError(f"{type(self).__name__}: invalid {', '.join(f'{k}={getattr(self, k)!r}' for k in bad)}; "
                             "see the field comments for the valid ranges")


def _of_type(value: Any, kind: type) -> bool:
    """A config value of its field's default type: bools are not ints, ints are fine for floats."""
    if kind is bool or isinstance(value, bool):
        return kind is bool and isinstance(value, bool)
    if kind is float:
        return isinstance(value, (int, float))
    return isinstance(value, kind)


# --------------------------------------------------------------------------------------------------
# The learner base: normalizer, action bounds, packed data, predict, weights-only persistence
# --------------------------------------------------------------------------------------------------
class OfflineLearner:
    """What every offline learner here shares. Subclasses set ``NAME`` and ``FORMAT``, build their
    networks in ``_build()``, and implement ``update(batch)``, ``act(obs, deterministic)``,
    ``network_state()`` / ``load_network_state(state)``.

    The config must have ``reward_scale``, ``reward_bias``, ``action_clip_eps`` and ``to_json`` /
    ``from_json``. Observations are normalized with (obs_mean, obs_std); actions live in [-1, 1]
    ("squashed", SB3's scale) inside the learner and in [action_low, action_high] outside.
    """

    NAME = "learner"
    FORMAT = ""
    CONFIG: type = object
    NETWORKS: tuple[str, ...] = ()  # attributes saved (and checked finite) as state dicts

    def __init__(self, obs_dim: int, act_dim: int, config: Any = None, obs_mean: np.ndarray | None = None,
                 obs_std: np.ndarray | None = None, action_low: np.ndarray | float = -1.0,
                 action_high: np.ndarray | float = 1.0, device: str | torch.device = "cpu") -> None:
        self.obs_dim, self.act_dim = int(obs_dim), int(act_dim)
        self.config = config if config is not None else self.CONFIG()  # the algorithm's defaults
        self.device = canonical_device(device)
        warn_if_emulated(getattr(self.config, "matmul_dtype", "float32"), self.device, self.NAME)
        self.obs_mean = np.zeros(obs_dim, np.float32) if obs_mean is None else np.asarray(obs_mean, np.float32)
        self.obs_std = np.ones(obs_dim, np.float32) if obs_std is None else np.asarray(obs_std, np.float32)
        self.action_low = np.broadcast_to(np.asarray(action_low, np.float32), (act_dim,)).copy()
        self.action_high = np.broadcast_to(np.asarray(action_high, np.float32), (act_dim,)).copy()
        if self.obs_mean.shape != (obs_dim,) or self.obs_std.shape != (obs_dim,):
            raise ValueError(f"{self.NAME}: obs_mean/obs_std must have shape ({obs_dim},)")
        if np.any(self.obs_std <= 0) or not np.all(np.isfinite(self.obs_mean)):
            raise ValueError(f"{self.NAME}: obs_std must be positive and obs_mean finite")
        if not np.all(self.action_high > self.action_low) or not np.all(np.isfinite(self.action_high - self.action_low)):
            raise ValueError(
                f"{self.NAME}: action bounds must be finite with high > low; got low={self.action_low}, "
                f"high={self.action_high}"
            )
        self._mean_t = torch.as_tensor(self.obs_mean, device=self.device)
        self._std_t = torch.as_tensor(self.obs_std, device=self.device)
        self.step = 0
        self._build()

    def _build(self) -> None:
        raise NotImplementedError

    def prepare(self, sampler: MixedSampler) -> None:
        """Called by the run loop before every update with the sampler that feeds it: a learner that
        caches a per-row quantity in its packed data (BOSA's support mask) fills it here."""

    # ---- data -------------------------------------------------------------------------------------
    def pack_transitions(self, data: Mapping[str, np.ndarray]) -> torch.Tensor:
        """One dataset -> a (N, width) float32 tensor on the device, columns:
        [norm obs (obs) | squashed action (act) | atanh(squashed action) (act) | scaled reward (1) |
         norm next obs (obs) | terminal (1)]. Done once, so an update only indexes rows.
        """
        c = self.config
        obs = (np.asarray(data["observations"], np.float32) - self.obs_mean) / self.obs_std
        nxt = (np.asarray(data["next_observations"], np.float32) - self.obs_mean) / self.obs_std
        act = self.squash_actions(np.asarray(data["actions"], np.float32))
        act = np.clip(act, -1.0 + c.action_clip_eps, 1.0 - c.action_clip_eps)
        u = np.arctanh(act.astype(np.float64)).astype(np.float32)
        # in float64 whatever type the scale has: a numpy float64 scale (fresh run) and the same value
        # read back from JSON as a Python float (resumed run) must give the same float32 rewards
        r = np.asarray(data["rewards"], np.float64).reshape(-1, 1) * float(c.reward_scale) + float(c.reward_bias)
        d = np.asarray(data["terminals"]).reshape(-1, 1).astype(np.float32)
        packed = np.concatenate([obs, act, u, r, nxt, d], axis=1).astype(np.float32)
        return torch.as_tensor(packed, device=self.device)

    def split(self, batch: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """A packed batch -> (obs, squashed action, atanh action, reward, next obs, terminal)."""
        o, a = self.obs_dim, self.act_dim
        return (batch[:, :o], batch[:, o : o + a], batch[:, o + a : o + 2 * a], batch[:, o + 2 * a],
                batch[:, o + 2 * a + 1 : 2 * o + 2 * a + 1], batch[:, -1])

    def squash_actions(self, actions: np.ndarray) -> np.ndarray:
        """Environment-scale actions (..., act) -> [-1, 1] (SB3's scale_action)."""
        return 2.0 * (actions - self.action_low) / (self.action_high - self.action_low) - 1.0

    def unsquash_actions(self, squashed: np.ndarray) -> np.ndarray:
        """[-1, 1] -> environment scale (SB3's unscale_action)."""
        return self.action_low + 0.5 * (squashed + 1.0) * (self.action_high - self.action_low)

    def normalized_obs(self, observations: np.ndarray) -> tuple[torch.Tensor, bool]:
        """(obs_dim,) or (B, obs_dim) env observations -> (normalized (B, obs_dim) tensor, single)."""
        obs = np.asarray(observations, np.float32)
        single = obs.ndim == 1
        if obs.ndim not in (1, 2) or obs.shape[-1] != self.obs_dim:  # ndim first: a scalar has no shape[-1]
            raise ValueError(
                f"{self.NAME}.predict: observation shape {obs.shape} does not match the policy's "
                f"(obs_dim={self.obs_dim},) or (n_envs, {self.obs_dim})"
            )
        if obs.size == 0:
            raise ValueError(f"{self.NAME}.predict: the observation batch is empty (shape {obs.shape})")
        if not np.isfinite(obs).all():
            raise ValueError(f"{self.NAME}.predict: observation holds NaN/inf values (float32)")
        x = torch.as_tensor(obs.reshape(-1, self.obs_dim), device=self.device)
        return (x - self._mean_t) / self._std_t, single

    def act(self, observations: np.ndarray, deterministic: bool = True) -> np.ndarray:
        raise NotImplementedError

    def predict(self, observation: np.ndarray, state: Any = None, episode_start: np.ndarray | None = None,
                deterministic: bool = True) -> tuple[np.ndarray, None]:
        """SB3's contract: (actions, state); single obs -> (act_dim,), batch -> (n_envs, act_dim)."""
        return self.act(observation, deterministic=deterministic), None

    # ---- state -------------------------------------------------------------------------------------
    def network_state(self) -> dict[str, Any]:
        """State dicts of ``NETWORKS`` and the optimizer(s); a subclass adds what else it has."""
        out = {name: getattr(self, name).state_dict() for name in self.NETWORKS}
        out["optimizer"] = self.optimizer.state_dict()
        return out

    def load_network_state(self, state: Mapping[str, Any]) -> None:
        for name in self.NETWORKS:
            getattr(self, name).load_state_dict(state[name])
        self.optimizer.load_state_dict(state["optimizer"])

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume or to act; tensors and primitives only (weights_only safe)."""
        return {
            "format": self.FORMAT, "config": self.config.to_json(), "obs_dim": self.obs_dim, "act_dim": self.act_dim,
            "step": self.step, "obs_mean": torch.as_tensor(self.obs_mean), "obs_std": torch.as_tensor(self.obs_std),
            "action_low": torch.as_tensor(self.action_low), "action_high": torch.as_tensor(self.action_high),
            **self.network_state(),
        }

    @classmethod
    def from_state_dict(cls, state: Mapping[str, Any], device: str | torch.device = "cpu"):
        check_format(state.get("format"), cls, "state")
        learner = cls(int(state["obs_dim"]), int(state["act_dim"]), cls.CONFIG.from_json(state["config"]),
                      obs_mean=state["obs_mean"].numpy(), obs_std=state["obs_std"].numpy(),
                      action_low=state["action_low"].numpy(), action_high=state["action_high"].numpy(), device=device)
        learner.load_network_state(state)
        learner.step = int(state["step"])
        return learner

    def save(self, path: str | os.PathLike, extra: Mapping[str, Any] | None = None) -> Path:
        """Atomic weights-only checkpoint (torch.save of tensors and primitives)."""
        state = self.state_dict()
        if extra:
            state["extra"] = dict(extra)
        return Path(atomic_write(path, lambda tmp: torch.save(state, tmp)))

    @classmethod
    def load(cls, path: str | os.PathLike, device: str | torch.device = "cpu"):
        """Load a checkpoint written by `save` (never unpickles code: weights_only=True)."""
        return cls.from_state_dict(load_checkpoint(path, cls), device=device)


def check_format(fmt: Any, cls: type, where: str) -> None:
    """Refuse anything but this version's checkpoint format of ``cls``, saying which case it is."""
    family = cls.FORMAT.rsplit("-", 1)[0] + "-"
    if isinstance(fmt, str) and fmt.startswith(family) and fmt != cls.FORMAT:
        raise ValueError(f"{where}: {cls.NAME} checkpoint of format {fmt!r}, written by another version of cedge_agent "
                         f"(this one reads {cls.FORMAT!r}); retrain, or load it with the version that wrote it")
    if fmt != cls.FORMAT:
        raise ValueError(f"{where}: not an {cls.NAME} checkpoint (format {fmt!r}, expected {cls.FORMAT!r})")


def load_checkpoint(path: str | os.PathLike, cls: type) -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{cls.NAME} checkpoint {str(path)!r} does not exist")
    state = torch.load(path, map_location="cpu", weights_only=True)
    check_format(state.get("format") if isinstance(state, dict) else None, cls, repr(str(path)))
    for group in cls.NETWORKS:
        for name, t in state[group].items():
            if not torch.isfinite(t).all():
                raise ValueError(f"{str(path)!r}: tensor {group}.{name} holds non-finite values")
    return state


def compiled(fn: Callable, owner: Any, what: str) -> Callable:
    """``torch.compile(fn)`` that falls back to ``fn`` (with one warning) when compilation fails:
    inductor needs a C++ compiler, and a run must never be lost over it."""
    compiled_fn = torch.compile(fn, dynamic=False)

    def call(*args):
        nonlocal compiled_fn
        try:
            return compiled_fn(*args)
        except Exception as exc:
            if compiled_fn is fn:
                raise
            warnings.warn(f"{what}: torch.compile failed ({type(exc).__name__}: {exc}); continuing in eager mode",
                          RuntimeWarning, stacklevel=3)
            compiled_fn = fn
            owner.compile_failed = True
            return fn(*args)
    return call


# --------------------------------------------------------------------------------------------------
# Networks
# --------------------------------------------------------------------------------------------------
def mlp(in_dim: int, hidden: int, out_dim: int | None) -> nn.Sequential:
    """Linear-ReLU-Linear-ReLU[-Linear]: the two-hidden-layer MLP of every offline learner here."""
    layers: list[nn.Module] = [nn.Linear(in_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU()]
    if out_dim is not None:
        layers.append(nn.Linear(hidden, out_dim))
    return nn.Sequential(*layers)


class TwinQ(nn.Module):
    """Two Q networks Q_i(s, a), each a two-layer MLP; input (B, obs+act), output (2, B).

    Both members are computed together with batched matmuls (one call per layer instead of two);
    ``weights[l]`` is (2, out, in) and ``biases[l]`` (2, 1, out), member i being the nn.Linear
    layer with weight ``weights[l][i]`` and bias ``biases[l][i, 0]`` (see :meth:`member_state`).
    """

    def __init__(self, in_dim: int, hidden: int, members: int = 2) -> None:
        super().__init__()
        dims = [(hidden, in_dim), (hidden, hidden), (1, hidden)]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for out_d, in_d in dims:
            bound = 1.0 / math.sqrt(in_d)  # nn.Linear's default init, per member
            self.weights.append(nn.Parameter(torch.empty(members, out_d, in_d).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(torch.empty(members, 1, out_d).uniform_(-bound, bound)))

    def forward(self, sa: torch.Tensor) -> torch.Tensor:
        h = sa.unsqueeze(0).expand(self.weights[0].shape[0], -1, -1)
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            h = torch.baddbmm(b, h, w.transpose(1, 2))
            if i < last:
                h = torch.relu(h)
        return h.squeeze(-1)

    def member_state(self, i: int) -> dict[str, torch.Tensor]:
        """Member i as the state dict of Linear-ReLU-Linear-ReLU-Linear (keys 0, 2, 4)."""
        out: dict[str, torch.Tensor] = {}
        for layer, (w, b) in enumerate(zip(self.weights, self.biases)):
            out[f"{2 * layer}.weight"] = w[i].detach().clone()
            out[f"{2 * layer}.bias"] = b[i, 0].detach().clone()
        return out


# --------------------------------------------------------------------------------------------------
# Evaluation
# --------------------------------------------------------------------------------------------------
def evaluate_policy_in_env(
    policy: Any, env: str | Callable[[], Any], n_episodes: int = 10, seed: int = 0, task: str | None = None
) -> dict[str, float]:
    """Deterministic returns of `policy.predict` in a gymnasium env (id or factory).

    Returns mean/std return and, when the task has a reference score, the normalized score.
    Episodes are seeded seed, seed+1, ...
    """

    returns = rollout_returns(policy, env, n_episodes, seed)
    out = {"eval_return_mean": float(np.mean(returns)), "eval_return_std": float(np.std(returns))}
    task = task or (env if isinstance(env, str) else None)
    if task is not None:
        try:
            out["eval_normalized_score"] = float(normalized_score(task, out["eval_return_mean"]))
        except KeyError:
            pass
    return out


# --------------------------------------------------------------------------------------------------
# The run loop
# --------------------------------------------------------------------------------------------------
def train_offline(
    algo: type,
    datasets: Sequence[Mapping[str, np.ndarray]],
    run_dir: str | os.PathLike,
    config: Any,
    *,
    loss_names: Sequence[str],
    export_fn: Callable[[Any, Path, str | None], Any] | None = None,
    batch_sizes: Sequence[int] | None = None,
    action_low: np.ndarray | float = -1.0,
    action_high: np.ndarray | float = 1.0,
    eval_env: str | Callable[[], Any] | None = None,
    eval_fn: Callable[[Any], Mapping[str, float]] | None = None,
    task: str | None = None,
    device: str = "cpu",
    resume: bool = True,
    export: bool = True,
    progress: bool = True,
    dataset_names: Sequence[str] | None = None,
    stop_at_step: int | None = None,
):
    """Train ``algo`` (an OfflineLearner subclass) on the union of ``datasets``, each contributing
    its own batch per step. The config needs batch_size, max_steps, log_every, checkpoint_every,
    eval_every, eval_episodes, seed and obs_std_min.

    datasets: D4RL-layout dicts (observations (N, obs) ... terminals (N,)); timeouts are not
        dones. batch_sizes: one per dataset (default config.batch_size each).
    loss_names: the keys of ``update``'s result, logged in that order; export_fn(learner, path,
        task) writes the final policy (e.g. an SB3 zip).
    action_low/high: the env's action bounds (dataset actions are in that scale).
    eval_env: env id or factory for periodic deterministic evaluation (every config.eval_every
        steps and at the end); eval_fn: alternatively any callable learner -> metrics dict.
    run_dir receives config.json, log.csv, checkpoint.pt (resumable, every checkpoint_every
        steps), and at the end {name}_final.pt (native weights) and, if export, policy.zip.
    resume: continue from run_dir/checkpoint.pt if present (refused if config or data differ).
    stop_at_step: end this call early at that step with a checkpoint (a time-sliced run; a later
        call resumes); the final weights and the export are written only at config.max_steps.
    """
    torch.set_flush_denormal(True)  # weight decay leaves many weights denormal; on CPU they cost ~10x per matmul
    from tqdm.auto import tqdm

    name = algo.NAME
    if len(datasets) == 0:
        raise ValueError(f"train_{name.lower()}: `datasets` is empty; pass at least one D4RL-layout dataset")
    names = list(dataset_names or [f"dataset[{i}]" for i in range(len(datasets))])
    dims = [validate_dataset(d, n) for d, n in zip(datasets, names)]
    if len({(o, a) for _, o, a in dims}) != 1:
        raise ValueError(f"train_{name.lower()}: datasets disagree on (obs_dim, act_dim): {[(o, a) for _, o, a in dims]}")
    _, obs_dim, act_dim = dims[0]
    batch_sizes = list(batch_sizes or [config.batch_size] * len(datasets))
    if len(batch_sizes) != len(datasets) or any(int(b) <= 0 for b in batch_sizes):
        raise ValueError(
            f"train_{name.lower()}: batch_sizes must hold one positive int per dataset ({len(datasets)}); got {batch_sizes}"
        )
    fields = ("step", "time_s", "updates_per_s", *loss_names, *EVAL_FIELDS)

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    ckpt_path, log_path = run_dir / "checkpoint.pt", run_dir / "log.csv"
    fingerprint = dataset_fingerprint(datasets)
    meta = {
        "algorithm": name, "config": dataclasses.asdict(config), "batch_sizes": batch_sizes, "dataset_names": names,
        "dataset_sizes": [n for n, _, _ in dims], "data_sha256": fingerprint, "task": task,
        "eval_env": eval_env if isinstance(eval_env, str) else None,
    }
    torch.manual_seed(config.seed)
    np.random.seed(config.seed)

    learner = None
    sampler_state = None
    if resume and ckpt_path.exists():
        state = load_checkpoint(ckpt_path, algo)
        extra = state.get("extra", {})
        if extra.get("data_sha256") != fingerprint or state["config"] != config.to_json() or extra.get("batch_sizes") != batch_sizes:
            raise ValueError(
                f"train_{name.lower()}: {ckpt_path} was written for other data, config or batch sizes; "
                "use a fresh run_dir or pass resume=False"
            )
        learner = algo.from_state_dict(state, device=device)
        sampler_state = extra["sampler_rng"]
    if learner is None:
        mean, std = fit_normalizer(datasets, batch_sizes, config.obs_std_min)
        learner = algo(obs_dim, act_dim, config, mean, std, action_low, action_high, device)
        atomic_write_json(run_dir / "config.json", meta, indent=2, sort_keys=True, default=str)
    # a fresh log, or on resume only the rows the checkpoint covers
    log = CsvLog(str(log_path), list(fields), resume_step=learner.step, tag=name.lower())

    sampler = MixedSampler([learner.pack_transitions(d) for d in datasets], batch_sizes, config.seed)
    if sampler_state is not None:
        restore_generator(sampler.generator, sampler_state, config.seed + learner.step, str(ckpt_path))

    def checkpoint() -> None:
        learner.save(ckpt_path, extra={"data_sha256": fingerprint, "batch_sizes": batch_sizes,
                                       "sampler_rng": sampler.generator.get_state()})

    def evaluate() -> dict[str, float]:
        if eval_fn is not None:
            return dict(eval_fn(learner))
        if eval_env is not None:
            return evaluate_policy_in_env(learner, eval_env, config.eval_episodes, seed=config.seed + 10_000, task=task)
        return {}

    t0, window_t, window_step = time.perf_counter(), time.perf_counter(), learner.step
    bar = tqdm(total=config.max_steps, initial=learner.step, desc=name, disable=not progress, dynamic_ncols=True)
    end = config.max_steps if stop_at_step is None else min(int(stop_at_step), config.max_steps)
    while learner.step < end:
        learner.prepare(sampler)
        losses = learner.update(sampler.sample())
        step = learner.step
        bar.update(1)
        is_eval = config.eval_every > 0 and step % config.eval_every == 0 or step == config.max_steps
        if step % config.log_every == 0 or is_eval:
            now = time.perf_counter()
            row: dict[str, Any] = {"step": step, "time_s": round(now - t0, 3),
                                   "updates_per_s": round((step - window_step) / max(now - window_t, 1e-9), 2)}
            row.update({k: float(v) for k, v in losses.items()})
            bad = [k for k in loss_names if k in row and not math.isfinite(row[k])]
            if bad:  # stop before NaN weights reach a checkpoint or an exported policy
                raise FloatingPointError(f"{name} training: {', '.join(bad)} non-finite at step {step}; "
                                         "lower the learning rate or check the data's rewards")
            if is_eval and (eval_fn is not None or eval_env is not None):
                row.update(evaluate())
            log.write(**row)
            bar.set_postfix({k: f"{row[k]:.3g}" for k in (*loss_names[:2], "eval_return_mean") if k in row})
            window_t, window_step = time.perf_counter(), step
        if step % config.checkpoint_every == 0 or step == end:
            checkpoint()
    bar.close()
    log.close()
    if learner.step < config.max_steps:
        return learner

    learner.save(run_dir / f"{name.lower()}_final.pt", extra={"data_sha256": fingerprint, "task": task or ""})
    if export and export_fn is not None:
        export_fn(learner, run_dir / "policy.zip", task)
    return learner


def fold_normalizer(state: Mapping[str, torch.Tensor], mean: np.ndarray, std: np.ndarray,
                    n_obs_cols: int) -> dict[str, torch.Tensor]:
    """An MLP state dict on normalized observations -> the same MLP on raw observations: the first
    layer becomes W' = W / std (per input column), b' = b - W' @ mean (in float64). Exported
    policies then need no normalizer."""
    mean_t, std_t = torch.as_tensor(mean, dtype=torch.float64), torch.as_tensor(std, dtype=torch.float64)
    state = {k: v.detach().cpu().clone() for k, v in state.items()}
    w = state["0.weight"].double()
    w[:, :n_obs_cols] = w[:, :n_obs_cols] / std_t
    state["0.bias"] = (state["0.bias"].double() - w[:, :n_obs_cols] @ mean_t).float()
    state["0.weight"] = w.float()
    return state


def spaces_only_env(observation_space: Any, action_space: Any) -> Any:
    """A gymnasium env that only has spaces: enough for SB3 to build a model to export into."""
    import gymnasium

    class _SpacesOnly(gymnasium.Env):
        def __init__(self) -> None:
            self.observation_space, self.action_space = observation_space, action_space

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            return np.zeros(self.observation_space.shape, self.observation_space.dtype), {}

        def step(self, action):
            return np.zeros(self.observation_space.shape, self.observation_space.dtype), 0.0, True, False, {}

    return _SpacesOnly()


def save_sb3_atomic(model: Any, path: str | os.PathLike) -> Path:
    """``model.save`` under a temporary name, then renamed: a crash never leaves half a zip."""
    import io

    path = Path(path)
    final = path if path.suffix == ".zip" else path.with_name(path.name + ".zip")
    buffer = io.BytesIO()
    model.save(buffer)  # SB3 writes a zip into any file object
    return Path(atomic_write_bytes(final, buffer.getvalue()))
