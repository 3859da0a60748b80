"""Checkpoints during training: by episodes, by time, and on a stop signal."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Callable, Optional

from rl_lab import checkpoint as ckpt
from rl_lab.callbacks.base import Callback


class CheckpointCallback(Callback):
    """Writes ``directory/checkpoint.pt`` (see :mod:`rl_lab.checkpoint`) at an episode end
    once every ``every`` episodes of the slowest run (0: never by episodes) or once
    ``interval_s`` seconds have passed since the last one (0: never by time), and when
    a signal stops training. Like Stable-Baselines3's ``CheckpointCallback``, but the
    file holds everything to continue bit for bit: the runner's loop, env, agent and
    callback state, plus ``metadata()`` (config identity, MLflow run ids).

    Put it last in the callback list, so the state it saves includes what the other
    callbacks did at the same episode end.

    ``at_end``: keep the state at the end of training, so that an experiment stopped during
    its final evaluation resumes from there without training again. It is kept in memory and
    written only when it is needed (:meth:`latest`, from the stop's signal handler): a short
    experiment pays for no checkpoint, and its process never imports torch to write one.
    """

    def __init__(self, directory: str | Path, *, every: int = 0, interval_s: float = 0.0,
                 metadata: Callable[[], dict[str, Any]] = dict, at_end: bool = False):
        self.directory, self.every, self.interval_s, self.metadata = Path(directory), every, interval_s, metadata
        self.at_end = at_end
        self.next_at: Optional[int] = None
        self.last_time = 0.0
        self.final: Optional[dict] = None  # at_end: the runner's state when training finished, not yet written

    def save(self, runner) -> str:
        """Write a checkpoint now; returns its path."""
        return self.write(runner.checkpoint_state())

    def write(self, runner_state: dict) -> str:
        """Write ``runner_state`` with the metadata as it is now; returns the path."""
        return str(ckpt.save(self.directory, {**self.metadata(), "runner": runner_state}))

    def latest(self) -> Optional[str]:
        """The checkpoint a re-run would continue from, now: the end of training's (written
        now, if kept and not written yet), else the last one written, else None."""
        if self.final is not None:
            state, self.final = self.final, None
            return self.write(state)
        path = self.directory / ckpt.NAME
        return str(path) if path.exists() else None

    def on_start(self, runner) -> None:
        slowest = int(runner.episodes_R.min())
        self.next_at = (slowest // self.every + 1) * self.every if self.every else None
        self.last_time = time.perf_counter()

    def on_episodes(self, runner, runs_K, episodes_K) -> None:
        if not runner.live_R.any():  # finished: the saved agents are what stays
            return
        slowest = runner.episodes_R.min()
        now = time.perf_counter()
        due_episodes = self.next_at is not None and slowest >= self.next_at
        due_time = self.interval_s > 0 and now - self.last_time >= self.interval_s
        if due_episodes or due_time:
            self.save(runner)
            self.last_time = now
            while self.next_at is not None and slowest >= self.next_at:
                self.next_at += self.every

    def on_interrupt(self, runner) -> Optional[str]:
        return self.save(runner)

    def on_end(self, runner) -> None:
        if self.at_end and not runner.live_R.any():  # finished (not stopped by an exception mid-way)
            self.final = runner.checkpoint_state()  # before the env closes
