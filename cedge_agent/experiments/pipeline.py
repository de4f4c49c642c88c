"""The whole pipeline of one run: datasets -> prior -> energies -> planner, or synthetic data -> IQL.

Methods and the stages they run, in order:

    cedge-planner  data, prior (source), energies, planner, evaluate
    cedge-policy   data, prior (source), energies, reward, synthetic, iql, evaluate
    diffuser       data, prior (source + target), energies, planner (return-to-go value guidance), evaluate
    iql            data, iql (on --data: source, target or source+target), evaluate
    td3bc          data, td3bc (on --data), evaluate
    bosa           data, bosa (VAE supports pre-trained, then supported TD3 on source + target), evaluate
    mobody         data, dara (domain classifiers), mobody (target model, rollouts, TD3 + Q-weighted BC), evaluate
    dara           data, dara (domain classifiers), iql (reward-augmented source + target), evaluate

The prior is the expensive part and depends only on the robot, its training data and its config,
so it lives in a shared cache (`runs/priors/` by default) under a key made of those, and every
target of the same robot reuses it: the run record says `"reused": true` for that stage.
Each stage is recorded in the run directory's `run.json` when complete and skipped on rerun; an
interrupted stage resumes from its own checkpoints.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
from typing import Any

import numpy as np
import torch

from cedge_agent.checkpoints import load_training_state
from cedge_agent.config import ENERGY_LATER_DEFAULTS, GuidanceConfig, prior_dict
from cedge_agent.experiments.configs import PipelineConfig
from cedge_agent.experiments.presets import RunSpec, check_task_config, prior_trains_on_target, run_label
from cedge_agent.experiments.runs import Run, exclusive_run, sha256_json
from cedge_agent.learners.bosa import train_bosa
from cedge_agent.learners.dara import augment_rewards, load_classifiers, penalty_summary, train_classifiers
from cedge_agent.learners.iql import IQL, train_iql
from cedge_agent.learners.mobody import train_mobody
from cedge_agent.learners.offline_rl import episode_return_scale
from cedge_agent.learners.sb3_zip import load_sb3_zip
from cedge_agent.learners.td3bc import train_td3bc
from cedge_agent.models.diffusion import TrajectoryPrior
from cedge_agent.models.energies import ENERGY_JSON, EnergySet, train_energies
from cedge_agent.models.rewards import RewardModel, train_reward_model
from cedge_agent.runtime.devices import canonical_device
from cedge_agent.sampling.planner import PLANNER_JSON, CEDGEPlanner
from cedge_agent.sampling.synthetic import generate_synthetic, sampler_fns
from cedge_agent.training.prior import train_prior
from odrl_envs import datasets, make
from odrl_envs.atomic import check_writable_dir, open_lock_file
from odrl_envs.datasets.hdf5io import content_sha256
from odrl_envs.evaluation import check_replaces_only_a_rerun, evaluate, evaluation_identity
from odrl_envs.tasks import resolve_task_id, robot_of


def check_device(device: str) -> str:
    """`cpu`, `cuda` or `cuda:N`, checked against what this machine has; returned canonical
    (`cuda` -> `cuda:0`), the one form every later device comparison sees."""
    if device == "cpu":
        return device
    if device.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ValueError(f"--device {device}: CUDA is not available on this machine (torch {torch.__version__}); use --device cpu")
        try:
            dev = canonical_device(device)
        except RuntimeError:
            raise ValueError(f"--device {device!r} is not a device name; use cuda or cuda:N") from None
        if dev.index >= torch.cuda.device_count():
            raise ValueError(f"--device {device}: only {torch.cuda.device_count()} CUDA device(s) here")
        return str(dev)
    raise ValueError(f"--device {device!r} unknown; use cpu or cuda[:N]")


def seed_everything(seed: int) -> None:
    np.random.seed(seed)
    torch.manual_seed(seed)


def _load_datasets(spec: RunSpec, config: PipelineConfig) -> tuple[Any, Any]:
    dc = config.data
    source = datasets.load(spec.task, kind="source", n_transitions=dc.source_transitions, seed=dc.seed,
                           path=dc.source_path)
    target = datasets.load(spec.task, kind="target", n_transitions=dc.target_transitions, seed=dc.seed,
                           finetune_steps=dc.target_finetune_steps, path=dc.target_path, quality=dc.target_quality)
    for ds, path in ((source, dc.source_path), (target, dc.target_path)):
        if not ds.metadata.get("content_sha256"):  # a D4RL/ODRL file: hash its arrays as read
            ds.metadata["content_sha256"] = content_sha256(dict(ds))
        if path is not None:
            ds.metadata["path"] = path
    return source, target


def _merge(a, b) -> dict[str, np.ndarray]:
    return {k: np.concatenate([np.asarray(a[k]), np.asarray(b[k])]) for k in ("observations", "actions", "rewards",
                                                                           "next_observations", "terminals", "timeouts")}


def prior_key(config: PipelineConfig, robot: str, data_hashes: list[str]) -> str:
    """What a prior is a function of: its config, the robot, the content of its training data, the seed."""
    return sha256_json(
        {"prior": prior_dict(config.cedge.prior), "robot": robot, "data": data_hashes, "seed": config.cedge.seed}
    )[:16]


class Pipeline:
    """Runs the stages of one method on one task into one run directory."""

    def __init__(self, spec: RunSpec, config: PipelineConfig, run_dir: str, prior_cache: str, device: str = "cpu",
                 progress: bool = True):
        self.spec = dataclasses.replace(spec, task=resolve_task_id(spec.task))
        if self.spec.task.endswith("-source"):
            raise ValueError(f"--task {spec.task}: a run needs a target world (e.g. HalfCheetah-gravity-0.5), not a source world")
        check_task_config(config, self.spec.task)
        self.config = config
        self.device = check_device(device)

        self.prior_cache = check_writable_dir(prior_cache, "the prior cache",
                                              "pass --prior-cache a writable directory (it holds locks and checkpoints)")
        self.progress = progress
        self.robot = robot_of(self.spec.task)
        spec_record = {**dataclasses.asdict(self.spec)}
        self.label = run_label(self.spec, config)
        self.run = Run(run_dir, spec_record, self.label, config.to_dict(),
                       identity=lambda cfg: run_identity(self.spec.method, cfg, full_defaults()))
        self._source = self._target = None
        self._prior = self._energies = None

    # -- helpers shared by stages
    def datasets(self):
        if self._source is None:
            self._source, self._target = _load_datasets(self.spec, self.config)
        return self._source, self._target

    def path(self, *parts: str) -> str:
        return os.path.join(self.run.dir, *parts)

    def prior(self):
        if self._prior is None:
            self._prior = TrajectoryPrior.load(self.cached_artifact("prior"), self.device)
        return self._prior

    def cached_artifact(self, stage: str) -> str:
        """Where a shared artifact of an earlier stage (the prior, the energies) is now: under this
        run's --prior-cache by its cache-relative path when it is there (a cache moved, or mounted at
        another path on another node), else where the stage recorded it."""

        outputs = self.run.outputs(stage)
        moved = os.path.join(self.prior_cache, outputs["cache_path"]) if outputs.get("cache_path") else None
        done_file = "prior.json" if stage == "prior" else ENERGY_JSON  # written last: the artifact is complete
        found = moved if moved and os.path.isfile(os.path.join(moved, done_file)) else outputs["dir"]
        cache = os.path.realpath(self.prior_cache)
        if os.path.commonpath([os.path.realpath(found), cache]) != cache and \
                os.path.commonpath([os.path.realpath(found), os.path.realpath(self.run.dir)]) != os.path.realpath(self.run.dir):
            raise ValueError(f"{self.run.path}: the {stage} stage names {found}, outside the prior cache {self.prior_cache} "
                             "and the run; the record is damaged or crafted: train the run again into a fresh --run-dir")
        return found

    def energies(self):
        if self._energies is None:
            self._energies = EnergySet.load(self.cached_artifact("energies"), self.prior(), self.device)
        return self._energies

    # -- stages
    def stage_data(self) -> tuple[dict, bool]:
        source, target = self.datasets()
        out = {}
        for name, ds in (("source", source), ("target", target)):
            md = ds.metadata
            out[name] = {
                "n_transitions": int(ds["observations"].shape[0]),
                "file": md.get("path"),
                "content_sha256": md.get("content_sha256"),
                "return_mean": md.get("return_mean"),
                "normalized_score": md.get("normalized_score"),
            }
        return out, False

    def stage_prior(self) -> tuple[dict, bool]:
        source, target = self.datasets()
        with_target = prior_trains_on_target(self.spec, self.config)
        data = _merge(source, target) if with_target else source
        hashes = [source.metadata["content_sha256"]] + ([target.metadata["content_sha256"]] if with_target else [])
        key = prior_key(self.config, self.robot, hashes)
        cache_dir = os.path.join(self.prior_cache, f"{self.robot}-{'source_target' if with_target else 'source'}-{key}")
        artifact = os.path.join(cache_dir, "prior")
        os.makedirs(cache_dir, exist_ok=True)
        with _exclusive(os.path.join(cache_dir, ".lock")):  # one trainer per cached prior
            return self._prior_locked(data, cache_dir, artifact, key, hashes)

    def _prior_locked(self, data, cache_dir: str, artifact: str, key: str, hashes: list[str]) -> tuple[dict, bool]:
        reused = os.path.exists(os.path.join(artifact, "prior.json"))  # written last, atomically
        if reused:
            prior = TrajectoryPrior.load(artifact, self.device)
            print(f"[prior] reusing {cache_dir} (same robot, data and config)")
        else:
            ckpt = os.path.join(cache_dir, "prior_ckpt.pt")
            if os.path.exists(ckpt):
                step = int(load_training_state(ckpt)["step"])
                print(f"[prior] resuming from its checkpoint at step {step}/{self.config.cedge.prior.steps}")
            prior = train_prior(data, self.config.cedge, cache_dir, device=self.device, progress=self.progress)
        self._prior = prior
        return {"dir": artifact, "cache_path": os.path.relpath(artifact, self.prior_cache), "cache_key": key,
                "content_hash": prior.content_hash(), "data": hashes}, reused

    def stage_energies(self) -> tuple[dict, bool]:
        """Energies depend on the target, the prior and their own config, not on how they guide:
        every method and ablation on this target with this prior shares one cached set."""

        source, target = self.datasets()
        prior = self.prior()
        # guidance settings do not change training: leave them out of what the energies record
        train_config = dataclasses.replace(self.config.cedge, guidance=GuidanceConfig())
        energy_key = dataclasses.asdict(train_config.energy)
        for name, default in ENERGY_LATER_DEFAULTS.items():  # at "as before": cached sets keep their keys
            if name != "return_base_channels" and energy_key[name] == default:  # that one was in the key from the start
                energy_key.pop(name)
        key = sha256_json({"energy": energy_key, "prior": prior.content_hash(),
                           "data": [source.metadata["content_sha256"], target.metadata["content_sha256"]],
                           "seed": train_config.seed, "task": self.spec.task})[:16]
        cache_dir = os.path.join(self.prior_cache, "energies", f"{self.spec.task}-{key}")
        artifact = os.path.join(cache_dir, "energies")
        os.makedirs(cache_dir, exist_ok=True)
        with _exclusive(os.path.join(cache_dir, ".lock")):
            reused = os.path.exists(os.path.join(artifact, ENERGY_JSON))  # written last, atomically
            if reused:
                es = EnergySet.load(artifact, prior, self.device)
                print(f"[energies] reusing {cache_dir} (same target, prior, data and config)")
            else:
                es = train_energies(source, target, prior, train_config, cache_dir, device=self.device,
                                    progress=self.progress, task=self.spec.task)
        self._energies = es
        return {"dir": artifact, "cache_path": os.path.relpath(artifact, self.prior_cache), "cache_key": key,
                "content_hash": es.content_hash()}, reused

    def stage_planner(self) -> tuple[dict, bool]:
        env = make(self.spec.task)
        critic = self._target_critic() if self.config.planner_rank == "critic" else None
        planner = CEDGEPlanner(self.prior(), self.energies(), self.config.cedge.guidance, env.action_space,
                               seed=self.spec.seed, replan_every=self.config.planner_replan_every, critic=critic)
        env.close()
        planner.save(self.path("planner"))
        return {"agent": self.path("planner"), "kind": "planner"}, False

    def _target_critic(self):
        """IQL trained on the target data alone (as `--method iql --data target` trains it, in this
        run's critic/; resumable), whose critic ranks a planner's candidates."""

        _, target = self.datasets()
        low, high = self._action_bounds()
        train_iql([target], self.path("critic"), self._iql_config(), action_low=low, action_high=high, task=self.spec.task,
                  device=self.device, progress=self.progress, dataset_names=["target"], export=False)
        return IQL.load(self.path("critic", "iql_final.pt"), self.device)

    def _iql_config(self):
        """The `iql` section, its rewards scaled by the real data's episode returns where asked for."""

        if not self.config.iql_reward_normalization:
            return self.config.iql
        source, target = self.datasets()
        # from whole episodes of real data, never from synthetic segments
        return dataclasses.replace(self.config.iql, reward_scale=episode_return_scale(_merge(source, target)))

    def stage_reward(self) -> tuple[dict, bool]:
        source, target = self.datasets()
        model = train_reward_model([source, target], self.config.reward, self.path("reward"), device=self.device,
                                   progress=self.progress)
        return {"dir": self.path("reward"), "holdout_r2": float(model.metrics.get("holdout_r2", float("nan")))}, False

    def stage_synthetic(self) -> tuple[dict, bool]:
        source, target = self.datasets()
        reward_model = RewardModel.load(os.path.join(self.path("reward"), "reward_model.pt"), device=self.device)
        where = self.config.synthetic.start_states
        starts = (None if where == "noise" else np.asarray(target["observations"]) if where == "target"
                  else np.concatenate([np.asarray(source["observations"]), np.asarray(target["observations"])]))
        fns = sampler_fns(self.prior(), self.energies(), self.config.cedge.guidance,
                          first_stage=self.config.synthetic.first_stage, start_states=starts)
        out_path = self.path("synthetic", "synthetic.hdf5")
        os.makedirs(os.path.dirname(out_path), exist_ok=True)
        _, metadata = generate_synthetic(
            self.spec.task, fns.sample, fns.energy, reward_model.predict, self.config.synthetic, out_path=out_path,
            unguided_sample_fn=fns.unguided_sample, source_data=source,
            provenance={"prior_hash": self.prior().content_hash(), "energies_hash": self.energies().content_hash()},
            progress=self.progress,
        )
        self.run.record["synthetic_quality"] = metadata.get("quality")
        return {"path": out_path, "n_transitions": int(metadata.get("n_transitions", 0)),
                "quality": metadata.get("quality")}, False

    def stage_iql(self) -> tuple[dict, bool]:
        source, target = self.datasets()
        if self.spec.method == "cedge-policy":
            synthetic = datasets.read_dataset(self.run.outputs("synthetic")["path"], task=self.spec.task)
            names = self.config.synthetic.downstream.split("+")  # DOWNSTREAM's values name the datasets
            train_sets = [{"synthetic": synthetic, "source": source, "target": target}[n] for n in names]
            rows = self.config.synthetic.synthetic_batch or self.config.iql.batch_size
            batch_sizes = [rows if n == "synthetic" else self.config.iql.batch_size for n in names]
        elif self.spec.method == "dara":
            clf, dara_config = load_classifiers(self.path("dara"), self.device)
            train_sets, names = [augment_rewards(source, clf, dara_config), target], ["source (DARA)", "target"]
        else:
            train_sets, names = self._chosen_data()
        if self.spec.method != "cedge-policy":
            batch_sizes = [self.config.iql.batch_size] * len(train_sets)
        low, high = self._action_bounds()
        eval_env = self.spec.task if self.config.iql.eval_every > 0 else None  # periodic evaluation, if asked for
        train_iql(train_sets, self.path("iql"), self._iql_config(), batch_sizes=batch_sizes, action_low=low, action_high=high,
                  eval_env=eval_env, task=self.spec.task, device=self.device, progress=self.progress, dataset_names=names)
        return {"agent": self.path("iql", "policy.zip"), "kind": "sb3"}, False

    def _chosen_data(self) -> tuple[list, list[str]]:
        source, target = self.datasets()
        choice = {"source": ([source], ["source"]), "target": ([target], ["target"]),
                  "source+target": ([source, target], ["source", "target"])}
        return choice[self.spec.data]

    def _action_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        env = make(self.spec.task)
        low, high = env.action_space.low, env.action_space.high
        env.close()
        return low, high

    def stage_td3bc(self) -> tuple[dict, bool]:
        train_sets, names = self._chosen_data()
        low, high = self._action_bounds()
        config = self.config.td3bc
        train_td3bc(train_sets, self.path("td3bc"), config, action_low=low, action_high=high,
                    eval_env=self.spec.task if config.eval_every > 0 else None, task=self.spec.task, device=self.device,
                    progress=self.progress, dataset_names=names)
        return {"agent": self.path("td3bc", "policy.zip"), "kind": "sb3"}, False

    def stage_bosa(self) -> tuple[dict, bool]:
        source, target = self.datasets()
        low, high = self._action_bounds()
        config = self.config.bosa
        train_bosa([source, target], self.path("bosa"), config, action_low=low, action_high=high,
                   eval_env=self.spec.task if config.eval_every > 0 else None, task=self.spec.task, device=self.device,
                   progress=self.progress, dataset_names=["source", "target"])
        return {"agent": self.path("bosa", "policy.zip"), "kind": "sb3"}, False

    def stage_mobody(self) -> tuple[dict, bool]:
        source, target = self.datasets()
        clf, dara_config = load_classifiers(self.path("dara"), self.device)  # DARA-regularized source rewards
        low, high = self._action_bounds()
        config = self.config.mobody
        train_mobody([augment_rewards(source, clf, dara_config), target], self.path("mobody"), config,
                     action_low=low, action_high=high, eval_env=self.spec.task if config.eval_every > 0 else None,
                     task=self.spec.task, device=self.device, progress=self.progress,
                     dataset_names=["source (DARA)", "target"])
        return {"agent": self.path("mobody", "policy.zip"), "kind": "sb3"}, False

    def stage_dara(self) -> tuple[dict, bool]:
        source, target = self.datasets()
        clf = train_classifiers(source, target, self.config.dara, self.path("dara"), device=self.device,
                                progress=self.progress)
        return {"dir": self.path("dara"), **penalty_summary(clf, source, target)}, False

    def stage_evaluate(self) -> tuple[dict, bool]:
        agent_stage = agent_stage_of(self.spec.method)
        out = self.run.outputs(agent_stage)
        ec = self.config.eval
        episodes = ec.planner_episodes if out["kind"] == "planner" else ec.episodes
        # RUN/eval may already hold an evaluate.py evaluation of this run (after --no-eval): keep it
        check_replaces_only_a_rerun(
            self.path("eval"), evaluation_identity(self.spec.task, [self.spec.seed], episodes, True, ec.max_episode_steps),
            fix=f"move {self.path('eval')} elsewhere to keep it and resume, or resume with --no-eval")
        agent = load_agent(out["agent"], device=self.device)
        env_kwargs = {"max_episode_steps": ec.max_episode_steps} if ec.max_episode_steps else None
        result = evaluate(agent, self.spec.task, episodes=episodes, seeds=[self.spec.seed], n_envs=ec.n_envs,
                          env_kwargs=env_kwargs)
        result.extra = {"label": self.label, "agent": out["agent"], "max_episode_steps": ec.max_episode_steps or 1000}
        json_path, csv_path = result.save(self.path("eval"))
        return {"results": json_path, "csv": csv_path, "mean_score": result.mean_score,
                "mean_return": float(np.mean(result.returns))}, False

    def stages(self) -> list[str]:
        return list(STAGES[self.spec.method])

    def execute(self, evaluate: bool = True, until: str | None = None) -> dict:
        """Run every stage that is not yet done (up to ``until``, one of UNTIL_CHOICES); returns the
        run record."""

        seed_everything(self.spec.seed)
        with exclusive_run(self.run.dir, f"train.py {self.label} on {self.spec.task}"):
            for name in stages_until(self.spec.method, until):
                if name == "evaluate" and not evaluate:
                    continue
                self.run.stage(name, getattr(self, f"stage_{name}"))
        return self.run.record


# Each method's stages, in order.
STAGES: dict[str, tuple[str, ...]] = {
    "cedge-planner": ("data", "prior", "energies", "planner", "evaluate"),
    "diffuser": ("data", "prior", "energies", "planner", "evaluate"),
    "cedge-policy": ("data", "prior", "energies", "reward", "synthetic", "iql", "evaluate"),
    "iql": ("data", "iql", "evaluate"),
    "td3bc": ("data", "td3bc", "evaluate"),
    "dara": ("data", "dara", "iql", "evaluate"),
    "bosa": ("data", "bosa", "evaluate"),
    "mobody": ("data", "dara", "mobody", "evaluate"),
}
# The config sections each stage reads: a run's identity is the sections of its stages, so a setting
# of another method (or a section added for one) never makes an existing run "another run".
STAGE_SECTIONS: dict[str, tuple[str, ...]] = {
    "data": ("data",), "prior": ("cedge", "prior_data"), "energies": ("cedge",),
    "planner": ("cedge", "planner_replan_every", "planner_rank"),
    "reward": ("reward",), "synthetic": ("cedge", "synthetic"), "iql": ("iql", "iql_reward_normalization"),
    "td3bc": ("td3bc",), "dara": ("dara",), "bosa": ("bosa",), "mobody": ("mobody", "dara"), "evaluate": ("eval",),
}


#: what a planner that ranks by a critic reads beside its own sections (the critic's IQL)
CRITIC_SECTIONS = {"iql", "iql_reward_normalization"}


def full_defaults() -> dict:
    """Every field of a default PipelineConfig (to_dict leaves some out at their defaults)."""
    return dataclasses.asdict(PipelineConfig())


def run_identity(method: str, config: dict, defaults: dict | None = None) -> dict:
    """The sections of a config dict (`PipelineConfig.to_dict()`) that ``method``'s stages read.
    With ``defaults`` (a default config's dict), sections and fields missing from ``config``
    (written before they existed) take their defaults: the values the code that wrote it ran with."""
    sections = {s for stage in STAGES[method] for s in STAGE_SECTIONS[stage]}
    if "planner" in STAGES[method] and config.get("planner_rank") == "critic":
        sections |= CRITIC_SECTIONS  # its critic is IQL's: only then does the planner read that section
    sections = sorted(sections)
    if defaults is None:
        return {s: config.get(s) for s in sections}
    return {s: _with_defaults(config[s], defaults.get(s)) if s in config else defaults.get(s) for s in sections}


def _with_defaults(value: Any, default: Any) -> Any:
    """``value`` with the keys it lacks taken from ``default``, recursively through dicts."""
    if isinstance(value, dict) and isinstance(default, dict):
        out = {k: _with_defaults(v, default.get(k)) for k, v in value.items()}
        for k, d in default.items():
            out.setdefault(k, d)
        return out
    return value


# `--until`: the shared stages in their order, then "train" (every stage but the evaluation).
UNTIL_CHOICES = ("data", "prior", "energies", "train", "evaluate")
_RANK = {"data": 0, "prior": 1, "energies": 2, "evaluate": 4}  # every other stage: 3 ("train")


def stages_until(method: str, until: str | None = None) -> list[str]:
    """The method's stages that run when a run stops after ``until`` (None: all of them)."""
    if until is None:
        return list(STAGES[method])
    if until not in UNTIL_CHOICES:
        raise ValueError(f"--until {until!r}: choose one of {', '.join(UNTIL_CHOICES)}")
    limit = UNTIL_CHOICES.index(until)
    return [s for s in STAGES[method] if _RANK.get(s, 3) <= limit]


@contextlib.contextmanager
def _exclusive(lock_path: str):
    """An exclusive advisory lock: a second run of the same prior waits, then reuses it."""
    import fcntl

    fd = open_lock_file(lock_path)  # never through a symlink, never a FIFO
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)


