"""Foundation figures, printed, never asserted by the test suite.

1. **The default experiment** (``rl-lab``: tabular Q on CartPole-v1, 20 runs x 1000 episodes,
   MLflow on a new local sqlite store), run as a user runs it: its training loop, the whole
   process, the training thread's time inside the MLflow tracker during the loop, and the
   tracker's ``finish`` after it (the parent's curves queued and sent). ``--against COMMIT``
   (default 48e0151) runs the same command on that commit's code in interleaved pairs (a git
   worktree imported through PYTHONPATH with this venv's packages); the final return must
   be the same on both (the same numbers).
2. **Batching against the plain loop**: env steps per second of rl-lab's training loop at 4
   and 20 runs in one process, against ``benchmarks/reference_tabular_loop.py`` (one
   ``gymnasium.make`` env, ``np.digitize`` bins, the same settings), in the same invocation.
   Targets: 4 runs 2x, 20 runs 5x.
3. Optional (``--unbatched``): the 20 runs one process each through Hydra's multirun
   (``-m runner.runs=1 runner.seed=range(0,20)``), against the batched command.

    python benchmarks/bench_foundation.py [--pairs 2] [--against 48e0151] [--rounds 3] [--unbatched]
    python benchmarks/bench_foundation.py --pairs 0 --rounds 0 --unbatched   # the unbatched comparison alone
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

from bench_common import machine, remove_worktree, worktree  # benchmarks/

HERE = Path(__file__).resolve().parent
RL_LAB = str(Path(sys.executable).with_name("rl-lab"))
TIMING = "runner.callbacks=[{_target_: tracking_timing.TrackingTiming, path: timing.json}]"


def run(args: list[str], cwd: Path, code: Path | None = None) -> dict:
    """One ``rl-lab`` command in ``cwd``: whole-process seconds, the loop's (the summary's wall
    time), env steps/s, the final return, and the tracking timing if it was asked for."""
    cwd.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(HERE), *([str(code)] if code else [])])}
    start = time.perf_counter()
    proc = subprocess.run([RL_LAB, *args, "runner.progress=none"], cwd=cwd, capture_output=True, text=True, env=env)
    whole = time.perf_counter() - start
    if proc.returncode != 0:
        sys.exit(f"rl-lab {' '.join(args)} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    loop = re.search(r"wall time ([0-9.]+) s, ([0-9]+) env steps", proc.stdout)
    final = re.search(r"last 100 episodes\): ([0-9.]+)", proc.stdout)
    out = {"whole_s": whole, "loop_s": float(loop.group(1)), "env_steps": int(loop.group(2)),
           "final": float(final.group(1)) if final else float("nan")}
    timing = cwd / "timing.json"
    if timing.exists():
        out |= json.loads(timing.read_text())
    return out


def default_experiment(args: argparse.Namespace, tmp: Path) -> None:
    codes = {"this commit": None}
    if args.against:
        codes[args.against] = worktree(args.against, tmp / "against")
    rows: dict[str, list[dict]] = {name: [] for name in codes}
    for i in range(args.pairs):
        for name, code in codes.items():  # interleaved: each pair under the same load
            timed = [TIMING] if code is None else []  # runner.callbacks is newer than 48e0151
            rows[name].append(run(timed, tmp / f"default-{name.replace(' ', '_')}-{i}", code))
    print(f"== the default experiment: `rl-lab` (tabular_q, CartPole-v1, 20 runs x 1000 episodes, MLflow on a new "
          f"sqlite store); {args.pairs} interleaved pair(s), medians")
    print(f"{'':14s} {'loop':>8s} {'whole':>8s} {'beyond the loop':>16s} {'tracking in loop':>17s} {'finish':>8s} "
          f"{'final return':>13s}")
    for name, runs in rows.items():
        med = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
        share = (f"{med['tracking_in_loop_s']:6.2f} s ({med['tracking_in_loop_s'] / med['loop_s']:5.1%})"
                 if "tracking_in_loop_s" in med else f"{'n/a':>17s}")
        finish = f"{med['finish_s']:6.2f} s" if "finish_s" in med else f"{'n/a':>8s}"
        print(f"{name:14s} {med['loop_s']:6.1f} s {med['whole_s']:6.1f} s {med['whole_s'] - med['loop_s']:14.1f} s "
              f"{share:>17s} {finish:>8s} {med['final']:13.1f}")
    if args.against:
        mine, theirs = (statistics.median(r["loop_s"] for r in rows[n]) for n in codes)
        whole_mine, whole_theirs = (statistics.median(r["whole_s"] for r in rows[n]) for n in codes)
        print(f"{args.against} / this commit: loop {theirs / mine:.2f}x, whole process {whole_theirs / whole_mine:.2f}x"
              " (above 1: this commit is faster)")
        remove_worktree(codes[args.against])


def against_plain_loop(tmp: Path, rounds: int) -> None:
    """Rounds of (plain loop, 4 runs, 20 runs), so that each ratio is taken within one round
    (this machine's speed drifts by tens of percent within minutes); medians over the rounds."""
    episodes = 1000
    rates: dict[str, list[float]] = {"plain": [], "4": [], "20": []}
    finals: dict[str, float] = {}
    for i in range(rounds):
        plain = json.loads(subprocess.run([sys.executable, str(HERE / "reference_tabular_loop.py"), "--episodes",
                                           str(episodes)], capture_output=True, text=True, check=True).stdout)
        rates["plain"].append(plain["steps_per_s"])
        finals["plain"] = plain["last100"]
        for runs in (4, 20):
            r = run([f"runner.runs={runs}", f"runner.episodes={episodes}"], tmp / f"batched-{runs}-{i}")
            rates[str(runs)].append(r["env_steps"] / r["loop_s"])
            finals[str(runs)] = r["final"]
    print(f"== rl-lab's training loop against the plain single-env loop (benchmarks/reference_tabular_loop.py), "
          f"{episodes} episodes per run; {rounds} round(s), each ratio within its round, medians")
    print(f"plain loop, 1 run             {statistics.median(rates['plain']):9,.0f} env steps/s   "
          f"(final {finals['plain']:.1f})")
    for runs, target in (("4", 2.0), ("20", 5.0)):
        ratios = [mine / plain for mine, plain in zip(rates[runs], rates["plain"])]
        print(f"rl-lab, {runs:>2s} runs in one process {statistics.median(rates[runs]):9,.0f} env steps/s   "
              f"{statistics.median(ratios):5.2f}x the plain loop (rounds: {', '.join(f'{x:.2f}' for x in ratios)}; "
              f"target {target:g}x)   (final {finals[runs]:.1f})")


def unbatched(tmp: Path) -> None:
    common = ["tracking.uri=sqlite:///outputs/mlflow.db"]
    batched = run(["experiment=cartpole_tabular", *common], tmp / "u")
    start = time.perf_counter()
    proc = subprocess.run([RL_LAB, "-m", "experiment=cartpole_tabular", "runner.runs=1", "runner.seed=range(0,20)",
                           "runner.progress=none", *common], cwd=tmp / "u", capture_output=True, text=True)
    wall = time.perf_counter() - start
    if proc.returncode != 0:
        sys.exit(proc.stderr[-3000:])
    single = sorted((tmp / "u" / "outputs" / "multirun").rglob("curves.csv"), key=lambda p: int(p.parent.name))
    single_RE = np.stack([pd.read_csv(p)["return"].to_numpy() for p in single])
    curves = pd.read_csv(next((tmp / "u" / "outputs" / "runs").rglob("curves.csv")))
    batched_RE = curves.pivot(index="run", columns="episode", values="return").to_numpy()
    print("== the same 20 runs unbatched: rl-lab -m runner.runs=1 runner.seed=range(0,20)")
    print(f"unbatched {wall:.1f} s, batched {batched['whole_s']:.1f} s: {wall / batched['whole_s']:.1f}x; "
          f"identical per-episode returns: {np.array_equal(single_RE, batched_RE)}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--pairs", type=int, default=2, help="interleaved pairs of the default experiment (0: none)")
    ap.add_argument("--against", default="48e0151", help="a commit to time beside this one ('' for none)")
    ap.add_argument("--rounds", type=int, default=3, help="rounds of the plain loop against 4 and 20 runs (0: none)")
    ap.add_argument("--unbatched", action="store_true", help="also the 20 runs one process each")
    args = ap.parse_args()
    print(machine())
    with tempfile.TemporaryDirectory() as tmp:
        if args.pairs:
            default_experiment(args, Path(tmp))
        if args.rounds:
            against_plain_loop(Path(tmp), args.rounds)
        if args.unbatched:
            unbatched(Path(tmp))


if __name__ == "__main__":
    main()
