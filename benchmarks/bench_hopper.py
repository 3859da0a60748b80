"""``hopper_ppo`` against Stable-Baselines3's PPO with the same settings, printed (issue 32).

The reference, measured in the same invocation: Stable-Baselines3's PPO with the RL Zoo's
Hopper settings (``conf/experiment/hopper_ppo.yaml`` lists them: VecNormalize on observations
and rewards, n_steps 512, batch 32, 5 epochs, gamma 0.999, 2 x 256 ReLU, log_std_init -2, ...),
one single-seed process per core, two at a time, as many seeds as rl-lab has runs. Each
process ends with greedy episodes under the frozen normalisation statistics.

rl-lab: ``rl-lab experiment=hopper_ppo`` (5 runs, its shards on both cores), the whole command
timed, its own sqlite store. Printed for both: env steps/s over the whole machine (training
alone, and the whole command), each run's final return (mean of its last 100 training
episodes) and the greedy evaluation.

    pip install -c constraints.txt -e ".[bench,mujoco]"   # Stable-Baselines3, MuJoCo
    python benchmarks/bench_hopper.py [--steps 500000] [--runs 5] [--eval-episodes 10] [--compile false,true]

``--compile false,true`` times rl-lab once per ``agent.compile`` value, after the same SB3
reference; the compiled runs share one Inductor cache in this invocation, so the first compiles
cold and is labelled so.
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pandas as pd

from bench_common import machine, two_at_a_time  # benchmarks/

RL_LAB = str(Path(sys.executable).with_name("rl-lab"))

SB3_RUN = r"""
import json, sys, time
import numpy as np, torch, gymnasium as gym
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecNormalize
torch.set_num_threads(1)
seed, steps, eval_episodes = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
start = time.perf_counter()
env = VecNormalize(make_vec_env("Hopper-v5", n_envs=1, seed=seed), gamma=0.999)
model = PPO("MlpPolicy", env, n_steps=512, batch_size=32, n_epochs=5, gamma=0.999, gae_lambda=0.99,
            learning_rate=9.80828e-5, ent_coef=0.00229519, clip_range=0.2, vf_coef=0.835671, max_grad_norm=0.7,
            policy_kwargs=dict(log_std_init=-2, ortho_init=False, activation_fn=torch.nn.ReLU,
                               net_arch=dict(pi=[256, 256], vf=[256, 256])),
            seed=seed, device="cpu", verbose=0)
model.learn(total_timesteps=steps)
train_s = time.perf_counter() - start
final = float(np.mean([info["r"] for info in model.ep_info_buffer]))  # the last 100 episodes (Monitor: raw rewards)
env.training, env.norm_reward = False, False  # evaluation under the frozen statistics
returns = []
for episode in range(eval_episodes):
    env.seed(10_000 + 100 * seed + episode)
    obs, done, total = env.reset(), False, 0.0
    while not done:
        action, _ = model.predict(obs, deterministic=True)
        obs, reward, dones, _ = env.step(action)
        total, done = total + float(env.get_original_reward()[0]), bool(dones[0])
    returns.append(total)
print(json.dumps({"seconds": time.perf_counter() - start, "train_s": train_s, "steps": model.num_timesteps,
                  "final": final, "eval": float(np.mean(returns)) if returns else float("nan")}))
