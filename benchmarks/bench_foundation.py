"""Foundation figures, printed, never asserted by the test suite.

1. The default tabular_q config on CartPole-v1, 20 runs x 1000 episodes, run as
   a user runs it (`rl-lab experiment=cartpole_tabular`): whole-command wall
   time and the 20-run mean return over episodes 900-999 (targets: < 60 s, >= 300).
2. The same 20 runs done without batching, as a Hydra user would:
   `rl-lab -m runner.runs=1 runner.seed=range(0,20)` (same seeds, so the same
   episodes, checked here), and the ratio of the two wall times (target >= 3x).

    python benchmarks/bench_foundation.py [--skip-unbatched]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

RL_LAB = str(Path(sys.executable).with_name("rl-lab"))


def timed(args: list[str], cwd: Path) -> float:
    start = time.perf_counter()
    proc = subprocess.run([RL_LAB, *args], cwd=cwd, capture_output=True, text=True)
    wall = time.perf_counter() - start
    if proc.returncode != 0:
        sys.exit(f"rl-lab {' '.join(args)} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    return wall


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--skip-unbatched", action="store_true", help="only the batched figure")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        cwd = Path(tmp)
        common = ["runner.progress=none", "tracking.uri=sqlite:///outputs/mlflow.db"]
        batched = timed(["experiment=cartpole_tabular", *common], cwd)
        curves = pd.read_csv(next((cwd / "outputs" / "runs").rglob("curves.csv")))
        returns_RE = curves.pivot(index="run", columns="episode", values="return").to_numpy()
        final = returns_RE[:, 900:1000].mean()
        steps = int(curves["length"].sum())
        print("== tabular_q on CartPole-v1, 20 runs x 1000 episodes (rl-lab experiment=cartpole_tabular)")
        print(f"whole command wall time      {batched:7.1f} s   (target < 60 s)")
        print(f"mean return, episodes 900-999 {final:7.1f}     (target >= 300)")
        print(f"per-run means               {np.round(returns_RE[:, 900:].mean(axis=1)).astype(int).tolist()}")
        print(f"env steps                    {steps:,}  ({steps / batched:,.0f}/s over the whole command)")
        if args.skip_unbatched:
            return
        unbatched = timed(
            ["-m", "experiment=cartpole_tabular", "runner.runs=1", "runner.seed=range(0,20)", *common], cwd
        )
        sweep = sorted((cwd / "outputs" / "multirun").rglob("curves.csv"), key=lambda p: int(p.parent.name))
        single_RE = np.stack([pd.read_csv(p)["return"].to_numpy() for p in sweep])
        same = single_RE.shape == returns_RE.shape and np.array_equal(single_RE, returns_RE)
        print("== the same 20 runs unbatched: rl-lab -m runner.runs=1 runner.seed=range(0,20)")
        print(f"unbatched wall time          {unbatched:7.1f} s")
        print(f"batched wall time            {batched:7.1f} s")
        print(f"ratio unbatched / batched    {unbatched / batched:7.2f}x  (target >= 3x)")
        print(f"identical per-episode returns in both: {same}")


if __name__ == "__main__":
    main()
