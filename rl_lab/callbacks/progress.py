"""Progress of training: a tqdm bar on a terminal, plain log lines elsewhere (CI, files)."""

from __future__ import annotations

import logging
import sys
import time
from typing import Any, Optional

from rl_lab.callbacks.base import Callback

log = logging.getLogger(__name__)

LOG_EVERY_S = 10.0  # "log" mode: one line at most this often
POSTFIX_EVERY_S = 0.5  # "bar" mode: how often the recent return beside the bar is refreshed


class ProgressCallback(Callback):
    """Episodes finished (or, under a step budget, env steps taken) over all runs, with the
    recent mean return (``runner.progress``: ``auto`` is a bar on a TTY and log lines
    otherwise; ``none`` shows nothing). Updated at episode ends only: no per-step cost."""

    def __init__(self, mode: str = "auto"):
        self.mode = ("bar" if sys.stderr.isatty() else "log") if mode == "auto" else mode
        self._bar: Any = None
        self.done = self.total = 0
        self.unit = "episodes"
        self._last = self._start = 0.0

    def on_start(self, runner) -> None:
        self.unit = "episodes" if runner.episodes is not None else "steps"
        self.total = len(runner.seeds) * (runner.episodes if runner.episodes is not None else runner.steps)
        self.done = self._count(runner)  # a resumed experiment starts where its checkpoint was
        self._last = self._start = time.perf_counter()
        if self.mode == "bar":
            from tqdm.auto import tqdm

            self._bar = tqdm(total=self.total, initial=self.done, unit="ep" if self.unit == "episodes" else "step",
                             unit_scale=self.unit == "steps", desc=f"{len(runner.seeds)} runs", dynamic_ncols=True)

    def _count(self, runner) -> int:
        return int(runner.episodes_R.sum() if self.unit == "episodes" else runner.steps_R.sum())

    def on_episodes(self, runner, runs_K, episodes_K) -> None:
        done = self._count(runner)
        new, self.done = done - self.done, done
        now = time.perf_counter()
        if self._bar is not None:
            self._bar.update(new)
            if now - self._last > POSTFIX_EVERY_S:
                self._bar.set_postfix(recent_return=f"{runner.recent_return():.1f}", refresh=False)
                self._last = now
        elif self.mode == "log" and (now - self._last > LOG_EVERY_S or self.done == self.total):
            rate = self.done / max(now - self._start, 1e-9)
            eta = (self.total - self.done) / max(rate, 1e-9)
            log.info("%s %d/%d (%.0f%%), recent mean return %.1f, ETA %.0fs",
                     self.unit, self.done, self.total, 100 * self.done / self.total, runner.recent_return(), eta)
            self._last = now

    def on_end(self, runner) -> None:
        if self.mode == "log" and self.done < self.total:  # a step budget's last episode ends before its last step
            log.info("%s %d/%d, recent mean return %.1f", self.unit, self._count(runner), self.total,
                     runner.recent_return())
        if self._bar is not None:
            self._bar.close()
            self._bar = None


def progress_callback(mode: str) -> Optional[ProgressCallback]:
    """The progress callback for ``runner.progress`` (None for ``none``)."""
    return None if mode == "none" else ProgressCallback(mode)