"""


def sb3_reference(runs: int, steps: int, eval_episodes: int) -> dict:
    start = time.perf_counter()
    outs = two_at_a_time(SB3_RUN, [[str(seed), str(steps), str(eval_episodes)] for seed in range(runs)])
    wall = time.perf_counter() - start
    train_wall = sum(o["train_s"] for o in outs) / 2  # two processes at a time: the machine's training time
    return {"wall_s": wall, "train_s": train_wall, "steps": sum(o["steps"] for o in outs), "runs": outs}


def rl_lab_run(runs: int, steps: int, eval_episodes: int, compile: str = "false", cache: str | None = None) -> dict:
    """One ``rl-lab experiment=hopper_ppo`` command, timed whole; ``compile``: agent.compile, its kernels
    cached in ``cache``."""
    env = {**os.environ, **({"TORCHINDUCTOR_CACHE_DIR": cache} if cache else {})}
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        start = time.perf_counter()
        proc = subprocess.run([RL_LAB, "experiment=hopper_ppo", f"runner.runs={runs}", f"runner.steps={steps}",
                               f"runner.eval_episodes={eval_episodes}", "runner.progress=none", f"hydra.run.dir={out}",
                               f"agent.compile={compile}",
                               f"tracking.uri=sqlite:///{tmp}/m.db", f"tracking.artifact_location={tmp}/art"],
                              capture_output=True, text=True, cwd=tmp, env=env)
        wall = time.perf_counter() - start
        if proc.returncode != 0:
            sys.exit(f"rl-lab failed:\n{proc.stderr[-3000:]}")
        curves = pd.read_csv(out / "curves.csv")
    loop = float(re.search(r"wall time ([0-9.]+) s", proc.stdout).group(1))
    finals = [g["return"].dropna().tail(100).mean() for _, g in curves.groupby("run")]
    evals = re.search(r"greedy evaluation[^:]*: (-?[0-9.]+)", proc.stdout)
    return {"wall_s": wall, "train_s": loop, "steps": runs * steps, "finals": finals,
            "eval": float(evals.group(1)) if evals else float("nan"),
            "summary": [line.strip() for line in proc.stdout.splitlines() if "final return" in line or "greedy" in line]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=500_000, help="env steps per run and per SB3 seed (the preset's)")
    ap.add_argument("--runs", type=int, default=5, help="rl-lab runs, and SB3 seeds")
    ap.add_argument("--eval-episodes", type=int, default=10, help="greedy episodes per run after training")
    ap.add_argument("--compile", default="false", help="agent.compile values to time rl-lab with, comma-separated")
    args = ap.parse_args()
    print(machine())
    print(f"== hopper_ppo, {args.runs} runs x {args.steps:,} env steps, {args.eval_episodes} greedy episodes each")
    ref = sb3_reference(args.runs, args.steps, args.eval_episodes)
    sb3_finals = [o["final"] for o in ref["runs"]]
    rows = {"Stable-Baselines3 PPO (one seed per core)": (ref, sb3_finals,
                                                            statistics.mean(o["eval"] for o in ref["runs"]))}
    with tempfile.TemporaryDirectory() as cache:
        compiled_before = False
        for comp in args.compile.split(","):
            ours = rl_lab_run(args.runs, args.steps, args.eval_episodes, comp, cache)
            label = "rl-lab experiment=hopper_ppo" + (
                "" if comp == "false" else f" agent.compile={comp} ({'warm' if compiled_before else 'cold'})")
            compiled_before |= comp != "false"
            rows[label] = (ours, ours["finals"], ours["eval"])
    print(f"{'':56s} {'training':>14s} {'whole':>14s}  final return per run (mean, range)       greedy")
    for name, (r, finals, greedy) in rows.items():
        print(f"{name:56s} {r['steps'] / r['train_s']:8,.0f} st/s {r['steps'] / r['wall_s']:8,.0f} st/s  "
              f"{statistics.mean(finals):7.1f} ({min(finals):.1f} .. {max(finals):.1f})   {greedy:8.1f}")
    for name, (r, finals, _) in list(rows.items())[1:]:
        print(f"{name}: rl-lab / SB3 env steps/s: training {ref['train_s'] / r['train_s']:.2f}x, whole "
              f"{ref['wall_s'] / r['wall_s']:.2f}x (target >= 2x); final mean within SB3's range: "
              f"{min(sb3_finals) <= statistics.mean(finals) <= max(sb3_finals)}")
        for line in r["summary"]:
            print(f"  {line}")


if __name__ == "__main__":
    main()
