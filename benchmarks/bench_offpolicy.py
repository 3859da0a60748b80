"""SAC and TD3 on Pendulum-v1: rl-lab's batched runs beside Stable-Baselines3, in one invocation.

Both with the preset's settings (``experiment=pendulum_sac``: the RL Zoo's SAC, 20k env steps,
step size 1e-3, SB3's defaults otherwise; ``experiment=pendulum_td3``: the Zoo's TD3). SB3 runs
``--seeds`` single-seed processes two at a time (one per core, one torch thread each); rl-lab
runs ``--runs`` runs in one command with ``runner.shards=2`` (two processes, one per core, each
training half of the runs; the same numbers as one process). Two torch threads in one process
are slower than one for these products (a 4-run SAC took longer with ``runner.threads=2``). Printed per
algorithm: each side's env steps per second over the whole machine and their ratio, the mean
of each run's last 10 training episodes (2000 env steps), and the greedy return of the final
agents (rl-lab: its summary's 100 evaluation episodes per run; SB3: 10 episodes per seed with
``evaluate_policy``).

With the preset's own runs and budget (the defaults), ``--page`` also writes its algorithm
page's results and learning curve from the same rl-lab run, as ``bench_algorithms.py`` does.

    pip install -c constraints.txt -e ".[bench]"   # Stable-Baselines3
    python benchmarks/bench_offpolicy.py [--algos sac td3] [--runs 20] [--seeds 2] [--steps 20000] [--page]
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

from bench_algorithms import parent_run, record
from bench_common import machine, two_at_a_time

RL_LAB = str(Path(sys.executable).with_name("rl-lab"))

SB3_RUN = r"""
import json, sys, time
import numpy as np, torch
torch.set_num_threads(1)
from stable_baselines3 import SAC, TD3
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.noise import NormalActionNoise
algo, seed, steps = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
start = time.perf_counter()
if algo == "sac":
    model = SAC("MlpPolicy", "Pendulum-v1", learning_rate=1e-3, seed=seed, device="cpu")
else:
    model = TD3("MlpPolicy", "Pendulum-v1", gamma=0.98, buffer_size=200_000, learning_starts=10_000,
                action_noise=NormalActionNoise(np.zeros(1), 0.1 * np.ones(1)), train_freq=(1, "episode"),
                gradient_steps=-1, learning_rate=1e-3, policy_kwargs=dict(net_arch=[400, 300]), seed=seed, device="cpu")
model.learn(total_timesteps=steps)
seconds = time.perf_counter() - start
last10 = float(np.mean([info["r"] for info in list(model.ep_info_buffer)[-10:]]))
greedy, _ = evaluate_policy(model, model.get_env(), n_eval_episodes=10, deterministic=True)
print(json.dumps({"seconds": seconds, "steps": model.num_timesteps, "last10": last10, "greedy": float(greedy)}))
"""


def sb3_reference(algo: str, seeds: int, steps: int) -> dict:
    start = time.perf_counter()
    outs = two_at_a_time(SB3_RUN, [[algo, str(seed), str(steps)] for seed in range(seeds)], f"Stable-Baselines3 {algo}")
    wall = time.perf_counter() - start
    return {"wall_s": wall, "rate": sum(o["steps"] for o in outs) / wall, "last10": np.array([o["last10"] for o in outs]),
            "greedy": np.array([o["greedy"] for o in outs])}


def rl_lab_run(algo: str, runs: int, steps: int, page: bool = False) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        where = f"{machine()}, load average {os.getloadavg()[0]:.1f} before the run"
        start = time.perf_counter()
        proc = subprocess.run([RL_LAB, f"experiment=pendulum_{algo}", f"runner.runs={runs}", f"runner.steps={steps}",
                               "runner.shards=2", "runner.progress=none", f"hydra.run.dir={tmp}/run",
                               f"tracking.uri=sqlite:///{tmp}/m.db"], capture_output=True, text=True, cwd=tmp)
        wall = time.perf_counter() - start
        if proc.returncode != 0:
            sys.exit(f"rl-lab failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-3000:]}")
        curves = pd.read_csv(Path(tmp) / "run" / "curves.csv")
        if page:  # the algorithm page's results, from this very run
            record(f"pendulum_{algo}", *parent_run(f"sqlite:///{tmp}/m.db"), Path(tmp) / "run", wall, where,
                   command=f"python benchmarks/bench_offpolicy.py --algos {algo} --page")
    last10 = curves.sort_values("episode").groupby("run")["return"].apply(lambda r: r.iloc[-10:].mean()).to_numpy()
    greedy = re.search(r"greedy evaluation .*?: (-?[\d.]+)", proc.stdout)
    return {"wall_s": wall, "rate": runs * steps / wall, "last10": last10,
            "greedy": float(greedy.group(1)) if greedy else float("nan")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--algos", nargs="+", default=["sac", "td3"], choices=["sac", "td3"])
    ap.add_argument("--runs", type=int, default=20, help="rl-lab runs in one command")
    ap.add_argument("--seeds", type=int, default=2, help="Stable-Baselines3 seeds (single-seed processes, two at a time)")
    ap.add_argument("--steps", type=int, default=20_000, help="env steps per run / per SB3 seed")
    ap.add_argument("--page", action="store_true", help="also write the algorithm page's results (the preset's runs and budget)")
    args = ap.parse_args()
    if args.page and (args.runs, args.steps) != (20, 20_000):
        sys.exit("--page records the preset as shipped: leave --runs 20 and --steps 20000")
    print(machine())
    for algo in args.algos:
        ref = sb3_reference(algo, args.seeds, args.steps)
        ours = rl_lab_run(algo, args.runs, args.steps, args.page)
        print(f"== {algo.upper()}, Pendulum-v1, {args.steps} env steps per run")
        print(f"Stable-Baselines3, {args.seeds} seeds: {ref['rate']:7.1f} env steps/s ({ref['wall_s']:.0f} s); last 10 "
              f"episodes {ref['last10'].mean():7.1f} (seeds {', '.join(f'{x:.0f}' for x in ref['last10'])}); greedy "
              f"{ref['greedy'].mean():7.1f}")
        print(f"rl-lab, {args.runs} runs:           {ours['rate']:7.1f} env steps/s ({ours['wall_s']:.0f} s, whole "
              f"command); last 10 episodes {ours['last10'].mean():7.1f} (runs {ours['last10'].min():.0f} to "
              f"{ours['last10'].max():.0f}); greedy {ours['greedy']:7.1f}")
        print(f"throughput: rl-lab {ours['rate'] / ref['rate']:.2f}x Stable-Baselines3 on the whole machine")


if __name__ == "__main__":
    main()
