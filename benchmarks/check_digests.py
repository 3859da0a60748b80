"""Same numbers before and after a change: SHA-256 digests of ``curves.csv``.

Five experiments, run as a user runs them (the ``rl-lab`` command, a real
sqlite MLflow store in a temporary directory), each with its ``curves.csv``
(every run's every episode: return, length, epsilon) hashed and compared with
the digests stored in ``benchmarks/digests.json``. A refactoring that changes
no number leaves all five equal. The digests are of the file's text without
the ``env_steps`` column, which ``curves.csv`` gained after they were stored
(it is the running sum of ``length``, so it carries no number of its own).

Float rounding is the CPU's: torch picks its kernels by the instruction set
(``torch.backends.cpu.get_cpu_capability()``: AVX512, AVX2, ...; on an AMD processor MKL's
products round as on AVX2 whatever it reports, see :func:`cpu_capability`), and a DQN's
matrix products sum in another order on another one, so the DQN curves
differ between such machines (the tabular and linear ones do not). The top
level of ``digests.json`` holds the digests of the machine they were first
stored on; ``by_cpu_capability`` holds those of other instruction sets where
they differ, each stored from the same commit as the top level's numbers
(``--write`` stores this machine's under its capability), and a machine is
compared with its own capability's where there is one.

    python benchmarks/check_digests.py            # compare; exit 1 on a difference
    python benchmarks/check_digests.py --write    # store the current digests
    python benchmarks/check_digests.py --only defaults linear_q
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

RL_LAB = str(Path(sys.executable).with_name("rl-lab"))
STORE = Path(__file__).with_name("digests.json")

EXPERIMENTS: dict[str, list[str]] = {
    "defaults": ["runner.runs=20", "runner.episodes=1000"],
    "dpoac_qtable_paper": ["experiment=dpoac_qtable_paper", "runner.episodes=500"],
    "linear_q": ["agent=linear_q", "runner.episodes=300"],
    "cartpole_dqn_article": ["experiment=cartpole_dqn_article", "runner.episodes=100"],
    "dpoac_dqn": ["experiment=dpoac_dqn", "runner.episodes=100"],
}


def digest(name: str, workdir: Path) -> tuple[str, float]:
    """Run one experiment in ``workdir``; the digest of its curves.csv and the wall time."""
    run_dir = workdir / name
    args = [*EXPERIMENTS[name], f"hydra.run.dir={run_dir}", "runner.progress=none",
            f"tracking.uri=sqlite:///{workdir / 'mlflow.db'}",
            f"tracking.artifact_location={workdir / 'mlartifacts'}"]
    start = time.perf_counter()
    proc = subprocess.run([RL_LAB, *args], cwd=workdir, capture_output=True, text=True)
    wall = time.perf_counter() - start
    if proc.returncode != 0:
        sys.exit(f"rl-lab {' '.join(args)} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    return hashlib.sha256(without_column((run_dir / "curves.csv").read_text(), "env_steps").encode()).hexdigest(), wall


def without_column(csv_text: str, name: str) -> str:
    """The CSV text with column ``name`` removed (the other fields as they were, byte for byte)."""
    lines = csv_text.splitlines(keepends=True)
    header = lines[0].rstrip("\n").split(",")
    if name not in header:
        return csv_text
    i = header.index(name)
    out = []
    for line in lines:
        fields = line.rstrip("\n").split(",")
        out.append(",".join(fields[:i] + fields[i + 1 :]) + "\n")
    return "".join(out)


def expected_digest(stored: dict, name: str, capability: str) -> str | None:
    """The stored digest of ``name`` for this CPU capability, else the top level's.

    >>> expected_digest({"a": "x", "by_cpu_capability": {"AVX2": {"a": "y"}}}, "a", "AVX2")
    'y'
    >>> expected_digest({"a": "x", "by_cpu_capability": {"AVX2": {"a": "y"}}}, "a", "AVX512")
    'x'
    """
    return stored.get("by_cpu_capability", {}).get(capability, {}).get(name, stored.get(name))


def cpu_capability() -> str:
    """torch's CPU capability, as its float rounding goes. An AMD EPYC that has AVX-512 rounds a
    DQN's products as the AVX2 machine did (its digests, from 632c012 as from later commits, on
    2026-12-20): MKL, which does torch's float matrix products on x86, picks its kernels by the
    processor's vendor as well as by its instruction set."""
    import torch

    capability = torch.backends.cpu.get_cpu_capability()
    if capability.startswith("AVX512") and cpu_vendor() == "AuthenticAMD":
        return "AVX2"
    return capability


def cpu_vendor() -> str:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return "unknown"
    return next((line.split(":", 1)[1].strip() for line in text.splitlines() if line.startswith("vendor_id")), "unknown")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--write", action="store_true", help="store the digests instead of comparing")
    ap.add_argument("--only", nargs="*", choices=sorted(EXPERIMENTS), help="a subset of the experiments")
    args = ap.parse_args()
    stored = json.loads(STORE.read_text()) if STORE.exists() else {}
    names = args.only or list(EXPERIMENTS)
    capability = cpu_capability()
    different = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in names:
            value, wall = digest(name, Path(tmp))
            expected = expected_digest(stored, name, capability)
            verdict = "stored" if args.write else ("equal" if value == expected else "DIFFERENT")
            print(f"{name:22s} {value[:16]}  {verdict:9s}  ({wall:.0f} s: rl-lab {' '.join(EXPERIMENTS[name])})",
                  flush=True)
            if args.write:
                if name not in stored:  # a new experiment: the top level
                    stored[name] = value
                elif value != stored[name]:  # another instruction set's rounding
                    stored.setdefault("by_cpu_capability", {}).setdefault(capability, {})[name] = value
            elif value != expected:
                different.append(name)
    if args.write:
        STORE.write_text(json.dumps(stored, indent=2) + "\n")
        print(f"wrote {STORE}")
    else:
        print(f"{len(names) - len(different)} of {len(names)} digests equal"
              f" (threads: OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'all cores')};"
              f" CPU capability {capability})")
        if different:
            sys.exit(f"curves changed: {', '.join(different)}")


if __name__ == "__main__":
    main()
