"""PPO and A2C on CartPole-v1: rl-lab's 20 batched runs against Stable-Baselines3, printed.

The reference, measured in the same invocation: Stable-Baselines3's PPO (or
A2C, ``--algo a2c``) with the RL Zoo's CartPole-v1 settings, run as two
single-seed processes at once (one per core, one torch thread each), each
followed by 100 greedy episodes.

* PPO: 8 envs, n_steps 32, batch 256, gamma 0.98, GAE lambda 0.8, 20 epochs,
  step size 1e-3 and clip 0.2 decayed linearly to 0, no entropy bonus, 100k
  env steps.
* A2C: 8 envs, no entropy bonus, SB3's A2C defaults otherwise (n_steps 5,
  RMSprop 7e-4, gamma 0.99), 500k env steps (the Zoo's budget).

rl-lab: ``rl-lab experiment=cartpole_ppo`` (or ``cartpole_a2c``, the same
settings, 20 runs), the whole command timed. Printed: env steps/s of each,
the ratio, and the fraction of greedy starts that reach 500 steps. With
``--pairs N`` the reference and the rl-lab variants take turns N times, each
ratio against its own round's reference (the machine's speed drifts).

    pip install -c constraints.txt -e ".[bench]"   # Stable-Baselines3
    python benchmarks/bench_ppo.py [--algo ppo|a2c] [--steps N] [--skip-rl-lab] [--workers auto,1]
                                   [--compile false,true] [--pairs N]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench_common import command, machine, two_at_a_time

RL_LAB = str(Path(sys.executable).with_name("rl-lab"))

SB3_RUN = r"""
import json, sys, time
import numpy as np, torch, gymnasium as gym
from stable_baselines3 import A2C, PPO
from stable_baselines3.common.env_util import make_vec_env
torch.set_num_threads(1)
seed, steps, algo = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
start = time.perf_counter()
env = make_vec_env("CartPole-v1", n_envs=8, seed=seed)
if algo == "ppo":
    model = PPO("MlpPolicy", env, n_steps=32, batch_size=256, gae_lambda=0.8, gamma=0.98, n_epochs=20, ent_coef=0.0,
                learning_rate=lambda f: f * 1e-3, clip_range=lambda f: f * 0.2, seed=seed, device="cpu", verbose=0)
else:
    model = A2C("MlpPolicy", env, ent_coef=0.0, seed=seed, device="cpu", verbose=0)
model.learn(total_timesteps=steps)
train_s = time.perf_counter() - start
eval_env, full = gym.make("CartPole-v1"), 0
for episode in range(100):
    obs, _ = eval_env.reset(seed=10_000 + 100 * seed + episode)
    for t in range(500):
        action, _ = model.predict(obs, deterministic=True)
        obs, _, term, trunc, _ = eval_env.step(action)
        if term or trunc:
            break
    full += t == 499 and not term
print(json.dumps({"seconds": time.perf_counter() - start, "train_s": train_s, "steps": model.num_timesteps,
                  "success": full / 100}))
