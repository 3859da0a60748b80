"""A callback for the benchmarks: where a whole command's time goes.

``rl-lab ... 'runner.callbacks=[{_target_: step_timing.StepTiming, path: t.json}]'``
(with ``benchmarks/`` on ``PYTHONPATH``) writes, when the training loop ends, the
times (``time.monotonic()``, one clock for every process of the machine) at the
loop's start, its last step and its end (after the other callbacks' ``on_end``:
the last periodic checks, the MLflow flush), and per vector-env step the number
of runs still playing and the seconds the step took. The
benchmark that passes it (``bench_dqn.py``) prints a table from it: the uneven
tail of an experiment (runs of short episodes finish first) and the start-up and
report around the loop, each in seconds.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from rl_lab.callbacks.base import Callback


class StepTiming(Callback):
    """Records the loop's start and end and each step's duration and live runs."""

    def __init__(self, path: str):
        self.path = Path(path)
        self.live: list[int] = []
        self.seconds: list[float] = []

    def on_start(self, runner) -> None:
        self.start = self._last = time.monotonic()

    def on_step(self, runner) -> None:
        now = time.monotonic()
        self.seconds.append(now - self._last)
        self._last = now
        self.live.append(int(runner.live_R.sum()))

    def on_end(self, runner) -> None:
        self.path.write_text(json.dumps({"start": self.start, "last_step": self._last, "end": time.monotonic(),
                                         "runs": len(runner.seeds), "live": self.live, "seconds": self.seconds}))


def live_runs_table(record: dict, edges=(20, 15, 10, 5, 1)) -> list[dict]:
    """Rows of (live runs range, vector steps, seconds, env steps, ms per step, env
    steps/s), one env per run: a step is counted with the runs live before it (the step
    that ends a run's budget is still that run's)."""
    runs = record["runs"]
    live = np.asarray([runs, *record["live"][:-1]])  # the runs playing during each step
    seconds = np.asarray(record["seconds"])
    rows = []
    bounds = [runs + 1, *[e for e in edges if e <= runs]]
    for hi, lo in zip(bounds[:-1], [*bounds[1:-1], 1]):
        sel = (live < hi) & (live >= lo)
        n = int(sel.sum())
        if n:
            s = float(seconds[sel].sum())
            env_steps = int(live[sel].sum())
            rows.append({"live": f"{lo}-{hi - 1}" if hi - 1 > lo else str(lo), "steps": n, "seconds": s,
                         "env_steps": env_steps, "ms_per_step": 1e3 * s / n, "env_steps_per_s": env_steps / s})
    return rows
