"""Speed of the odrl_envs worlds: env construction, stepping, and the dynamics yardstick.

    python benchmarks/bench_envs.py            # full run (~1-2 min on 2 cores)
    python benchmarks/bench_envs.py --quick

Prints:
  * build: median wall time of gymnasium.make(task) after the first build (target <= 50 ms),
    plus the first (cold-cache) build;
  * step: env.step() per second for the unmodified gymnasium v5 env, the {Robot}-source id and
    targets (same random actions; median of interleaved repeats; target: within 5% of v5);
  * dynamics: TrueDynamics transitions per second.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time

import gymnasium
import numpy as np

import odrl_envs
from odrl_envs.dynamics import TrueDynamics

BUILD_TASKS = [
    "HalfCheetah-gravity-0.5", "HalfCheetah-morph-thigh-hard", "Hopper-friction-0.1",
    "Hopper-morph-torso-hard", "Walker2d-kinematic-footjnt-medium", "Walker2d-morph-leg-easy",
    "Ant-friction-5.0", "Ant-morph-alllegs-hard",
]
UNMODIFIED = {
    "HalfCheetah": ("HalfCheetah-v5", {}),
    "Hopper": ("Hopper-v5", {}),
    "Walker2d": ("Walker2d-v5", {"xml_file": os.path.join(os.path.dirname(gymnasium.__file__), "envs", "mujoco", "assets", "walker2d.xml")}),
    "Ant": ("Ant-v5", {"include_cfrc_ext_in_observation": False, "contact_cost_weight": 0.0}),
}


def bench_build(repeats: int) -> None:
    print(f"== build: gymnasium.make(task), {repeats} repeats after the first")
    all_ms = []
    for task in BUILD_TASKS:
        t0 = time.perf_counter()
        gymnasium.make(task).close()
        first = (time.perf_counter() - t0) * 1e3
        ms = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            gymnasium.make(task).close()
            ms.append((time.perf_counter() - t0) * 1e3)
        all_ms += ms
        print(f"  {task:36s} first {first:7.2f} ms   median {statistics.median(ms):6.2f} ms   max {max(ms):6.2f} ms")
    print(f"  overall median {statistics.median(all_ms):.2f} ms (target <= 50 ms)")


def _steps_per_s(env, actions: np.ndarray) -> float:
    env.reset(seed=0)
    t0 = time.perf_counter()
    for a in actions:
        _, _, term, trunc, _ = env.step(a)
        if term or trunc:
            env.reset()
    return len(actions) / (time.perf_counter() - t0)


def bench_step(steps: int, repeats: int) -> None:
    print(f"== step: env.step() per second, {steps} steps, best of {repeats} interleaved repeats")
    print("   (a target's physics differs from the source's; compare it with the v5 class on the same XML)")
    for robot in odrl_envs.ROBOTS:
        env_id, kw = UNMODIFIED[robot]
        target = gymnasium.make(f"{robot}-morph-{odrl_envs.tasks(robot=robot, kind='morph')[0].part}-medium")
        envs = {
            f"{env_id} (unmodified)": gymnasium.make(env_id, **kw),
            f"{robot}-source": gymnasium.make(f"{robot}-source"),
            # same physics, two construction paths: isolates what odrl_envs adds to a step
            f"{target.spec.id}": target,
            f"  {env_id}(xml_file=same edited XML)": gymnasium.make(
                env_id, **{**kw, "xml_file": target.unwrapped.fullpath}
            ),
        }
        actions = np.random.default_rng(0).uniform(-1, 1, (steps,) + envs[f"{robot}-source"].action_space.shape)
        actions = actions.astype(np.float32)
        rates: dict[str, list[float]] = {k: [] for k in envs}
        for _ in range(repeats):
            for k, env in envs.items():
                rates[k].append(_steps_per_s(env, actions))
        # best-of-N: background load only ever slows a run down
        base = max(rates[f"{env_id} (unmodified)"])
        for k, r in rates.items():
            m = max(r)
            print(f"  {k:38s} {m:9.0f} steps/s   {100 * (m / base - 1):+6.1f}% vs unmodified")


def bench_dynamics(n: int) -> None:
    print(f"== dynamics: TrueDynamics.next_observations on {n} transitions")
    for task in ("HalfCheetah-gravity-0.5", "Hopper-morph-foot-easy", "Walker2d-friction-2.0", "Ant-kinematic-hipjnt-hard"):
        env = odrl_envs.make(task)
        rng = np.random.default_rng(0)
        obs, _ = env.reset(seed=0)
        O, A = [], []
        for _ in range(n):
            a = rng.uniform(-1, 1, env.action_space.shape)
            O.append(obs), A.append(a)
            obs, _, term, trunc, _ = env.step(a)
            if term or trunc:
                obs, _ = env.reset()
        dyn = TrueDynamics(task)
        t0 = time.perf_counter()
        dyn.next_observations(np.array(O), np.array(A))
        dt = time.perf_counter() - t0
        print(f"  {task:36s} {n / dt:9.0f} transitions/s  (1e5 transitions: {1e5 / (n / dt):6.1f} s)")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="fewer repeats")
    args = p.parse_args()
    os.environ.setdefault("ODRL_ENVS_CACHE", tempfile.mkdtemp(prefix="odrl_bench_"))  # cold first build
    print(f"machine: {os.cpu_count()} CPUs; load average {os.getloadavg()}")
    bench_build(repeats=5 if args.quick else 30)
    bench_step(steps=500 if args.quick else 2000, repeats=3 if args.quick else 7)
    bench_dynamics(n=300 if args.quick else 2000)


if __name__ == "__main__":
    main()
