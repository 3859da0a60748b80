"""PPO on Pendulum-v1 (continuous torque): rl-lab's 20 batched runs beside Stable-Baselines3, printed.

Both with ``experiment=pendulum_ppo``'s settings (the RL Zoo's Pendulum PPO
without gSDE: 4 envs x 1024 steps per rollout, minibatch 64, 10 epochs,
gamma 0.9, GAE lambda 0.95, step size 1e-3, clip 0.2, no entropy bonus, SB3's
default Gaussian policy with a state-independent log-std), 200k env steps per
run. The figure is the final return: each run's (or SB3 seed's) mean over its
last 100 episodes (SB3: its ``ep_info_buffer``, the last 100 episodes of its 4
envs, as rl-lab's), then the mean over runs. SB3 runs ``--seeds`` single-seed
processes, two at a time (one per core, one torch thread each), in the same
invocation.

    pip install -c constraints.txt -e ".[bench]"   # Stable-Baselines3
    python benchmarks/bench_pendulum.py [--seeds 4] [--steps 200000] [--skip-rl-lab]
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench_common import command, machine, two_at_a_time

RL_LAB = str(Path(sys.executable).with_name("rl-lab"))

SB3_RUN = r"""
import json, sys, time
import numpy as np, torch
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env
torch.set_num_threads(1)
seed, steps = int(sys.argv[1]), int(sys.argv[2])
start = time.perf_counter()
env = make_vec_env("Pendulum-v1", n_envs=4, seed=seed)
model = PPO("MlpPolicy", env, n_steps=1024, batch_size=64, n_epochs=10, gamma=0.9, gae_lambda=0.95,
            learning_rate=1e-3, clip_range=0.2, ent_coef=0.0, seed=seed, device="cpu", verbose=0)
model.learn(total_timesteps=steps)
final = float(np.mean([info["r"] for info in model.ep_info_buffer]))
print(json.dumps({"seconds": time.perf_counter() - start, "steps": model.num_timesteps, "final": final}))
"""


def sb3_reference(seeds: int, steps: int) -> dict:
    """``seeds`` single-seed Stable-Baselines3 processes, two at a time."""
    start = time.perf_counter()
    outs = two_at_a_time(SB3_RUN, [[str(seed), str(steps)] for seed in range(seeds)])
    finals = np.array([o["final"] for o in outs])
    return {"wall_s": time.perf_counter() - start, "finals": finals, "steps": sum(o["steps"] for o in outs)}


def rl_lab_run(steps: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        proc = subprocess.run([RL_LAB, "experiment=pendulum_ppo", f"runner.steps={steps}", "runner.progress=none",
                               f"hydra.run.dir={tmp}/run", f"tracking.uri=sqlite:///{tmp}/m.db",
                               f"tracking.artifact_location={tmp}/art"], capture_output=True, text=True, cwd=tmp)
        wall = time.perf_counter() - start
        if proc.returncode != 0:
            sys.exit(f"rl-lab failed:\n{proc.stderr[-3000:]}")
    final = float(re.search(r"final return \(mean of each run's last \d+ episodes\): (-?[\d.]+)", proc.stdout).group(1))
    lines = [line.strip() for line in proc.stdout.splitlines() if "final return" in line or "greedy" in line]
    return {"wall_s": wall, "final": final, "summary": lines}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=4, help="Stable-Baselines3 seeds (single-seed processes)")
    ap.add_argument("--steps", type=int, default=200_000, help="env steps per run / per SB3 seed")
    ap.add_argument("--skip-rl-lab", action="store_true")
    args = ap.parse_args()
    print(f"== Pendulum-v1, PPO beside Stable-Baselines3 ({machine()})", flush=True)
    print(f"   {command()}", flush=True)
    ref = sb3_reference(args.seeds, args.steps)
    f = ref["finals"]
    print(f"Stable-Baselines3 PPO, Pendulum-v1, {args.seeds} seeds x {args.steps} env steps ({ref['wall_s']:.0f} s, two "
          f"processes at a time): final return {f.mean():.1f} (seeds: {', '.join(f'{x:.0f}' for x in f)})")
    if args.skip_rl_lab:
        return
    ours = rl_lab_run(args.steps)
    print(f"rl-lab experiment=pendulum_ppo, 20 runs x {args.steps} env steps ({ours['wall_s']:.0f} s, whole command): "
          f"final return {ours['final']:.1f}, {ours['final'] - f.mean():+.1f} against Stable-Baselines3")
    for line in ours["summary"]:
        print(f"  {line}")


if __name__ == "__main__":
    main()
