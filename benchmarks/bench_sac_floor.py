"""How far a batched SAC can outrun Stable-Baselines3's on this CPU: the update's compute floor.

The off-policy figures (bench_offpolicy.py) are the whole command's throughput. This script
takes the part that dominates, one gradient update of the preset's SAC (``experiment=pendulum_sac``:
two 256 x 256 critics and a 256 x 256 actor, minibatch 256), and measures in one invocation:

* Stable-Baselines3's update: ``model.train(gradient_steps=N)`` on a filled buffer, one torch thread;
* rl-lab's update per run: ``SAC.update`` on R runs' minibatches at once, divided by R, one thread;
* the update's floating-point work, counted by ``torch.profiler`` (``with_flops``) on rl-lab's update;
* this core's matrix-multiply rate: a batched product of the update's largest shape
  (R x (256 x 256) @ (256 x 256)), the best case for the same work.

Printed: each time, the FLOPs per run-update, the floor (the FLOPs at that rate), and the ratios
SB3 / rl-lab (what the update reaches) and SB3 / floor (the most any implementation of the same
arithmetic could reach on this core). A throughput target above the second is out of reach without
doing less arithmetic per update.

    pip install -c constraints.txt -e ".[bench]"   # Stable-Baselines3
    python benchmarks/bench_sac_floor.py [--runs 2] [--updates 60]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository: tests.conftest's make_cfg
from bench_common import machine  # noqa: E402


def rl_lab_agent(runs: int):
    """The preset's SAC on ``runs`` runs, its replay filled with random transitions."""
    from rl_lab.experiment import build
    from tests.conftest import make_cfg

    built = build(make_cfg("experiment=pendulum_sac", f"runner.runs={runs}", "agent.learning_starts=0",
                           "tracking.enabled=false"))
    agent, rng = built.agent, np.random.default_rng(0)
    for _ in range(1000):  # fill without learning: learn() would update at every store
        obs = rng.uniform(-1, 1, (runs, 3)).astype(np.float32)
        a = rng.uniform(-1, 1, (runs, 1)).astype(np.float32)
        agent.replay.add(np.ones(runs, bool), obs, a, rng.normal(size=runs), obs, np.zeros(runs, bool),
                         np.zeros(runs, bool))
    return agent


def rl_lab_update_s(agent, updates: int) -> tuple[float, float]:
    """Seconds per update of all runs, and the FLOPs of one update of all runs."""
    active = np.ones(agent.num_runs, bool)

    def one():
        sample = agent.replay.sample(agent._slots_u.next(), n_step=1, gamma=agent.config.gamma)
        agent.update({k: agent.tensor(v) for k, v in sample.items()}, active)

    for _ in range(5):
        one()
    start = time.perf_counter()
    for _ in range(updates):
        one()
    seconds = (time.perf_counter() - start) / updates
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU], with_flops=True) as prof:
        one()
    flops = sum(e.flops for e in prof.key_averages() if e.flops)
    return seconds, flops


def sb3_update_s(updates: int) -> float:
    from stable_baselines3 import SAC

    model = SAC("MlpPolicy", "Pendulum-v1", learning_rate=1e-3, learning_starts=0, seed=0, device="cpu")
    model.learn(total_timesteps=300)  # fills the buffer (and updates once per step)
    model.train(gradient_steps=5, batch_size=256)
    start = time.perf_counter()
    model.train(gradient_steps=updates, batch_size=256)
    return (time.perf_counter() - start) / updates


def matmul_rate(runs: int, repeats: int = 200) -> float:
    """FLOP/s of a batched (R, 256, 256) @ (R, 256, 256) product, this core's best case."""
    a, b = torch.randn(runs, 256, 256), torch.randn(runs, 256, 256)
    for _ in range(10):
        torch.bmm(a, b)
    start = time.perf_counter()
    for _ in range(repeats):
        torch.bmm(a, b)
    return 2 * runs * 256**3 * repeats / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=2, help="runs per process (bench_offpolicy: 2 of 4 per core)")
    parser.add_argument("--updates", type=int, default=60)
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(machine())
    agent = rl_lab_agent(args.runs)
    ours_s, flops = rl_lab_update_s(agent, args.updates)
    theirs_s = sb3_update_s(args.updates)
    rate = matmul_rate(args.runs)
    per_run_s, per_run_flops = ours_s / args.runs, flops / args.runs
    floor_s = per_run_flops / rate
    print("one SAC update (pendulum_sac: 256 x 256 actor and twin critics, batch 256), one torch thread:")
    print(f"  Stable-Baselines3         {theirs_s * 1e3:7.2f} ms")
    print(f"  rl-lab, per run of {args.runs}     {per_run_s * 1e3:7.2f} ms   ({theirs_s / per_run_s:.2f}x SB3)")
    print(f"  work per run-update       {per_run_flops / 1e9:7.3f} GFLOP (torch.profiler, matrix products)")
    print(f"  this core's bmm rate      {rate / 1e9:7.1f} GFLOP/s ({args.runs} x 256^3)")
    print(f"  floor: that work at that rate {floor_s * 1e3:5.2f} ms   (SB3 / floor: {theirs_s / floor_s:.2f}x, "
          f"the most any batching of the same arithmetic reaches)")


if __name__ == "__main__":
    main()
