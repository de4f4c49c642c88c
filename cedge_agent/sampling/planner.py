"""CEDGEPlanner: receding-horizon planning with the guided sampler, behind SB3's predict().

For each observation, ``n_candidates`` segments are sampled from the current (inpainted) state,
all environments and candidates in ONE batched sampler call; the candidate with the lowest return
energy E2(tau_0, 0) is chosen (without energies: one candidate is drawn, a plain prior sample),
and its first action, clipped to the action space, is executed. With a ``critic`` (an IQL learner,
e.g. trained on the target data) the candidate with the highest min(Q1, Q2)(s, a_0) is chosen
instead: a learned value of the action the planner executes, where E2 rates the planned segment.

Randomness: the planner owns a torch.Generator seeded with ``seed``; the same seed and the same
sequence of calls give the same actions. ``deterministic=True`` re-seeds from (seed, observation
bytes) on every call, so identical observations give identical actions.
"""

from __future__ import annotations

import dataclasses
import os
import zlib
from typing import Any

import numpy as np
import torch
from gymnasium import spaces

from cedge_agent.checkpoints import config_from_dict, load_json, meta_int, save_json
from cedge_agent.config import GuidanceConfig
from cedge_agent.learners.iql import IQL
from cedge_agent.models.diffusion import TrajectoryPrior
from cedge_agent.models.energies import EnergySet
from cedge_agent.runtime.threads import LoadAwareThreads
from cedge_agent.sampling.sampler import GuidedSampler
from cedge_agent.sampling.shards import ShardedSampling
from odrl_envs.datasets.shipped import file_sha256

OBS_Z_CLIP = 1e3  # normalized observations are clipped to this many data standard deviations
PLANNER_JSON = "planner.json"
CRITIC_FILE = "critic.pt"  # an IQL checkpoint (weights only) when the planner ranks by a critic


def graph_batch(b: int, graph_sizes: set[int]) -> int:
    """The batch size a compiled sampler runs ``b`` envs at; adds it to ``graph_sizes`` when new.

    A compiled step is one graph per batch size (two: guided and unguided steps), compiled on first
    use (tens of seconds); a process holds up to ``sampler.RECOMPILE_LIMIT`` of them. When envs leave an evaluation one
    by one, ``b`` envs run on the smallest existing graph of at most 2b rows (the spare rows are
    padding), else a graph of b rows is compiled: sizes n, then about n/2, n/4, ..., so at most
    log2(n) + 2 graphs and never more than twice the work of the live envs. One env always gets
    its own graph: the last episode of an evaluation and a single-env planner run longest.
    """
    fits = [s for s in graph_sizes if b <= s <= 2 * b] if b > 1 else []
    if fits:
        return min(fits)
    graph_sizes.add(b)
    return b


