"""The article's DQN compiled (``agent.compile=true``: on CartPole the whole env step as one graph,
rl_lab/batched/fused.py) against the eager path, and the JAX yardstick, printed from one invocation
(issue 33).

Each rl-lab figure is the whole command a user runs, ``rl-lab experiment=cartpole_dqn_article
runner.episodes=300 runner.eval_episodes=0`` (its own sqlite store, its periodic checks, both cores),
its env steps from the summary over the command's wall time. The paths alternate, eager first; the
first compiled command starts with an empty compile cache (so its figure carries the compile),
the later ones reuse it, as a second experiment of the same shapes does. Printed for each: env
steps/s, the training loop's time, the final return with its 95% confidence interval, and whether the
compiled summary lies inside the eager one's interval. With ``--jax``, the JAX yardstick
(``../shared/yardsticks/jax_dqn.py``: the same DQN, the whole loop jitted) as two processes of 10
runs, one per core, as its README says, and each path's ratio to it. First (``--steady``), one
process's step at 10, 5 and 1 live runs, eager and compiled taking turns, beside the kernel floor
of ``bench_floor.py`` (the update's four 128 x 128 products): the share of a step that is not them.

    python benchmarks/bench_compile.py [--pairs 2] [--runs 20] [--episodes 300] [--steady 2000]
        [--jax /tmp/jaxvenv/bin/python ../shared/yardsticks/jax_dqn.py]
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

from bench_common import machine  # benchmarks/

RL_LAB = str(Path(sys.executable).with_name("rl-lab"))
JAX_FLAGS = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"


def whole_command(compiled: bool, runs: int, episodes: int, cache: Path) -> dict[str, float]:
    """One whole command; its env steps/s (over the command's wall time), loop time and summary."""
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [RL_LAB, "experiment=cartpole_dqn_article", f"runner.runs={runs}", f"runner.episodes={episodes}",
               "runner.eval_episodes=0", f"agent.compile={str(compiled).lower()}", f"tracking.uri=sqlite:///{tmp}/m.db",
               "runner.progress=none", f"hydra.run.dir={tmp}/out"]
        start = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp,
                              env={**os.environ, "TORCHINDUCTOR_CACHE_DIR": str(cache)})
        wall = time.perf_counter() - start
    if proc.returncode != 0:
        sys.exit(f"rl-lab failed:\n{proc.stderr[-3000:]}")
    loop = re.search(r"wall time ([0-9.]+) s, ([0-9]+) env steps", proc.stdout)
    final = re.search(r"final return .*?: ([-0-9.]+)\s+\[95% CI ([-0-9.]+), ([-0-9.]+)\]", proc.stdout)
    steps = int(loop.group(2))
    return {"wall": wall, "loop": float(loop.group(1)), "steps": steps, "rate": steps / wall,
            "final": float(final.group(1)), "low": float(final.group(2)), "high": float(final.group(3))}


def jax_rate(python: str, script: str) -> float:
    """The yardstick's env steps/s on the whole machine: two processes of 10 runs, one per core."""
    procs = [subprocess.Popen(["taskset", "-c", str(core), python, script, "10", "10000"], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, env={"XLA_FLAGS": JAX_FLAGS, "PATH": "/usr/bin:/bin"})
             for core in (0, 1)]
    rates = []
    for proc in procs:
        out, err = proc.communicate()
        if proc.returncode != 0:
            sys.exit(f"the JAX yardstick failed:\n{err[-2000:]}")
        rates.append(float(re.search(r"steps/s=([0-9.]+)", out).group(1)))
    return sum(rates)


def preset_runner(compiled: bool, runs: int):
    """The article preset's runner of ``runs`` runs in this process (a step budget too large
    to end), reset and ready to step."""
    from hydra import compose, initialize_config_module

    from rl_lab.config import register_configs, to_object
    from rl_lab.experiment import build
    from rl_lab.runner import Runner

    register_configs()
    with initialize_config_module("rl_lab.conf", version_base="1.3"):
        cfg = to_object(compose("config", overrides=["experiment=cartpole_dqn_article", f"runner.runs={runs}",
                                                     "agent.workers=1", f"agent.compile={str(compiled).lower()}"]))
    built = build(cfg)
    runner = Runner(env=built.env, agent=built.agent, schedule=built.schedule, episodes=None, steps=10 ** 9,
                    seeds=built.seeds, env_seeds=built.env_seeds)
    runner.obs_NO, _ = runner.env.reset(seed=runner.env_seeds)
    return runner