def agent_stage_of(method: str) -> str:
    """The stage whose output is the method's agent."""
    return {"cedge-planner": "planner", "diffuser": "planner", "td3bc": "td3bc", "bosa": "bosa",
            "mobody": "mobody"}.get(method, "iql")


def agent_task(agent) -> str | None:
    """The target world an agent was trained for, where it records one (CEDGE planners with energies,
    policies exported by this project); None for a foreign SB3 zip or an unguided planner."""
    energies = getattr(agent, "energies", None)
    task = getattr(energies, "task", None) if energies is not None else getattr(agent, "odrl_task", None)
    return task or None


def check_agent_fits(agent, task: str, cross_task: bool = False) -> None:
    """Refuse to evaluate an agent in a world it was not trained for: its observation and action
    sizes must fit the task's (HalfCheetah and Walker2d both have 17 / 6, so sizes are not enough:
    the recorded task must match too, unless ``cross_task``)."""

    task = resolve_task_id(task)
    env = make(task)
    obs_shape, act_shape = env.observation_space.shape, env.action_space.shape
    env.close()
    a_obs = getattr(getattr(agent, "observation_space", None), "shape", None)
    a_act = getattr(getattr(agent, "action_space", None), "shape", None)
    if (a_obs is not None and tuple(a_obs) != tuple(obs_shape)) or (a_act is not None and tuple(a_act) != tuple(act_shape)):
        raise ValueError(f"the agent acts on observations {a_obs} / actions {a_act}, {task} has {obs_shape} / "
                         f"{act_shape}; evaluate it on a task of its robot")
    trained = agent_task(agent)
    if trained is not None and resolve_task_id(trained) != task and not cross_task:
        raise ValueError(f"the agent was trained for {trained}, not {task}; pass --cross-task to evaluate it there "
                         "anyway (results go to their own directory)")


