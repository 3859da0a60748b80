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
process's step with every run stepping, eager and compiled, beside the kernel floor of
``bench_floor.py`` (the update's four 128 x 128 products): the share of a step that is not them.

    python benchmarks/bench_compile.py [--pairs 2] [--runs 20] [--episodes 300] [--steady 3000]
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


def steady(steps: int) -> None:
    """One process of 10 runs on one thread, every run stepping (a step budget, no tail), eager then
    compiled: the milliseconds of a step beside bench_floor.py's four 128 x 128 products for it."""
    import torch

    from bench_dqn import matmul_peak, ours
    from bench_floor import dqn_floor

    torch.set_num_threads(1)
    floor = dqn_floor(matmul_peak())["big_s"]
    print(f"== one process, 10 runs, one thread, {steps} env steps per run (compiled before timing); "
          f"the four 128 x 128 products of a step alone: {floor * 1e3:.3f} ms")
    ours(100, 1, runs=10, flops=False, compile=True)  # compiles: the same shapes reuse its graph in this process
    for compiled in (False, True):
        r = ours(steps, 1, runs=10, flops=False, compile=compiled)
        step = 10 / (r["steps"] / r["seconds"])
        print(f"  {'compiled' if compiled else 'eager':8s} {r['steps'] / r['seconds']:7,.0f} env steps/s: {step * 1e3:.3f} ms "
              f"a step, {(step - floor) / step:.0%} of it beside the four products")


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
    ap.add_argument("--steady", type=int, default=3000, metavar="STEPS",
                    help="env steps per run of the one-process step timing against the kernel floor (0: skip)")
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
