"""Env steps/s of rl-lab's batched classic-control envs against Gymnasium's SyncVectorEnv, printed.

    python benchmarks/bench_gym_envs.py                      # the four ids below, 160 sub-envs
    python benchmarks/bench_gym_envs.py --ids Acrobot-v1 --num-envs 160 --seconds 2

For each id, in the same invocation and on the same random actions (the single action
space's, seeded):

* **batched**: ``env=gym env.id=<id>`` as rl-lab builds it (``env.vectorization=auto``:
  rl-lab's batched vector env: :class:`rl_lab.envs.acrobot.AcrobotVectorEnv`,
  :class:`rl_lab.envs.mountain_car.MountainCarVectorEnv`,
  :class:`rl_lab.envs.mountain_car.MountainCarContinuousVectorEnv`,
  :class:`rl_lab.envs.pendulum.PendulumVectorEnv`),
* **sync**: the same sub-envs through ``env.vectorization=sync`` (Gymnasium's
  ``SyncVectorEnv`` of ``gymnasium.make(id)`` sub-envs, rl-lab's snapshot subclass),

each stepped for about ``--seconds`` (autoreset steps included: they cost a reset), the
two timed alternately ``--repeats`` times and the best of each kept (the machine is shared).
Issue 32's target: batched at least 10x sync at 160 sub-envs for Acrobot and Pendulum (aim 30x).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import rl_lab  # noqa: F401  (registers the envs)
from rl_lab.envs.gym import make_gym_vector

from bench_common import machine

IDS = ("Acrobot-v1", "MountainCar-v0", "MountainCarContinuous-v0", "Pendulum-v1")


def rate(env_id: str, num_envs: int, vectorization: str, seconds: float, seed: int = 0) -> tuple[float, str]:
    """Env steps per second of ``num_envs`` sub-envs stepped for about ``seconds``."""
    env = make_gym_vector(env_id, num_envs, vectorization=vectorization)
    env.reset(seed=list(range(seed, seed + num_envs)))
    env.single_action_space.seed(seed)
    actions = [np.stack([env.single_action_space.sample() for _ in range(num_envs)]) for _ in range(64)]
    steps, start = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - start) < seconds:
        for a in actions:
            env.step(a)
        steps += len(actions)
    name = type(env).__name__
    env.close()
    return num_envs * steps / elapsed, name


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--ids", nargs="+", default=list(IDS))
    parser.add_argument("--num-envs", type=int, default=160, help="R x E sub-envs")
    parser.add_argument("--seconds", type=float, default=2.0, help="per measurement")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    print(machine())
    for env_id in args.ids:
        best = {"auto": (0.0, ""), "sync": (0.0, "")}
        for _ in range(args.repeats):
            for mode in best:
                best[mode] = max(best[mode], rate(env_id, args.num_envs, mode, args.seconds))
        (fast, fast_name), (slow, slow_name) = best["auto"], best["sync"]
        print(f"{env_id}, {args.num_envs} sub-envs, best of {args.repeats} x {args.seconds:g} s each")
        print(f"  env.vectorization=auto ({fast_name}) {fast:12,.0f} env steps/s")
        print(f"  env.vectorization=sync ({slow_name}) {slow:12,.0f} env steps/s")
        print(f"  batched / sync: {fast / slow:.1f}x")


if __name__ == "__main__":
    main()
