"""Start-up figures: the time from the command to the first env step, and ``--help``/``--cfg job``.

Each command runs as a user types it (the installed ``rl-lab``), in a fresh temporary folder.
The first step is stamped by a runner callback (benchmarks/first_step.py) at the runner's
``on_start``, after the env's reset, and the process ends there. ``--against COMMIT`` runs the
same commands on another commit's code in the same invocation, interleaved with this one's:
a git worktree of it, imported through PYTHONPATH with this venv's packages. Medians (and
minima) of ``--repeat`` runs; a machine's load moves them, the ratio in one invocation less.

    python benchmarks/bench_startup.py [--repeat 5] [--against 632c012]
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench_common import machine, remove_worktree, worktree  # benchmarks/

HERE = Path(__file__).resolve().parent
RL_LAB = str(Path(sys.executable).with_name("rl-lab"))
STAMP = ["runner.callbacks=[{_target_: first_step.FirstStep}]", "runner.progress=none"]


def timed(args: list[str], code: Path | None, cwd: Path, first_step: bool) -> float:
    """Seconds from start to the first step (``first_step``) or to the command's end."""
    env = {**os.environ, "RL_LAB_BENCH_EXIT": "1", "PYTHONPATH": os.pathsep.join(
        [str(HERE), *([str(code)] if code is not None else [])])}
    start = time.time()
    proc = subprocess.run([RL_LAB, *args], cwd=cwd, capture_output=True, text=True, env=env)
    end = time.time()
    if proc.returncode != 0:
        sys.exit(f"rl-lab {' '.join(args)} failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-2000:]}")
    if not first_step:
        return end - start
    stamp = next(line for line in proc.stdout.splitlines() if line.startswith("FIRST_STEP_AT"))
    return float(stamp.split()[1]) - start


CASES = [  # (label, arguments, timed to the first step, a store left by an earlier command)
    ("rl-lab --help", ["--help"], False, False),
    ("rl-lab --cfg job", ["--cfg", "job"], False, False),
    ("first env step, default experiment, new store", STAMP, True, False),
    ("first env step, default experiment, existing store", STAMP, True, True),
    ("first env step, tracking.enabled=false", [*STAMP, "tracking.enabled=false"], True, False),
]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--against", help="a commit to time beside this one, in the same invocation")
    args = ap.parse_args()
    print(f"== start-up ({machine()})")
    with tempfile.TemporaryDirectory() as tmp:
        codes = {"this commit": None}
        if args.against:
            codes[args.against] = worktree(args.against, Path(tmp) / "against")
        times: dict[tuple[str, str], list[float]] = {}
        for i in range(args.repeat):
            for label, cmd, first_step, existing in CASES:
                for name, code in codes.items():  # interleaved: the same load for both
                    cwd = Path(tmp) / f"{name}-{label}-{i}".replace(" ", "_")
                    cwd.mkdir()
                    if existing:
                        timed(STAMP, code, cwd, True)  # creates outputs/mlflow.db
                    times.setdefault((label, name), []).append(timed(cmd, code, cwd, first_step))
        if args.against:
            remove_worktree(codes[args.against])
    width = max(len(label) for label, *_ in CASES)
    print(f"{'':{width}}  " + "  ".join(f"{name:>22}" for name in codes) + ("   ratio" if args.against else ""))
    for label, *_ in CASES:
        cells = [times[(label, name)] for name in codes]
        text = "  ".join(f"{statistics.median(t):8.2f} s (min {min(t):5.2f})" for t in cells)
        ratio = f"  {statistics.median(cells[1]) / statistics.median(cells[0]):5.1f}x" if args.against else ""
        print(f"{label:{width}}  {text}{ratio}")
    print(f"(median of {args.repeat} runs each; targets: the first env step within 3 s, --help and --cfg job within 2 s)")


if __name__ == "__main__":
    main()