"""


DEFAULT_STEPS = {"ppo": 100_000, "a2c": 500_000}  # the RL Zoo's CartPole-v1 budgets


def sb3_reference(algo: str, steps: int) -> dict:
    """Two single-seed Stable-Baselines3 processes at once; their combined env steps/s."""
    start = time.perf_counter()
    outs = two_at_a_time(SB3_RUN, [[str(seed), str(steps), algo] for seed in (0, 1)])
    wall = time.perf_counter() - start
    return {"wall_s": wall, "steps": sum(o["steps"] for o in outs), "per_process": outs,
            "steps_per_s": sum(o["steps"] for o in outs) / wall, "success": sum(o["success"] for o in outs) / 2}


def rl_lab_run(algo: str, steps: int, workers: str = "auto", compile: str = "false", cache: str | None = None) -> dict:
    """The whole command, timed; ``workers``: agent.workers (``auto``: the preset's, null);
    ``compile``: agent.compile, its kernels cached in ``cache`` (shared by this invocation's runs)."""
    extra = [] if workers == "auto" else [f"agent.workers={workers}"]
    if compile != "false":
        extra.append(f"agent.compile={compile}")
    env = {**os.environ, **({"TORCHINDUCTOR_CACHE_DIR": cache} if cache else {})}
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        start = time.perf_counter()
        proc = subprocess.run([RL_LAB, f"experiment=cartpole_{algo}", f"runner.steps={steps}", "runner.progress=none",
                               f"hydra.run.dir={out}", f"tracking.uri=sqlite:///{tmp}/m.db",
                               f"tracking.artifact_location={tmp}/art", *extra], capture_output=True, text=True, cwd=tmp,
                              env=env)
        wall = time.perf_counter() - start
        if proc.returncode != 0:
            sys.exit(f"rl-lab failed:\n{proc.stderr[-3000:]}")
        lines = [line.strip() for line in proc.stdout.splitlines()
                 if "final return" in line or "greedy" in line or "wall time" in line]
    return {"wall_s": wall, "steps": 20 * steps, "steps_per_s": 20 * steps / wall, "summary": lines}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--algo", choices=sorted(DEFAULT_STEPS), default="ppo")
    ap.add_argument("--steps", type=int, help="env steps per run / per SB3 process (default: the Zoo's budget)")
    ap.add_argument("--skip-rl-lab", action="store_true")
    ap.add_argument("--workers", default="auto",
                    help="agent.workers values to time rl-lab's PPO with, comma-separated (auto: the default, "
                         "the job's cores as processes; 1: one process)")
    ap.add_argument("--compile", default="false",
                    help="agent.compile values to time rl-lab's PPO with, comma-separated (true: the minibatch step "
                         "as one torch.compile graph; the first compiled command compiles cold, later ones load "
                         "this invocation's cache)")
    ap.add_argument("--pairs", type=int, default=1,
                    help="rounds of the reference and the rl-lab variants, taking turns")
    args = ap.parse_args()
    steps = args.steps or DEFAULT_STEPS[args.algo]
    name = args.algo.upper()
    print(f"== {name} on CartPole-v1 beside Stable-Baselines3 ({machine()})", flush=True)
    print(f"   {command()}", flush=True)
    variants = [(w, c) for w in args.workers.split(",") for c in args.compile.split(",")] if args.algo == "ppo" \
        else [("auto", "false")]
    compiled_before = False
    with tempfile.TemporaryDirectory() as cache:
        for round_ in range(args.pairs):
            # the reference again in each round: this machine's speed drifts, so each ratio is taken
            # against the reference of its own round
            ref = sb3_reference(args.algo, steps)
            print(f"[round {round_ + 1}] Stable-Baselines3 {name}, 2 single-seed processes at once: {ref['steps']} env "
                  f"steps in {ref['wall_s']:.1f} s = {ref['steps_per_s']:.0f} env steps/s combined; greedy: "
                  f"{ref['success']:.0%} of 100 starts reach 500", flush=True)
            for o in ref["per_process"]:
                print(f"  process: {o['steps']} steps, training {o['train_s']:.1f} s ({o['steps'] / o['train_s']:.0f}/s), "
                      f"greedy {o['success']:.0%}")
            if args.skip_rl_lab:
                continue
            for workers, comp in variants:
                ours = rl_lab_run(args.algo, steps, workers, comp, cache)
                label = ("" if workers == "auto" else f" agent.workers={workers}") + \
                    ("" if comp == "false" else f" agent.compile={comp} ({'warm' if compiled_before else 'cold'} cache)")
                compiled_before |= comp != "false"
                print(f"rl-lab experiment=cartpole_{args.algo}{label}, 20 runs: {ours['steps']} env steps in "
                      f"{ours['wall_s']:.1f} s (whole command) = {ours['steps_per_s']:.0f} env steps/s -> "
                      f"{ours['steps_per_s'] / ref['steps_per_s']:.2f}x this round's reference (target >= 8x, aim 15x)",
                      flush=True)
                for line in ours["summary"]:
                    print(f"  {line}")

if __name__ == "__main__":
    main()
