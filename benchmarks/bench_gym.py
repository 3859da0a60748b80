"""Throughput of a Gymnasium id through rl-lab's generic env path (``env=gym``).

    python benchmarks/bench_gym.py                       # Acrobot-v1, R x E = 160 sub-envs
    python benchmarks/bench_gym.py --id Pendulum-v1 --runs 20 --envs-per-run 8

Three figures, env steps per second, measured in the same run:

* **reference**: ``gymnasium.make(id)`` stepped one env at a time, in a plain
  Python loop with ``reset()`` at each episode end: what a user's own loop does;
* **vector env**: rl-lab's vector env for the id (``rl_lab.envs.gym`` under
  ``env.vectorization=auto``: the batched env where rl-lab has one, as for
  Acrobot-v1, else a ``SyncVectorEnv`` with snapshots) stepping R x E sub-envs
  together, the same random actions;
* **rl-lab runner**: the whole training loop (``agent=random``: no learning),
  episode accounting and masks included, over the same sub-envs.

The aim is that the vectorised paths are not slower per env step than the
reference (a vector env may not add per-step cost to the env's own).
"""

from __future__ import annotations

import argparse
import time

import gymnasium
import numpy as np

from bench_common import command, machine  # benchmarks/
import rl_lab  # noqa: F401  (registers envs and agents)
from rl_lab.envs.gym import make_gym_vector


def reference(env_id: str, steps: int, seed: int = 0) -> float:
    """Env steps per second of one env stepped by itself."""
    env = gymnasium.make(env_id)
    env.reset(seed=seed)
    env.action_space.seed(seed)
    actions = [env.action_space.sample() for _ in range(steps)]
    start = time.perf_counter()
    for a in actions:
        _, _, term, trunc, _ = env.step(a)
        if term or trunc:
            env.reset()
    return steps / (time.perf_counter() - start)


def vector(env_id: str, num_envs: int, vector_steps: int, seed: int = 0) -> tuple[float, str]:
    """Env steps per second of rl-lab's vector env (autoreset steps counted: they cost a reset)."""
    env = make_gym_vector(env_id, num_envs)
    env.reset(seed=list(range(seed, seed + num_envs)))
    env.action_space.seed(seed)
    actions = [env.action_space.sample() for _ in range(vector_steps)]
    start = time.perf_counter()
    for a in actions:
        env.step(a)
    rate = num_envs * vector_steps / (time.perf_counter() - start)
    name = type(env).__name__
    env.close()
    return rate, name


def runner(env_id: str, runs: int, envs_per_run: int, steps_per_run: int) -> float:
    """Transitions per second of rl-lab's training loop with the random agent."""
    from hydra import compose, initialize_config_module

    from rl_lab.config import register_configs, to_object
    from rl_lab.experiment import build
    from rl_lab.runner import Runner

    register_configs()
    with initialize_config_module("rl_lab.conf", version_base="1.3"):
        cfg = to_object(compose("config", overrides=[
            "env=gym", f"env.id={env_id}", "agent=random", f"runner.runs={runs}",
            f"runner.envs_per_run={envs_per_run}", "runner.episodes=null", f"runner.steps={steps_per_run}"]))
    built = build(cfg)
    loop = Runner(env=built.env, agent=built.agent, schedule=built.schedule, episodes=None, steps=steps_per_run,
                  seeds=built.seeds, env_seeds=built.env_seeds)
    start = time.perf_counter()
    result = loop.run()
    return result.env_steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--id", default="Acrobot-v1")
    parser.add_argument("--runs", type=int, default=20)
    parser.add_argument("--envs-per-run", type=int, default=8)
    parser.add_argument("--steps", type=int, default=200_000, help="env steps per measurement")
    args = parser.parse_args()
    print(f"== a Gymnasium id through the generic path ({machine()})", flush=True)
    print(f"   {command()}", flush=True)
    n = args.runs * args.envs_per_run
    ref = reference(args.id, args.steps)
    vec, name = vector(args.id, n, max(1, args.steps // n))
    run = runner(args.id, args.runs, args.envs_per_run, max(1, args.steps // args.runs))  # a run: E envs
    print(f"{args.id}, R x E = {args.runs} x {args.envs_per_run} = {n} sub-envs, {args.steps:,} env steps each")
    print(f"  reference: one gymnasium.make env, one step at a time   {ref:10,.0f} env steps/s")
    print(f"  rl-lab vector env ({name})          {vec:10,.0f} env steps/s  ({vec / ref:.2f}x)")
    print(f"  rl-lab runner, agent=random (whole loop)               {run:10,.0f} env steps/s  ({run / ref:.2f}x)")


if __name__ == "__main__":
    main()