def steady(steps: int, rounds: int = 4) -> None:
    """One process of 10 runs on one thread, eager and compiled side by side, each first stepped past
    its compiles (and 1,000 steps, so that every run learns): the milliseconds of a step with 10, 5
    and 1 runs live, the two paths taking turns (``rounds``), beside bench_floor.py's four
    128 x 128 products of a step."""
    import torch

    from bench_dqn import matmul_peak
    from bench_floor import dqn_floor

    from rl_lab.cli import keep_freed_memory

    torch.set_num_threads(1)
    keep_freed_memory()  # as the rl-lab command does
    floor = dqn_floor(matmul_peak())["big_s"]
    print(f"== one process, 10 runs, one thread, {steps} steps at each number of live runs, the paths taking "
          f"turns; the four 128 x 128 products of a 10-run step alone: {floor * 1e3:.3f} ms")
    paths = {"eager": preset_runner(False, 10), "compiled": preset_runner(True, 10)}
    for live in (10, 5, 1):
        seconds = dict.fromkeys(paths, 0.0)
        for runner in paths.values():
            runner.live_R[:] = np.arange(10) < live
            for _ in range(1000 if live == 10 else 20):  # the compiles of this number of live runs, and learning
                runner._step()
        for _ in range(rounds):
            for name, runner in paths.items():
                start = time.perf_counter()
                for _ in range(steps // rounds):
                    runner._step()
                seconds[name] += time.perf_counter() - start
        ms = {name: s / (steps // rounds * rounds) * 1e3 for name, s in seconds.items()}
        share = f", {(ms['compiled'] - floor * 1e3) / ms['compiled']:.0%} of it beside the four products" if live == 10 else ""
        print(f"  {live:2d} live: eager {ms['eager']:.3f} ms a step, compiled {ms['compiled']:.3f} ms{share}: "
              f"compiled {ms['eager'] / ms['compiled']:.2f}x eager")


def show(name: str, r: dict[str, float], jax: float | None) -> None:
    vs_jax = f", {r['rate'] / jax:.2f}x JAX" if jax else ""
    print(f"{name:26s} {r['rate']:8,.0f} env steps/s (whole command {r['wall']:6.1f} s, loop {r['loop']:6.1f} s, "
          f"{r['steps']:,} env steps{vs_jax}); final {r['final']:.1f} [95% CI {r['low']:.1f}, {r['high']:.1f}]")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=2)
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--episodes", type=int, default=300)
    ap.add_argument("--jax", nargs=2, metavar=("PYTHON", "JAX_DQN_PY"))
    ap.add_argument("--steady", type=int, default=2000, metavar="STEPS",
                    help="steps of the one-process step timing at each number of live runs (0: skip)")
    args = ap.parse_args()
    print(machine())
    if args.steady:
        steady(args.steady)
    print(f"== rl-lab experiment=cartpole_dqn_article runner.runs={args.runs} runner.episodes={args.episodes} "
          "runner.eval_episodes=0, whole commands, alternating")
    jax = jax_rate(*args.jax) if args.jax else None
    if jax:
        print(f"JAX yardstick, 2 processes x 10 runs x 10,000 steps: {jax:8,.0f} env steps/s (its loops, compile excluded)")
    eager, compiled = [], []
    with tempfile.TemporaryDirectory() as cache:
        for pair in range(args.pairs):
            eager.append(whole_command(False, args.runs, args.episodes, Path(cache)))
            show(f"eager ({pair + 1})", eager[-1], jax)
            compiled.append(whole_command(True, args.runs, args.episodes, Path(cache)))
            show(f"compiled ({pair + 1}, cache {'cold' if pair == 0 else 'warm'})", compiled[-1], jax)
    for pair, (e, c) in enumerate(zip(eager, compiled)):
        inside = e["low"] <= c["final"] <= e["high"]
        print(f"pair {pair + 1}: compiled / eager {c['rate'] / e['rate']:.2f}x whole command, "
              f"{e['loop'] / c['loop']:.2f}x loop; compiled final {c['final']:.1f} "
              f"{'inside' if inside else 'OUTSIDE'} eager's CI [{e['low']:.1f}, {e['high']:.1f}]")


if __name__ == "__main__":
    main()
