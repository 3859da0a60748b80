"""The docs' command blocks, read from a page and run as the page writes them (the convention of
tests/test_tutorials.py's docstring, shared with tests/test_plugins.py for the plugin guide).

A ``bash`` block carries a title (```` ```bash title="..." ````) and, on the line before its fence,
an HTML comment the built site hides: ``<!-- test: OVERRIDES -->`` (appended to each of its
commands; empty: run as written) or ``<!-- test: skip (why) -->``.
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from tests.conftest import REPO, copied_store

BLOCK = re.compile(r"(?:^<!-- test:(?P<spec>.*?)-->\n)?^```(?P<info>[^\n]*)\n(?P<body>.*?)^```$", re.M | re.S)
TITLE = re.compile(r'title="([^"]+)"')
PROGRAMS = ("rl-lab", "rl-lab-compare")


@dataclass
class Block:
    title: str
    commands: list[list[str]]  # each as the page writes it, split like a shell would
    overrides: list[str] | None  # None: skipped
    spec: str | None


def commands_of(body: str) -> list[list[str]]:
    joined = re.sub(r"\\\n", " ", body)
    return [argv for argv in (shlex.split(line, comments=True) for line in joined.splitlines()) if argv]


def fences(path: Path) -> list[re.Match]:
    """Every fenced block of the page, with its info string and the test comment before it."""
    return list(BLOCK.finditer(path.read_text()))


def blocks(path: Path) -> dict[str, Block]:
    """The page's ``bash`` blocks by title; each must have a title and a test comment."""
    page = path.relative_to(REPO)
    found = {}
    for m in fences(path):
        info, spec = m["info"].strip(), m["spec"]
        if not info.startswith("bash"):
            assert spec is None, f"{page}: a test comment before a ```{info} block"
            continue
        title = TITLE.search(info)
        assert title, f"{page}: a bash block with no title: {m['body'][:80]!r}"
        assert spec is not None, f"{page}: block {title[1]!r} has no <!-- test: ... --> comment"
        assert title[1] not in found, f"{page}: two blocks titled {title[1]!r}"
        skipped = spec.strip().startswith("skip")
        if skipped:
            assert re.fullmatch(r"skip \(.+\)", spec.strip()), f"{page}: {title[1]!r}: skip needs its reason"
        found[title[1]] = Block(title[1], commands_of(m["body"]), None if skipped else shlex.split(spec), spec)
    return found


def run_block(block: Block, cwd: Path, env: dict[str, str] | None = None,
              programs: tuple[str, ...] = PROGRAMS) -> list[subprocess.CompletedProcess]:
    """The block's commands with its test overrides, each through the venv's console script
    (``env``: added to the environment)."""
    procs = []
    env = {**os.environ, "HYDRA_FULL_ERROR": "0", **(env or {})}
    for argv in block.commands:
        assert argv[0] in programs, f"{block.title!r}: {argv[0]} is not one of {programs}"
        exe = Path(sys.executable).with_name(argv[0])
        start = time.perf_counter()
        proc = subprocess.run([str(exe), *argv[1:], *block.overrides], cwd=cwd, capture_output=True, text=True,
                              timeout=600, env=env)
        proc.wall_s = time.perf_counter() - start
        assert proc.returncode == 0, (f"{block.title!r}: {shlex.join(argv + block.overrides)}\n"
                                      + proc.stdout[-3000:] + proc.stderr[-3000:])
        print(f"{proc.wall_s:6.1f} s  {block.title}: {shlex.join(argv)}")  # shown with -s or on failure
        procs.append(proc)
    return procs


def page_dir(tmp_path_factory, name: str) -> Path:
    """A working dir for one page's commands, with rl-lab's default store made already (about 4 s saved)."""
    tmp = tmp_path_factory.mktemp(name)
    copied_store(tmp / "outputs" / "mlflow.db")
    return tmp
