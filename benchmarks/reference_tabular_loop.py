"""Tabular Q-learning on CartPole-v1, one run, written the plain way (the yardstick).

One ``gymnasium.make("CartPole-v1")``, the observation cut into bins with ``np.digitize``,
epsilon-greedy on a numpy Q table, and the DPOAC paper's update after every step:
``Q(s, a) <- (1 - alpha) Q(s, a) + alpha (r + gamma max_a' Q(s', a'))``, no bootstrap on
termination. The settings are rl-lab's defaults (``rl-lab`` with no arguments): bins
[3, 3, 8, 10] over CartPole's bounds, alpha 0.1, gamma 0.99, epsilon from 1 to 0 over
40,000 steps. rl-lab does not import this file; benchmarks run it as its own process.

    python benchmarks/reference_tabular_loop.py --episodes 3000 --seed 0

prints one JSON line: steps, seconds, steps_per_s, episodes, mean return of the last 100.
"""

from __future__ import annotations

import argparse
import json
import time

import gymnasium as gym
import numpy as np

BOUNDS = [(-2.4, 2.4), (-3.0, 3.0), (-0.2095, 0.2095), (-3.5, 3.5)]
BINS = [3, 3, 8, 10]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=3000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    edges = [np.linspace(low, high, n + 1)[1:-1] for (low, high), n in zip(BOUNDS, BINS)]
    q = np.zeros((*BINS, 2))
    alpha, gamma, horizon = 0.1, 0.99, 40_000

    def state(obs):
        return tuple(int(np.digitize(x, e)) for x, e in zip(obs, edges))

    env = gym.make("CartPole-v1")
    steps, returns = 0, []
    start = time.perf_counter()
    for episode in range(args.episodes):
        obs, _ = env.reset(seed=args.seed + episode if episode == 0 else None)
        s, done, total = state(obs), False, 0.0
        while not done:
            epsilon = max((horizon - steps) / horizon, 0.0)
            a = int(rng.integers(2)) if rng.random() < epsilon else int(np.argmax(q[s]))
            obs, reward, terminated, truncated, _ = env.step(a)
            s2 = state(obs)
            target = reward + (0.0 if terminated else gamma * q[s2].max())
            q[s][a] = (1 - alpha) * q[s][a] + alpha * target
            s, done, total, steps = s2, terminated or truncated, total + reward, steps + 1
        returns.append(total)
    seconds = time.perf_counter() - start
    print(json.dumps({"steps": steps, "seconds": round(seconds, 3), "steps_per_s": round(steps / seconds, 1),
                      "episodes": args.episodes, "last100": float(np.mean(returns[-100:]))}))


if __name__ == "__main__":
    main()
