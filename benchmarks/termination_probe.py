"""How a policy's episodes end in a world: after how many steps, and by which of the env's healthy ranges.

    python benchmarks/termination_probe.py --task Hopper-gravity-0.5 --policy source --episodes 4
    python benchmarks/termination_probe.py --task Hopper-gravity-0.5 --policy behaviour-clone \
        --planner runs/Hopper-gravity-0.5/cedge-planner_critic-cpu-seed0/planner --episodes 5

--policy source: the robot's shipped medium SAC (even episodes deterministic, odd ones sampled, as
its data are). --policy behaviour-clone: the mean action of a planner's behaviour-policy energy
(the Gaussian policy fitted to the target data). Each episode prints its length, normalized
score, and the last state's torso height and pitch against the env's healthy ranges, so a fall
(height) tells itself apart from a pitch past the limit (angle).
"""

from __future__ import annotations

import argparse

import gymnasium
import torch

import odrl_envs  # noqa: F401  (registers the worlds)
from odrl_envs.scores import normalized_score


def source_policy(task: str, env):
    from odrl_envs.datasets.shipped import load_behaviour_policy

    model, _ = load_behaviour_policy(task.split("-")[0], env=env)
    return lambda obs, episode: model.predict(obs, deterministic=episode % 2 == 0)[0]


def behaviour_clone(path: str, env):
    from cedge_agent import CEDGEPlanner

    planner = CEDGEPlanner.load(path, observation_space=env.observation_space)
    if planner.energies is None:
        raise SystemExit(f"--planner {path}: this planner has no energies, so no behaviour policy to act with")
    policy, normalizer = planner.energies.policy.policy, planner.prior.normalizer

    @torch.no_grad()
    def act(obs, episode):
        mean, _ = policy(normalizer.normalize(torch.as_tensor(obs, dtype=torch.float32))[None])
        return mean[0].clamp(-1.0, 1.0).numpy()

    return act


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", required=True)
    parser.add_argument("--policy", choices=["source", "behaviour-clone"], default="source")
    parser.add_argument("--planner", help="a saved planner directory (for --policy behaviour-clone)")
    parser.add_argument("--episodes", type=int, default=4)
    args = parser.parse_args()
    if (args.policy == "behaviour-clone") != (args.planner is not None):
        parser.error("--policy behaviour-clone needs --planner PATH, and --planner needs --policy behaviour-clone")
    torch.set_num_threads(1)
    env = gymnasium.make(args.task)
    ranges = {name: getattr(env.unwrapped, f"_healthy_{name}_range", None) for name in ("z", "angle")}
    print(f"{args.task}: healthy torso height {ranges['z']}, pitch {ranges['angle']}")
    act = source_policy(args.task, env) if args.policy == "source" else behaviour_clone(args.planner, env)
    for episode in range(args.episodes):
        obs, _ = env.reset(seed=episode)
        total, steps, terminated, truncated = 0.0, 0, False, False
        while not (terminated or truncated):
            obs, reward, terminated, truncated, _ = env.step(act(obs, episode))
            total, steps = total + float(reward), steps + 1
        z, angle = float(obs[0]), float(obs[1])
        outside = [name for name, value, bounds in (("height", z, ranges["z"]), ("pitch", angle, ranges["angle"]))
                   if bounds is not None and not bounds[0] < value < bounds[1]]
        why = "the time limit" if not terminated else ", ".join(outside) or "the state range"
        print(f"episode {episode}: {steps} steps, score {normalized_score(args.task, total):.1f}, "
              f"height {z:.3f}, pitch {angle:.3f}: ended by {why}", flush=True)
    env.close()


if __name__ == "__main__":
    main()
