"""A callback for the benchmarks: how much of the training loop MLflow tracking takes.

``rl-lab ... 'runner.callbacks=[{_target_: tracking_timing.TrackingTiming, path: t.json}]'``
(with ``benchmarks/`` on ``PYTHONPATH``). At the loop's start it wraps the experiment's tracker
(the one the built-in TrackingCallback feeds) so that every call the training thread makes
into it is timed: the per-episode points it queues during the loop, and ``finish`` after it
(the parent's curves and summary queued, then the wait until the writer process has sent
everything). ``path`` gets the loop's seconds, the seconds inside the tracker during the
loop, and ``finish``'s seconds, when ``finish`` returns.
"""

from __future__ import annotations

import functools
import json
import time
from pathlib import Path

from rl_lab.callbacks.base import Callback
from rl_lab.callbacks.tracking import TrackingCallback


class TrackingTiming(Callback):
    def __init__(self, path: str):
        self.path = Path(path)
        self.in_loop = 0.0  # seconds inside the tracker so far
        self.loop_s = self.loop_tracking_s = 0.0

    def on_start(self, runner) -> None:
        tracker = next(cb.tracker for cb in runner.callbacks.callbacks if isinstance(cb, TrackingCallback))
        for name in ("log_episodes", "log_check", "log_metrics", "flush"):
            setattr(tracker, name, self._timed(getattr(tracker, name)))
        finish = tracker.finish

        @functools.wraps(finish)
        def timed_finish(**kwargs):
            start = time.perf_counter()
            finish(**kwargs)
            self.path.write_text(json.dumps({"loop_s": self.loop_s, "tracking_in_loop_s": self.loop_tracking_s,
                                             "finish_s": time.perf_counter() - start}))

        tracker.finish = timed_finish
        self._start = time.perf_counter()

    def _timed(self, method):
        @functools.wraps(method)
        def timed(*args, **kwargs):
            start = time.perf_counter()
            try:
                return method(*args, **kwargs)
            finally:
                self.in_loop += time.perf_counter() - start
        return timed

    def on_end(self, runner) -> None:
        self.loop_s = time.perf_counter() - self._start
        self.loop_tracking_s = self.in_loop  # finish's own flush is finish's
