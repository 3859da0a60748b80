"""The docs' images of a page's own commands, made by running those commands.

    python tools/docs_images.py quickstart    # docs/images/quickstart-learning-curve.png: about 35 s on 2 cores
    python tools/docs_images.py ppo-vs-dqn    # docs/tutorials/images/ppo-vs-dqn-compare.png: about 2 min
    python tools/docs_images.py               # both

``quickstart``: the Quickstart's command, ``make run``, which is ``.venv/bin/rl-lab`` with no
arguments: the default experiment, tabular Q on CartPole-v1, 20 runs x 1000 episodes. Its
``learning_curve.png`` is shown by ``docs/index.md`` and ``docs/getting-started/quickstart.md``.

``ppo-vs-dqn``: the tutorial's two commands as ``docs/tutorials/ppo-vs-dqn.md`` writes them (its
blocks "1. Run the sweep" and "2. Compare them on env steps"), the sweep at the size the page states
for its outputs, ``runner.runs=4 runner.steps=20000 runner.threads=1`` (4 runs x 20,000 env steps
per agent). Its ``compare.png`` is shown by the tutorial. The full sweep (20 runs x 100,000 env
steps per agent) is not what the page shows, and this script does not run it.

At c055ace (AMD EPYC, 2 cores, 2026-12-21, a benchmark on the other core) both gave the committed
images byte for byte and the pages' numbers: the quickstart 34.7 s, the sweep 90 s and the
comparison 10 s.

Each runs in a temporary directory (its own ``outputs/`` and MLflow store), on the code of a commit
(``--commit``, default HEAD) checked out in a git worktree, so uncommitted work in the tree does
not reach the figure. It copies the image into ``docs/`` and prints what the page shows beside
it: rl-lab's output, the time of each command, and the machine line (CPU model, cores, date, the
commit: ``benchmarks/bench_common.py``'s ``machine()``) for the caption. Commit the image with the
page's caption and output updated from what it printed.
"""

from __future__ import annotations

import argparse
import os
import re
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "benchmarks"))
from bench_common import machine, remove_worktree, worktree  # noqa: E402

sys.path.insert(0, str(REPO))
from tests.doc_commands import blocks  # noqa: E402  (the test stack: make install-test)

TUTORIAL = REPO / "docs" / "tutorials" / "ppo-vs-dqn.md"
# the size of the tutorial's shown outputs, typed after the sweep's command (the page's caption says so)
SMALLER_SWEEP = ["runner.runs=4", "runner.steps=20000", "runner.threads=1"]
IMAGES = {"quickstart": REPO / "docs" / "images" / "quickstart-learning-curve.png",
          "ppo-vs-dqn": REPO / "docs" / "tutorials" / "images" / "ppo-vs-dqn-compare.png"}


def page_command(page: Path, title: str) -> list[str]:
    """The one command of the page's ```bash block titled ``title``, read by the tests' own parser
    (tests/doc_commands.py: so the image comes from the command the tests run)."""
    (argv,) = blocks(page)[title].commands
    return argv


def run(argv: list[str], cwd: Path, code: Path) -> tuple[str, float]:
    """``argv`` through the venv's console script, on the code in ``code``; its stdout and wall time."""
    exe = Path(sys.executable).with_name(argv[0])
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(code), os.environ.get("PYTHONPATH")]))}
    print(f"$ {shlex.join(argv)}", flush=True)
    start = time.perf_counter()
    proc = subprocess.run([str(exe), *argv[1:]], cwd=cwd, capture_output=True, text=True, env=env)
    seconds = time.perf_counter() - start
    if proc.returncode != 0:
        sys.exit(f"{shlex.join(argv)} failed:\n{proc.stdout[-2000:]}{proc.stderr[-3000:]}")
    return proc.stdout, seconds


def summary_of(stdout: str, first: str) -> str:
    """The summary in ``stdout`` whose first line starts with ``first``, up to its MLflow link."""
    lines = stdout.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(first))
    end = next(i for i in range(start, len(lines)) if lines[i].strip().startswith("then: http"))
    return "\n".join(lines[start:end + 1])


def quickstart(where: Path, code: Path) -> tuple[Path, str]:
    stdout, seconds = run(["rl-lab"], where, code)
    summary = summary_of(stdout, "rl-lab: ")
    curve = Path(re.search(r"^  plot: +(\S+)$", summary, re.M)[1])
    return curve, f"{summary}\n\nthe command took {seconds:.1f} s in all"


def ppo_vs_dqn(where: Path, code: Path) -> tuple[Path, str]:
    sweep = page_command(TUTORIAL, "1. Run the sweep") + SMALLER_SWEEP
    stdout, sweep_s = run(sweep, where, code)
    ppo = summary_of(stdout, "rl-lab: ppo on cartpole")
    jobs = re.findall(r"^  wall time ([\d.]+) s", stdout, re.M)  # each job's training loop, in job order
    compare = page_command(TUTORIAL, "2. Compare them on env steps")
    compared, compare_s = run(compare, where, code)
    out = where / next(a.split("=", 1)[1] for a in compare if a.startswith("out="))
    return out / "compare.png", (f"{ppo}\n\n{compared.rstrip()}\n\nthe sweep ({shlex.join(sweep)}) took {sweep_s:.0f} s "
                                 f"in all (training loops: {', '.join(jobs)} s); the comparison {compare_s:.0f} s")


MAKERS = {"quickstart": quickstart, "ppo-vs-dqn": ppo_vs_dqn}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("images", nargs="*", metavar="IMAGE", help=f"{' or '.join(MAKERS)} (default: both)")
    parser.add_argument("--commit", default="HEAD", help="the code that runs (default: HEAD)")
    args = parser.parse_args()
    if unknown := set(args.images) - set(MAKERS):
        parser.error(f"no image {', '.join(sorted(unknown))}; choose from {', '.join(MAKERS)}")
    commit = subprocess.run(["git", "rev-parse", "--short", args.commit], cwd=REPO, capture_output=True, text=True,
                            check=True).stdout.strip()
    with tempfile.TemporaryDirectory(prefix="rl-lab-docs-images-") as tmp:
        code = worktree(commit, Path(tmp) / "code")
        try:
            for name in args.images or MAKERS:
                where = Path(tmp) / name
                where.mkdir()
                image, shown = MAKERS[name](where, code)
                shutil.copyfile(image, IMAGES[name])
                line = machine().split(", commit ")[0]  # the commit is the worktree's, not the tree's state
                print(f"\n{shown}\n\n{IMAGES[name].relative_to(REPO)}: made by `python tools/docs_images.py {name}` "
                      f"on {line}, commit {commit}\n", flush=True)
        finally:
            remove_worktree(code)


if __name__ == "__main__":
    main()