class CEDGEPlanner:
    """SB3-style agent: ``predict(obs) -> (action, state)``.

    Args:
        prior: the trained trajectory prior (defines obs/act sizes and device).
        energies: the target's EnergySet (trained against ``prior``) or None (Diffuser-style, unguided).
        guidance: GuidanceConfig (terms, lambdas, rho, temperature, candidates, dtype).
        action_space: Box the first action is clipped to; default [-1, 1]^act_dim.
        seed: seed of the planner's generator.
        replan_every: actions executed from each plan before the next one (1: replan every step).
        processes: P > 1 splits each decision's rows over P single-thread processes on CPU (this
            one and P - 1 workers it starts; cedge_agent.sampling.shards). No faster than P threads
            on small machines (docs/performance.md). Actions match P = 1's to rounding.
        critic: an IQL learner (cedge_agent.learners.iql.IQL) whose critic ranks the candidates by Q(s, a_0)
            instead of the return energy; None: the paper's ranking.
    """

    def __init__(self, prior: TrajectoryPrior, energies: EnergySet | None = None,
                 guidance: GuidanceConfig | None = None, action_space: spaces.Box | None = None,
                 seed: int = 0, replan_every: int = 1, processes: int = 1, critic: Any = None) -> None:
        if not 1 <= int(replan_every) <= prior.horizon:
            raise ValueError(f"replan_every must be in [1, horizon={prior.horizon}], got {replan_every}")
        if int(processes) < 1:
            raise ValueError(f"processes must be >= 1, got {processes}")
        # Receding horizon: plan, execute the first `replan_every` actions of the chosen segment,
        # plan again (1 = replan at every step, as in the paper). Any episode start replans.
        self.replan_every = int(replan_every)
        self._plan_actions: torch.Tensor | None = None
        self._plan_age = 0
        self.prior = prior.eval()
        self.energies = energies.eval() if energies is not None else None
        self.guidance = guidance or GuidanceConfig()
        if self.guidance.n_candidates < 1:
            raise ValueError(f"guidance.n_candidates must be >= 1, got {self.guidance.n_candidates}")
        od, ad = prior.obs_dim, prior.act_dim
        if action_space is None:
            action_space = spaces.Box(-1.0, 1.0, (ad,), np.float32)
        if not isinstance(action_space, spaces.Box) or action_space.shape != (ad,):
            raise ValueError(f"action_space must be a Box of shape ({ad},), got {action_space}")
        self.action_space = action_space
        self.observation_space = spaces.Box(-np.inf, np.inf, (od,), np.float64)
        if critic is not None and (critic.obs_dim, critic.act_dim) != (od, ad):
            raise ValueError(f"critic: an IQL learner for obs {critic.obs_dim} / act {critic.act_dim}, the prior's are "
                             f"obs {od} / act {ad}; train the critic on this task's data")
        self.critic = critic
        for p in self.prior.parameters():
            p.requires_grad_(False)
        if self.energies is not None:
            for p in self.energies.parameters():
                p.requires_grad_(False)
        self.sampler = GuidedSampler.from_models(self.prior, self.energies, self.guidance)
        self.threads = LoadAwareThreads()
        # processes > 1: each decision's rows are split over that many 1-thread processes
        # (cedge_agent.sampling.shards), started at the first decision
        self.processes = int(processes) if prior.device.type == "cpu" else 1
        self._shards = None
        self._graph_sizes: set[int] = set()  # env batch sizes the compiled sampler has graphs for
        self.seed = int(seed)
        self.device = prior.device
        self._low = torch.as_tensor(action_space.low, dtype=torch.float32, device=self.device)
        self._high = torch.as_tensor(action_space.high, dtype=torch.float32, device=self.device)
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(self.seed)

    def set_seed(self, seed: int) -> None:
        self.seed = int(seed)
        self.generator.manual_seed(self.seed)
        self._plan_actions = None

    def close(self) -> None:
        """Stop the process shards, if any (they also stop with this planner or its process)."""
        if self._shards is not None:
            self._shards.close()
            self._shards = None

    def set_random_seed(self, seed: int) -> None:
        """SB3's name for :meth:`set_seed` (``odrl_envs.evaluation.evaluate`` seeds agents through it)."""
        self.set_seed(seed)

    @torch.no_grad()
    def plan(self, obs: torch.Tensor, generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Env-scale observations (B, obs_dim) -> (first actions (B, act_dim) clipped, best normalized
        segments (B, H, obs+act))."""
        # without a return energy or a critic to rank by, one candidate is all the planner can use
        ranked = self.energies is not None or self.critic is not None
        b, c = obs.shape[0], self.guidance.n_candidates if ranked else 1
        # |z| <= OBS_Z_CLIP: an observation far outside the data still plans to finite actions
        first = self.prior.normalizer.normalize(obs.to(self.device, torch.float32)).clamp(-OBS_Z_CLIP, OBS_Z_CLIP)
        graphs = len(self._graph_sizes)
        rows = graph_batch(b, self._graph_sizes) if self.sampler.compiled else b
        new_graph = len(self._graph_sizes) > graphs  # this decision compiles its graph
        if rows > b:  # padding rows (copies of the first env) fill an existing compiled graph
            first = torch.cat([first, first[:1].expand(rows - b, -1)])
        first = first.repeat_interleave(c, dim=0)
        gen = generator or self.generator
        if self.processes > 1:
            # process shards synchronise once per decision, not at every kernel as threads do, so
            # beside a busy process they slow down by its share of the cores and need no thread choice
            if self._shards is None:
                self._shards = ShardedSampling(self, self.processes)
            before = torch.get_num_threads()
            torch.set_num_threads(1)
            try:
                out = self._shards.sample(first, gen)
            finally:
                torch.set_num_threads(before)
        else:
            # fewer threads while other processes hold cores (cedge_agent.runtime.threads); a decision that
            # compiles a graph is not measured: inductor's compile workers are this run's own load
            with self.threads.burst(measure=not new_graph):
                out = self.sampler.sample(first_obs=first, generator=gen)
        traj = out.trajectories[: b * c].view(b, c, self.prior.horizon, -1)  # env-major rows: the padding comes last
        if ranked:
            best = self.candidate_scores(obs, traj).argmin(dim=1)
        else:
            best = torch.zeros(b, dtype=torch.long, device=self.device)
        chosen = traj[torch.arange(b, device=self.device), best]
        act = chosen[:, 0, self.prior.obs_dim :]
        return torch.maximum(torch.minimum(act, self._high), self._low), chosen

    def candidate_scores(self, obs: torch.Tensor, traj: torch.Tensor) -> torch.Tensor:
        """Env-scale observations (B, obs_dim) and their normalized candidates (B, C, H, obs+act) ->
        (B, C) scores; each env executes its lowest. The paper's rule: the return energy E2; with a
        critic, -min(Q1, Q2)(s, a_0)."""
        if self.critic is not None:
            return -self.critic_values(obs, traj[:, :, 0, self.prior.obs_dim :])
        return self.return_energies(traj)

    def return_energies(self, traj: torch.Tensor) -> torch.Tensor:
        """(B, C, H, obs+act) normalized candidates -> (B, C) return energy E2 at k = 0."""
        b, c = traj.shape[:2]
        # the return energy alone: the others run over every transition of every candidate
        # (the domain classifiers, the policy, a dynamics model's 512-wide MLP) for nothing
        return self.sampler.evaluate_energies(traj.reshape(b * c, *traj.shape[2:]), 0, names=("return",))["return"].view(b, c)

    def critic_values(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """min(Q1, Q2)(s, a) of the critic for env-scale observations (B, obs_dim) and env-scale
        candidate actions (B, C, act_dim) -> (B, C), in the critic's own scales."""
        q = self.critic
        b, c = actions.shape[:2]
        s = (obs.float().cpu() - torch.as_tensor(q.obs_mean)) / torch.as_tensor(q.obs_std)
        low, high = (torch.as_tensor(v, dtype=torch.float32) for v in (q.action_low, q.action_high))
        # SB3's scale: the critic trained on data actions squashed to [-1, 1] and clipped off the bounds
        a = (2.0 * (actions.float().cpu() - low) / (high - low) - 1.0).clamp(-1.0 + q.config.action_clip_eps,
                                                                           1.0 - q.config.action_clip_eps)
        sa = torch.cat([s[:, None].expand(b, c, -1), a], dim=-1).reshape(b * c, -1).to(q.device)
        return q.q(sa).min(0).values.float().view(b, c).to(actions.device)

    def predict(self, observation: np.ndarray | dict, state: Any = None, episode_start: np.ndarray | None = None,
                deterministic: bool = False) -> tuple[np.ndarray, Any]:
        """SB3 contract: (obs_dim,) -> (act_dim,), (n_envs, obs_dim) -> (n_envs, act_dim); state is passed through."""
        if isinstance(observation, dict):
            raise ValueError("CEDGEPlanner takes Box observations (arrays), not dict observations")
        obs = np.asarray(observation, dtype=np.float32)
        od = self.prior.obs_dim
        single = obs.ndim == 1
        if single:
            obs = obs[None]
        if obs.ndim != 2 or obs.shape[1] != od:
            raise ValueError(f"observation must have shape ({od},) or (n_envs, {od}), got {np.asarray(observation).shape}; "
                             "is this planner for another robot/task?")
        if obs.shape[0] == 0:
            raise ValueError(f"observation batch is empty (shape {obs.shape}); pass at least one observation")
        if not np.isfinite(obs).all():
            raise ValueError("observation holds NaN/inf values (float32); the env or its wrapper produced them")
        gen = None
        if deterministic:
            gen = torch.Generator(device=self.device)
            gen.manual_seed((self.seed * 1_000_003 + zlib.crc32(obs.tobytes())) % (2**63))
        if self.replan_every == 1:
            act, _ = self.plan(torch.from_numpy(obs), gen)
        else:
            act = self._next_planned_action(obs, episode_start, gen)
        act = act.cpu().numpy().astype(self.action_space.dtype, copy=False)
        if not np.isfinite(act).all():  # never hand an env a NaN action
            raise FloatingPointError("the planner produced non-finite actions; its prior or energies hold "
                                     "non-finite weights (retrain them) or sampling overflowed in bfloat16")
        return (act[0] if single else act), state

    def _next_planned_action(self, obs: np.ndarray, episode_start: np.ndarray | None,
                             gen: torch.Generator | None) -> torch.Tensor:
        """The next action of the current plan of every env; all envs replan together when the plan
        is used up, the batch size changes or any env starts a new episode."""
        stale = (self._plan_actions is None or self._plan_actions.shape[0] != obs.shape[0]
                 or self._plan_age >= self.replan_every
                 or (episode_start is not None and bool(np.any(episode_start))))
        if stale:
            _, chosen = self.plan(torch.from_numpy(obs), gen)
            acts = chosen[:, : self.replan_every, self.prior.obs_dim :]
            self._plan_actions = torch.maximum(torch.minimum(acts, self._high), self._low)
            self._plan_age = 0
        act = self._plan_actions[:, self._plan_age]
        self._plan_age += 1
        return act

    # ------------------------------------------------------------------ persistence
    def save(self, path: str) -> None:
        """Directory: planner.json (guidance, action space, seed, hashes), prior/ and energies/ artifacts."""
        os.makedirs(path, exist_ok=True)
        prior_hash = self.prior.save(os.path.join(path, "prior"))
        e_hash = self.energies.save(os.path.join(path, "energies")) if self.energies is not None else None
        critic_sha = None
        if self.critic is not None:
            self.critic.save(os.path.join(path, CRITIC_FILE))
            critic_sha = file_sha256(os.path.join(path, CRITIC_FILE))
        save_json(os.path.join(path, PLANNER_JSON), {
            "kind": "cedge-planner", "guidance": dataclasses.asdict(self.guidance), "seed": self.seed,
            "replan_every": self.replan_every,
            "prior_hash": prior_hash, "energies_hash": e_hash, "obs_dim": self.prior.obs_dim,
            "act_dim": self.prior.act_dim,
            "action_low": self.action_space.low.tolist(), "action_high": self.action_space.high.tolist(),
            "task": self.energies.task if self.energies is not None else "",
            **({"critic_sha256": critic_sha} if critic_sha else {}),  # absent: the paper's ranking (files stay as before)
        })

    @classmethod
    def load(cls, path: str, device: str | torch.device = "cpu", prior: TrajectoryPrior | str | None = None,
             observation_space: spaces.Space | None = None, guidance: GuidanceConfig | None = None,
             processes: int = 1) -> CEDGEPlanner:
        """Load a saved planner. ``prior`` (object or directory) replaces the stored prior: the energies
        must have been trained against it. ``observation_space`` (e.g. ``env.observation_space``) is
        checked against the planner's observation size. ``guidance`` overrides the stored one.
        ``processes``: split each decision over that many 1-thread processes (a run-time choice,
        not stored)."""
        meta = load_json(os.path.join(path, PLANNER_JSON))
        if meta.get("kind") != "cedge-planner":
            raise ValueError(f"{path}: not a CEDGE planner directory (kind={meta.get('kind')!r})")
        where = os.path.join(path, PLANNER_JSON)
        # every size read from the file is checked before the prior or any batch is allocated
        g = guidance or config_from_dict(GuidanceConfig, meta.get("guidance"), where)
        obs_dim, act_dim = meta_int(meta, "obs_dim", where), meta_int(meta, "act_dim", where)
        seed = meta_int(meta, "seed", where, lo=0, hi=2**63 - 1)
        replan = meta_int({"replan_every": meta.get("replan_every", 1)}, "replan_every", where, hi=1024)
        low, high = (np.asarray(meta.get(k), dtype=np.float64) for k in ("action_low", "action_high"))
        if low.shape != (act_dim,) or high.shape != (act_dim,) or not (np.isfinite(low).all() and np.isfinite(high).all()
                                                                         and (low < high).all()):
            raise ValueError(f"{where}: action bounds must be {act_dim} finite numbers each, low < high; the file is damaged")
        if observation_space is not None and tuple(observation_space.shape) != (obs_dim,):
            raise ValueError(f"{path}: planner is for observations of size {obs_dim}, the task's observation "
                             f"space has shape {tuple(observation_space.shape)}; load a planner trained for this task")
        if prior is None:
            prior = TrajectoryPrior.load(os.path.join(path, "prior"), device)
            if prior.content_hash() != meta.get("prior_hash"):
                raise ValueError(f"{path}: stored prior hash differs from planner.json; the directory was modified")
        elif isinstance(prior, str):
            prior = TrajectoryPrior.load(prior, device)
        prior = prior.to(device)
        energies = None
        if meta.get("energies_hash") is not None:
            energies = EnergySet.load(os.path.join(path, "energies"), prior, device)
        if (prior.obs_dim, prior.act_dim) != (obs_dim, act_dim) or replan > prior.horizon:
            raise ValueError(f"{where}: sizes (obs {obs_dim}, act {act_dim}, replan_every {replan}) do not fit its prior "
                             f"(obs {prior.obs_dim}, act {prior.act_dim}, horizon {prior.horizon})")
        critic = None
        if meta.get("critic_sha256") is not None:
            critic_path = os.path.join(path, CRITIC_FILE)
            if not os.path.isfile(critic_path) or file_sha256(critic_path) != meta["critic_sha256"]:
                raise ValueError(f"{path}: {CRITIC_FILE} is missing or differs from the hash in planner.json; "
                                 f"the directory was modified (retrain the planner)")
            critic = IQL.load(critic_path, device)
        space = spaces.Box(low.astype(np.float32), high.astype(np.float32))
        return cls(prior, energies, g, space, seed, replan_every=replan, processes=processes, critic=critic)

