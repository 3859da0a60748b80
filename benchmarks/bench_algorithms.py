"""The algorithm pages' results: each preset run as a user runs it, its summary and learning curve.

    python benchmarks/bench_algorithms.py                          # every preset of every page
    python benchmarks/bench_algorithms.py --presets cartpole_ppo   # one
    python benchmarks/bench_algorithms.py --list                   # which presets each page shows

For each preset, ``rl-lab experiment=<preset>`` as shipped (its runs, budget and evaluation),
in a temporary directory with its own sqlite MLflow store. Then, from that store, the parent
run's summary metrics (what the MLflow UI shows), and from the run's output directory its
``learning_curve.png``. Written:

* ``benchmarks/results/<preset>.md``: the results table, with the machine (CPU model,
  cores, date, commit, the load average before the run) and the command,
* ``docs/algorithms/images/<preset>.png``: the learning curve rl-lab drew,

which the algorithm pages (``docs/algorithms/*.md``) include as they are, so no figure on them
is typed by hand. A preset not yet run has no results file; its page says so.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench_common import REPO, machine

RL_LAB = str(Path(sys.executable).with_name("rl-lab"))
RESULTS = REPO / "benchmarks" / "results"
IMAGES = REPO / "docs" / "algorithms" / "images"
# the page of each algorithm and the presets it shows, in the order of the page
PAGES: dict[str, list[str]] = {
    "tabular-q": ["cartpole_tabular"],
    "linear-q": ["cartpole_linear_q"],
    "dqn": ["cartpole_dqn", "cartpole_dqn_article"],
    "reinforce": ["cartpole_reinforce"],
    "a2c": ["cartpole_a2c"],
    "ppo": ["cartpole_ppo", "pendulum_ppo", "hopper_ppo"],
    "sac": ["pendulum_sac", "mountaincar_continuous_sac", "hopper_sac", "dpoac_sac"],
    "td3": ["pendulum_td3"],
}


def run_preset(preset: str, where: Path) -> tuple[dict[str, float], dict[str, str], Path, float]:
    """Runs the preset in ``where``; its parent run's metrics and params, output dir and wall time."""
    store = f"sqlite:///{where / 'mlflow.db'}"
    out = where / "run"
    command = [RL_LAB, f"experiment={preset}", f"tracking.uri={store}", f"hydra.run.dir={out}", "runner.progress=none"]
    start = time.perf_counter()
    proc = subprocess.run(command, cwd=where, capture_output=True, text=True)
    seconds = time.perf_counter() - start
    if proc.returncode != 0:
        sys.exit(f"{preset} failed:\n{proc.stderr[-3000:]}")
    return *parent_run(store), out, seconds


def parent_run(store: str) -> tuple[dict[str, float], dict[str, str]]:
    """The metrics and params of the one parent run in the MLflow store ``store``."""
    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri=store)
    experiments = client.search_experiments()
    runs = client.search_runs([e.experiment_id for e in experiments], max_results=10_000)
    (parent,) = [r for r in runs if "mlflow.parentRunId" not in r.data.tags]
    return parent.data.metrics, parent.data.params


def record(preset: str, metrics: dict[str, float], params: dict[str, str], out: Path, seconds: float,
           where: str, command: str | None = None) -> str:
    """Writes the preset's results file and learning-curve image (see the module docstring);
    ``command``: the benchmark that ran it, where not this one."""
    RESULTS.mkdir(exist_ok=True)
    IMAGES.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(out / "learning_curve.png", IMAGES / f"{preset}.png")
    text = table(preset, metrics, params, seconds, where, command)
    (RESULTS / f"{preset}.md").write_text(text)
    return text


def _ci(m: dict[str, float], key: str) -> str:
    low, high = m.get(f"{key}_ci_low"), m.get(f"{key}_ci_high")
    return "" if low is None else f" (95% CI {low:.1f} to {high:.1f})"


def table(preset: str, m: dict[str, float], params: dict[str, str], seconds: float, where: str,
          command: str | None = None) -> str:
    """The results block of one preset, Markdown."""
    runs = params.get("runner.runs", "?")
    budget = (f"{int(float(params['runner.steps'])):,} env steps" if params.get("runner.steps", "None") != "None"
              else f"{params.get('runner.episodes')} episodes")
    final = params.get("runner.final_episodes", "100")
    rows = [("runs x budget", f"{runs} x {budget} per run"),
            (f"final return (mean of each run's last {final} episodes, then over runs)",
             f"**{m['final_return_mean']:.1f}**{_ci(m, 'final_return')}, IQM {m['final_return_iqm']:.1f}")]
    if "eval_return_mean" in m:
        success = f", {m['eval_success_rate']:.1%} of starts lasted the whole episode" if "eval_success_rate" in m else ""
        episodes = params.get("runner.eval_episodes", "?")
        rows.append((f"greedy evaluation of the final agents ({episodes} fresh episodes per run)",
                     f"**{m['eval_return_mean']:.1f}**{_ci(m, 'eval_return')}{success}"))
    if "steps_to_threshold" in m:
        rows.append(("env steps per run until the averaged curve reached the env's threshold",
                     f"{m['steps_to_threshold']:,.0f}"))
    rows.append(("training loop", f"{m['wall_time_s']:.1f} s, {m['env_steps']:,.0f} env steps "
                                  f"({m['env_steps_per_s']:,.0f}/s)"))
    rows.append(("whole command", f"{seconds:.1f} s"))
    lines = ["| | |", "|---|---|", *[f"| {a} | {b} |" for a, b in rows], "",
             f"Measured by `{command or f'python benchmarks/bench_algorithms.py --presets {preset}'}` (the command "
             f"`rl-lab experiment={preset}`) on {where}.", ""]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--presets", nargs="+", default=[p for ps in PAGES.values() for p in ps])
    parser.add_argument("--list", action="store_true", help="print each page's presets and whether they have results")
    args = parser.parse_args()
    if args.list:
        for page, presets in PAGES.items():
            print(page, ", ".join(f"{p} ({'results' if (RESULTS / f'{p}.md').exists() else 'not run'})" for p in presets))
        return
    known = {p for ps in PAGES.values() for p in ps}
    unknown = sorted(set(args.presets) - known)
    if unknown:
        sys.exit(f"not on any algorithm page: {', '.join(unknown)}; the pages show {', '.join(sorted(known))}")
    for preset in args.presets:
        where = f"{machine()}, load average {os.getloadavg()[0]:.1f} before the run"
        with tempfile.TemporaryDirectory() as tmp:
            metrics, params, out, seconds = run_preset(preset, Path(tmp))
            text = record(preset, metrics, params, out, seconds, where)
        print(f"## {preset}\n{text}")


if __name__ == "__main__":
    main()