def load_agent(path: str, device: str = "cpu", processes: int = 1):
    """A CEDGE planner directory or any SB3 model zip, ready for `predict()`; ``processes`` > 1 splits
    a planner's decisions over that many 1-thread processes (planners only)."""
    if os.path.isdir(path):
        if not os.path.exists(os.path.join(path, PLANNER_JSON)):
            raise ValueError(f"{path} is a directory but not a CEDGE planner (no {PLANNER_JSON}); pass a planner or a model zip")
        try:
            return CEDGEPlanner.load(path, device=device, processes=processes)
        except (TypeError, AttributeError, IndexError) as exc:  # a planner file whose values have the wrong JSON types
            raise ValueError(f"{path}: its files do not have the shapes a CEDGE planner writes ({exc}); the planner "
                             "is damaged, train it again") from None
    if not os.path.exists(path):
        raise FileNotFoundError(f"no model at {path}; pass a CEDGE planner directory or an SB3 model zip")
    if not os.path.isfile(path):  # a FIFO or device: reading it could block forever
        raise ValueError(f"{path} is not a regular file; pass a CEDGE planner directory or an SB3 model zip")
    if processes != 1:
        raise ValueError(f"--processes {processes} splits a CEDGE planner's decisions; {path} is a model zip "
                         "(its policy acts in one process): leave --processes at 1")

    return load_sb3_zip(path, device)
