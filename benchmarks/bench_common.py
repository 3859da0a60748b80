"""What the benchmarks share: the machine line and the command line printed beside every figure, and another
commit's code to time in the same invocation."""

from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
OUTPUTS = (":!benchmarks/results", ":!docs/algorithms/images")  # git pathspecs: what benchmarks write


def machine() -> str:
    """CPU model, cores, date and commit: the line every figure is printed beside."""
    model = next((line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                  if line.startswith("model name")), "unknown CPU")
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True).stdout
    # a figure of uncommitted code says so; the benchmarks' own outputs (results tables, the pages'
    # images) are not code, so a run of several presets does not mark the later ones by the earlier
    changed = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", ".", *OUTPUTS], cwd=REPO,
                             capture_output=True, text=True).stdout.strip()
    return (f"{model}, {os.cpu_count()} cores, {time.strftime('%Y-%m-%d %H:%M')}, commit {commit.strip()}"
            f"{' with uncommitted changes' if changed else ''}")


def command() -> str:
    """The command line that reproduces this invocation, typed from the repository root."""
    script = Path(sys.argv[0]).resolve()
    if script.is_relative_to(REPO):
        script = script.relative_to(REPO)
    return shlex.join(["python", str(script), *sys.argv[1:]])


def worktree(commit: str, where: Path) -> Path:
    """``commit``'s code in ``where`` (a git worktree), importable as rl_lab through PYTHONPATH with
    this venv's packages; its configs are linked where rl_lab.conf is looked up (older commits
    mapped them with a package-dir instead of rl_lab/conf)."""
    subprocess.run(["git", "worktree", "add", "--detach", str(where), commit], cwd=REPO, check=True,
                   capture_output=True)
    link = where / "rl_lab" / "conf"
    if not link.exists():
        link.symlink_to("../conf")
    return where


def remove_worktree(where: Path) -> None:
    subprocess.run(["git", "worktree", "remove", "--force", str(where)], cwd=REPO, capture_output=True)


def two_at_a_time(script: str, arg_lists: list[list[str]], what: str = "Stable-Baselines3 reference") -> list[dict]:
    """``python -c script *args`` for each of ``arg_lists``, two processes at a time (one per core
    of this 2-core machine); each prints a JSON line last, returned in order."""
    outs = []
    for first in range(0, len(arg_lists), 2):
        procs = [subprocess.Popen([sys.executable, "-c", script, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                  text=True) for args in arg_lists[first:first + 2]]
        for p in procs:
            out, err = p.communicate()
            if p.returncode != 0:
                sys.exit(f"{what} failed (pip install -e '.[bench]'):\n{err[-2000:]}")
            outs.append(json.loads(out.strip().splitlines()[-1]))
    return outs
